"""A plain NumPy/SciPy implementation of the whole vke_jax pipeline.

This file is the speed baseline and an independent cross-check of the JAX package: it imports
neither ``jax`` nor ``vke_jax`` and follows ``MODEL.md`` (the specification written from the
thesis) directly. It is written plainly on purpose:

- the plant is integrated with :func:`scipy.integrate.solve_ivp`, piecewise over the intervals
  on which the manoeuvre is constant, so that no adaptive step straddles a jump;
- the filters are Python loops over time, with finite-difference Jacobians, one RK4 step per
  sample interval for the state and a second-order transition matrix for the covariance
  (continuous-discrete EKF), and a Joseph-form update solved by Cholesky factorisation.

Run it as a script to time the stages and print the error table::

    python benchmarks/numpy_baseline.py --e 0.1 --seed 0 --nd-iterations 1

State orders (as in MODEL.md):

- plant (9): ``[vx, vy, r, wf, wr, zs, theta, zs_dot, theta_dot]``
- LS filter (17): ``[vx, vy, r, wf, wr, Fxf, Fxf', Fxf'', Fyf, ..., Fyr'']``
- ND filter (8): ``[vx, vy, r, zs, zs_dot, theta, theta_dot, lambda]``
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import scipy.linalg
from scipy.integrate import solve_ivp

# ---------------------------------------------------------------------------------------------
# Parameters (thesis Tables 1 and 2) and the thesis manoeuvre (MODEL.md sections 2 and 5)
# ---------------------------------------------------------------------------------------------

#: Vehicle parameters, thesis Table 1 (SI units).
VEHICLE = {
    "m": 1301.0,  # total mass [kg]
    "mb": 1171.0,  # sprung (body) mass [kg]
    "mf": 70.0,  # front unsprung mass [kg]
    "mr": 60.0,  # rear unsprung mass [kg]
    "Lf": 1.0,  # CG to front axle [m]
    "Lr": 1.45,  # CG to rear axle [m]
    "hf": 0.53,  # CG height above front wheel centre [m]
    "hr": 0.52,  # CG height above rear wheel centre [m]
    "Iz": 1627.0,  # yaw inertia [kg m^2]
    "Ip": 2035.0,  # pitch inertia [kg m^2]
    "Rw": 0.33,  # wheel radius [m]
    "Iw": 4.07,  # wheel spin inertia [kg m^2]
    "Ksf": 30000.0,  # front suspension+tire stiffness [N/m]
    "Ksr": 35000.0,  # rear suspension+tire stiffness [N/m]
    "Bsf": 5000.0,  # front damping [N s/m]
    "Bsr": 4500.0,  # rear damping [N s/m]
    "Kb": 0.6,  # front share of the brake torque [-]
    "g": 9.81,  # gravity [m/s^2]
}

#: Burckhardt tire coefficients, thesis Table 2.
TIRE = {"c1": 1.0, "c2": 26.0, "c3": 0.25}

#: All parameters in one dict, the form every model function takes.
PARAMS = {**VEHICLE, **TIRE}

#: The thesis manoeuvre (MODEL.md section 5).
MANEUVER = {
    "Tb": 1400.0,  # brake torque while braking [N m]
    "delta": 0.05,  # steer angle while steering [rad]
    "t_release": 1.8,  # steer and brake are released at this time [s]
    "t_drop": 0.6,  # friction drops after this time [s]
    "lam_high": 1.0,  # friction scale before the drop
    "lam_low": 0.3 / 0.85,  # friction scale after the drop
}

VX0 = 25.0  # initial forward speed [m/s]
#: Initial plant state ``[vx, vy, r, wf, wr, zs, theta, zs_dot, theta_dot]``.
X0_PLANT = np.array([VX0, 0.0, 0.0, VX0 / VEHICLE["Rw"], VX0 / VEHICLE["Rw"], 0, 0, 0, 0.0])

#: Sensor noise variances for ``[r, wf, wr, ax, ay]`` (MODEL.md section 6).
R0_DEFAULT = (1e-5, 0.1, 0.1, 0.01, 0.01)


def maneuver(t: float) -> tuple[float, float, float]:
    """The thesis manoeuvre at time ``t``.

    Args:
        t: time [s].

    Returns:
        ``(delta, Tb, lam)``: steer angle [rad], total brake torque [N m], friction scale [-].
        Steer and brake are on for ``t < 1.8``; ``lam`` is 1 for ``t <= 0.6`` and 0.3/0.85 after.
    """
    on = t < MANEUVER["t_release"]
    delta = MANEUVER["delta"] if on else 0.0
    torque = MANEUVER["Tb"] if on else 0.0
    lam = MANEUVER["lam_high"] if t <= MANEUVER["t_drop"] else MANEUVER["lam_low"]
    return delta, torque, lam


# ---------------------------------------------------------------------------------------------
# Physics shared by the plant and the ND design model (MODEL.md sections 3 and 4)
# ---------------------------------------------------------------------------------------------


def mu_over_s(s: float, lam: float, p: dict) -> float:
    """Burckhardt ``mu(s)/s``, exact and continuous at ``s = 0`` (eqs (23)-(24), (29)-(32)).

    ``mu/s = lam (c1 c2 (1 - exp(-x))/x - c3)`` with ``x = c2 s``; ``(1 - exp(-x))/x`` is
    computed as ``-expm1(-x)/x``, or by its series ``1 - x/2 + x^2/6`` for ``x < 1e-6``.

    Args:
        s: resultant slip magnitude [-], ``s >= 0``.
        lam: friction scale [-].
        p: parameters (uses ``c1, c2, c3``).

    Returns:
        ``mu(s)/s`` [-].
    """
    x = p["c2"] * s
    if x < 1e-6:
        ratio = 1.0 - x / 2.0 + x * x / 6.0
    else:
        ratio = -math.expm1(-x) / x
    return lam * (p["c1"] * p["c2"] * ratio - p["c3"])


def axle_force(vlong: float, vlat: float, w: float, alpha: float, fz: float, lam: float, p):
    """Combined-slip Burckhardt force of one axle (eqs (17)-(26)).

    Args:
        vlong: wheel-centre velocity along the body x axis [m/s] (``vx``).
        vlat: wheel-centre velocity along the body y axis [m/s] (``vy + Lf r`` or ``vy - Lr r``).
        w: wheel spin rate [rad/s].
        alpha: slip angle [rad].
        fz: normal load [N].
        lam: friction scale [-].
        p: parameters.

    Returns:
        ``(Fx, Fy)`` in the wheel frame [N].
    """
    v = math.hypot(vlat, vlong)
    sx = (p["Rw"] * w * math.cos(alpha) - v) / v
    sy = p["Rw"] * w * math.sin(alpha) / v
    s = math.hypot(sx, sy)
    k = mu_over_s(s, lam, p) * fz
    return k * sx, k * sy


def tire_forces(vx, vy, r, wf, wr, delta, fzf, fzr, lam, p):
    """Front and rear tire forces of the single-track model (eqs (15)-(26)).

    Args:
        vx, vy: body velocities [m/s]; r: yaw rate [rad/s].
        wf, wr: front and rear wheel spin rates [rad/s].
        delta: steer angle [rad].
        fzf, fzr: normal loads [N].
        lam: friction scale [-].
        p: parameters.

    Returns:
        ``(Fxf, Fyf, Fxr, Fyr)`` [N].
    """
    lat_f = vy + p["Lf"] * r
    lat_r = vy - p["Lr"] * r
    alpha_f = delta - math.atan(lat_f / vx)
    alpha_r = -math.atan(lat_r / vx)
    fxf, fyf = axle_force(vx, lat_f, wf, alpha_f, fzf, lam, p)
    fxr, fyr = axle_force(vx, lat_r, wr, alpha_r, fzr, lam, p)
    return fxf, fyf, fxr, fyr


def body_accel(vx, vy, r, delta, fxf, fyf, fxr, fyr, p):
    """Planar body accelerations, eqs (1), (2) (corrected: ``- r vx``) and (3).

    Returns:
        ``(vx_dot, vy_dot, r_dot)`` [m/s^2, m/s^2, rad/s^2].
    """
    cd, sd = math.cos(delta), math.sin(delta)
    vx_dot = (fxf * cd - fyf * sd + fxr) / p["m"] + r * vy
    vy_dot = (fyf * cd + fxf * sd + fyr) / p["m"] - r * vx
    r_dot = (p["Lf"] * (fxf * sd + fyf * cd) - p["Lr"] * fyr) / p["Iz"]
    return vx_dot, vy_dot, r_dot


def suspension_forces(zs, theta, zs_dot, theta_dot, p):
    """Front and rear suspension forces ``Sf, Sr`` [N] (section 3)."""
    sf = p["Ksf"] * (zs + p["Lf"] * theta) + p["Bsf"] * (zs_dot + p["Lf"] * theta_dot)
    sr = p["Ksr"] * (zs - p["Lr"] * theta) + p["Bsr"] * (zs_dot - p["Lr"] * theta_dot)
    return sf, sr


def normal_loads(sf, sr, p):
    """Normal loads ``Fzf, Fzr`` [N], eqs (13)-(14)."""
    wheelbase = p["Lf"] + p["Lr"]
    fzf = -sf + p["mf"] * p["g"] + p["mb"] * p["g"] * p["Lr"] / wheelbase
    fzr = -sr + p["mr"] * p["g"] + p["mb"] * p["g"] * p["Lf"] / wheelbase
    return fzf, fzr


def heave_pitch_accel(sf, sr, delta, fxf, fyf, fxr, p):
    """Heave and pitch accelerations, eqs (6) and (7), with eq (7) exactly as the thesis prints.

    Returns:
        ``(zs_ddot, theta_ddot)`` [m/s^2, rad/s^2].
    """
    zs_ddot = (-sf - sr) / p["mb"]
    arm_f = p["hf"] + p["Rw"]
    arm_r = p["hr"] + p["Rw"]
    theta_ddot = (
        -arm_f * fxf * math.cos(delta)
        + arm_f * fyf * math.sin(delta)
        - arm_r * fxr
        - p["Lf"] * sf
        + p["Lr"] * sr
    ) / p["Ip"]
    return zs_ddot, theta_ddot


# ---------------------------------------------------------------------------------------------
# The plant (MODEL.md section 3) and its simulation
# ---------------------------------------------------------------------------------------------


def plant_forces(x, delta, lam, p):
    """Tire forces ``(Fxf, Fyf, Fxr, Fyr)`` [N] of the plant at state ``x`` (9,)."""
    vx, vy, r, wf, wr, zs, theta, zs_dot, theta_dot = x
    sf, sr = suspension_forces(zs, theta, zs_dot, theta_dot, p)
    fzf, fzr = normal_loads(sf, sr, p)
    return tire_forces(vx, vy, r, wf, wr, delta, fzf, fzr, lam, p)


def plant_rhs(t, x, p=None, u=None):
    """The 9-state plant vector field, eqs (1)-(7) with the Burckhardt tire model.

    Args:
        t: time [s]; selects the thesis manoeuvre unless ``u`` is given.
        x: state ``[vx, vy, r, wf, wr, zs, theta, zs_dot, theta_dot]`` (9,).
        p: parameters (default :data:`PARAMS`).
        u: optional ``(delta, Tb, lam)`` that overrides the manoeuvre (used to integrate each
            constant piece of the manoeuvre with its own value, jump points included).

    Returns:
        ``x_dot`` (9,).
    """
    p = PARAMS if p is None else p
    delta, torque, lam = maneuver(t) if u is None else u
    vx, vy, r, wf, wr, zs, theta, zs_dot, theta_dot = np.asarray(x, dtype=float).tolist()
    sf, sr = suspension_forces(zs, theta, zs_dot, theta_dot, p)
    fzf, fzr = normal_loads(sf, sr, p)
    fxf, fyf, fxr, fyr = tire_forces(vx, vy, r, wf, wr, delta, fzf, fzr, lam, p)
    vx_dot, vy_dot, r_dot = body_accel(vx, vy, r, delta, fxf, fyf, fxr, fyr, p)
    wf_dot = (-p["Rw"] * fxf - p["Kb"] * torque) / p["Iw"]  # eq (4)
    wr_dot = (-p["Rw"] * fxr - (1.0 - p["Kb"]) * torque) / p["Iw"]  # eq (5)
    zs_ddot, theta_ddot = heave_pitch_accel(sf, sr, delta, fxf, fyf, fxr, p)
    return np.array([vx_dot, vy_dot, r_dot, wf_dot, wr_dot, zs_dot, theta_dot, zs_ddot, theta_ddot])


def simulate_plant(rate_hz=1000.0, duration=3.0, rtol=1e-8, atol=1e-8, method="DOP853", p=None):
    """Simulate the thesis manoeuvre and sample it at ``rate_hz``.

    The manoeuvre is piecewise constant on [0, 0.6], [0.6, 1.8], [1.8, duration]; each piece is
    integrated by its own ``solve_ivp`` call with that piece's inputs, so no step straddles a
    jump. Outputs at a sample time use the manoeuvre's value at that time.

    Args:
        rate_hz: sample rate [Hz]; samples at ``t = k / rate_hz``, ``k = 0..round(duration*rate)``.
        duration: end time [s].
        rtol, atol: solver tolerances.
        method: ``"DOP853"`` or ``"RK45"``.
        p: parameters (default :data:`PARAMS`).

    Returns:
        dict with ``ts`` (T,), ``states`` (T, 9), ``forces`` (T, 4) ``[Fxf, Fyf, Fxr, Fyr]``,
        ``inputs`` (T, 2) ``[delta, Tb]``, ``lam`` (T,), ``accel`` (T, 2) ``[ax, ay]`` with
        ``ax = vx_dot - r vy``, ``ay = vy_dot + r vx`` (eqs (11)-(12)), and ``nfev``.
    """
    p = PARAMS if p is None else p
    n = int(round(duration * rate_hz))
    ts = np.arange(n + 1) / rate_hz
    inner = [b for b in (MANEUVER["t_drop"], MANEUVER["t_release"]) if 0.0 < b < ts[-1]]
    breaks = [0.0, *inner, float(ts[-1])]

    states = np.empty((n + 1, 9))
    states[0] = X0_PLANT
    x = X0_PLANT.copy()
    nfev = 0
    for a, b in zip(breaks[:-1], breaks[1:], strict=True):
        u = maneuver(0.5 * (a + b))  # the value held on the open interval (a, b)
        mask = (ts > a) & (ts <= b)
        sol = solve_ivp(
            plant_rhs,
            (a, b),
            x,
            method=method,
            t_eval=ts[mask],
            rtol=rtol,
            atol=atol,
            args=(p, u),
        )
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed on [{a}, {b}]: {sol.message}")
        states[mask] = sol.y.T
        x = sol.y[:, -1]
        nfev += sol.nfev

    forces = np.empty((n + 1, 4))
    inputs = np.empty((n + 1, 2))
    lams = np.empty(n + 1)
    accel = np.empty((n + 1, 2))
    for k, t in enumerate(ts):
        delta, torque, lam = maneuver(t)
        xk = states[k]
        xdot = plant_rhs(t, xk, p)
        forces[k] = plant_forces(xk, delta, lam, p)
        inputs[k] = delta, torque
        lams[k] = lam
        accel[k] = xdot[0] - xk[2] * xk[1], xdot[1] + xk[2] * xk[0]
    return {
        "ts": ts,
        "states": states,
        "forces": forces,
        "inputs": inputs,
        "lam": lams,
        "accel": accel,
        "nfev": nfev,
    }


# ---------------------------------------------------------------------------------------------
# Sensors and the kinematic estimator (MODEL.md sections 6 and 7)
# ---------------------------------------------------------------------------------------------


def sample_sensors(sim, seed, R0=R0_DEFAULT):
    """Noisy measurements ``z = [r, wf, wr, ax, ay] + n``, ``n ~ N(0, diag(R0))`` (eq (10)).

    Args:
        sim: output of :func:`simulate_plant`.
        seed: seed of :func:`numpy.random.default_rng`.
        R0: per-sample noise variances (5,).

    Returns:
        ``z`` (T, 5).
    """
    rng = np.random.default_rng(seed)
    s = sim["states"]
    clean = np.column_stack([s[:, 2], s[:, 3], s[:, 4], sim["accel"][:, 0], sim["accel"][:, 1]])
    return clean + rng.standard_normal(clean.shape) * np.sqrt(np.asarray(R0, dtype=float))


def kinematic(sim_or_inputs, z, p=None):
    """Zero-slip kinematic estimator, eq (43).

    ``vx = Rw (wf cos delta + wr) / 2`` and ``vy = (Rw wf sin delta - Lf r + Lr r) / 2``.

    Args:
        sim_or_inputs: a :func:`simulate_plant` dict, an inputs array (T, 2) ``[delta, Tb]``,
            or the steer angles (T,).
        z: measurements (T, 5) ``[r, wf, wr, ax, ay]``.
        p: parameters (default :data:`PARAMS`).

    Returns:
        ``[vx, vy]`` estimates (T, 2) [m/s].
    """
    p = PARAMS if p is None else p
    inputs = sim_or_inputs["inputs"] if isinstance(sim_or_inputs, dict) else sim_or_inputs
    inputs = np.asarray(inputs, dtype=float)
    delta = inputs[:, 0] if inputs.ndim == 2 else inputs
    r, wf, wr = z[:, 0], z[:, 1], z[:, 2]
    vx = p["Rw"] * (wf * np.cos(delta) + wr) / 2.0
    vy = (p["Rw"] * wf * np.sin(delta) - p["Lf"] * r + p["Lr"] * r) / 2.0
    return np.column_stack([vx, vy])


# ---------------------------------------------------------------------------------------------
# A continuous-discrete EKF, written with NumPy loops
# ---------------------------------------------------------------------------------------------


def fd_jacobian(fun, x, f0=None):
    """Forward finite-difference Jacobian of ``fun`` at ``x``, step ``1e-6 max(1, |x_i|)``.

    Args:
        fun: function of a state vector (n,) returning a vector (m,).
        x: evaluation point (n,).
        f0: ``fun(x)`` if already known.

    Returns:
        Jacobian (m, n).
    """
    f0 = fun(x) if f0 is None else f0
    jac = np.empty((f0.size, x.size))
    for i in range(x.size):
        step = 1e-6 * max(1.0, abs(x[i]))
        xp = x.copy()
        xp[i] += step
        jac[:, i] = (fun(xp) - f0) / step
    return jac


def rk4_step(fun, x, dt):
    """One classical Runge-Kutta step of ``x' = fun(x)`` over ``dt``."""
    k1 = fun(x)
    k2 = fun(x + 0.5 * dt * k1)
    k3 = fun(x + 0.5 * dt * k2)
    k4 = fun(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def ekf_predict(fun, x, P, Qc, dt):
    """Propagate mean and covariance over one sample interval.

    The mean takes one RK4 step of ``fun``; the covariance uses ``F = I + A dt + (A dt)^2 / 2``
    with ``A = d fun / dx`` (finite differences) at the start of the interval:
    ``P <- F P F^T + Qc dt`` (``Qc`` is ``L Q L^T``, the continuous noise intensity).

    Returns:
        ``(x, P)`` at the end of the interval.
    """
    A = fd_jacobian(fun, x)
    Adt = A * dt
    F = np.eye(x.size) + Adt + 0.5 * Adt @ Adt
    x_new = rk4_step(fun, x, dt)
    P_new = F @ P @ F.T + Qc * dt
    return x_new, 0.5 * (P_new + P_new.T)


def ekf_update(h, x, P, z, R, iterations=1):
    """Discrete measurement update in Joseph form, optionally iterated (Gauss-Newton).

    With ``iterations = N``: ``x_{i+1} = x0 + K_i (z - h(x_i) - H_i (x0 - x_i))``, ``K_i`` from
    ``H_i = dh/dx (x_i)``; the covariance uses the last gain and Jacobian. ``N = 1`` is the
    ordinary EKF update. The gain is solved through the Cholesky factor of ``S = H P H^T + R``.

    Returns:
        ``(x, P)`` after the update.
    """
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    x0 = x
    xi = x
    for _ in range(iterations):
        hi = h(xi)
        H = fd_jacobian(h, xi, hi)
        S = H @ P @ H.T + R
        K = scipy.linalg.cho_solve(scipy.linalg.cho_factor(S), H @ P).T  # P H^T S^-1
        xi = x0 + K @ (z - hi - H @ (x0 - xi))
    IKH = np.eye(x.size) - K @ H
    P_new = IKH @ P @ IKH.T + K @ R @ K.T
    return xi, 0.5 * (P_new + P_new.T)


def run_ekf(f, h, ts, us, z, x0, P0, Qc, R, iterations=1):
    """Continuous-discrete EKF over a sampled record.

    Updates at ``t[0]`` with ``z[0]``, then predicts to ``t[1]`` (input held at ``us[0]``),
    updates with ``z[1]``, and so on. Stops, filling the rest with NaN, once the estimate is
    non-finite, ``|x[0]| > 1e3`` or a numerical error occurs.

    Args:
        f: ``f(x, u)``, the design model's vector field.
        h: ``h(x, u)``, the measurement function.
        ts: sample times (T,); us: inputs (T, nu); z: measurements (T, nz).
        x0: initial estimate (n,); P0, Qc, R: covariances.
        iterations: Gauss-Newton iterations of the update.

    Returns:
        ``(xs, pdiag)``: estimates (T, n) and ``diag(P)`` (T, n) after each update.
    """
    n_t, n = len(ts), x0.size
    xs = np.full((n_t, n), np.nan)
    pdiag = np.full((n_t, n), np.nan)
    x = np.asarray(x0, dtype=float).copy()
    P = np.asarray(P0, dtype=float).copy()
    with np.errstate(all="ignore"):
        for k in range(n_t):
            try:
                if k > 0:
                    u = us[k - 1]
                    x, P = ekf_predict(lambda xx, u=u: f(xx, u), x, P, Qc, ts[k] - ts[k - 1])
                u = us[k]
                x, P = ekf_update(lambda xx, u=u: h(xx, u), x, P, z[k], R, iterations)
            except (ArithmeticError, ValueError, np.linalg.LinAlgError):
                break
            if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P)) and abs(x[0]) <= 1e3):
                break
            xs[k] = x
            pdiag[k] = np.diag(P)
    return xs, pdiag


# ---------------------------------------------------------------------------------------------
# Linear stochastic EKF (MODEL.md section 7, thesis section 3.1)
# ---------------------------------------------------------------------------------------------

LS_FORCE_INDEX = (5, 8, 11, 14)  # Fxf, Fyf, Fxr, Fyr in the 17-state vector


def ls_f(x, u, p=None):
    """LS design model: eqs (1)-(5) with force states, each force a triple integrator (44).

    Args:
        x: state (17,); u: ``[delta, Tb]``; p: parameters.

    Returns:
        ``x_dot`` (17,).
    """
    p = PARAMS if p is None else p
    delta, torque = u
    vx, vy, r = x[0], x[1], x[2]
    fxf, fyf, fxr, fyr = (x[i] for i in LS_FORCE_INDEX)
    vx_dot, vy_dot, r_dot = body_accel(vx, vy, r, delta, fxf, fyf, fxr, fyr, p)
    wf_dot = (-p["Rw"] * fxf - p["Kb"] * torque) / p["Iw"]
    wr_dot = (-p["Rw"] * fxr - (1.0 - p["Kb"]) * torque) / p["Iw"]
    xdot = np.zeros(17)
    xdot[:5] = vx_dot, vy_dot, r_dot, wf_dot, wr_dot
    for i in LS_FORCE_INDEX:
        xdot[i] = x[i + 1]  # f0' = f1
        xdot[i + 1] = x[i + 2]  # f1' = f2 (f2' = w, zero mean)
    return xdot


def ls_h(x, u, p=None):
    """LS measurement ``[r, wf, wr, ax, ay]`` with ``ax, ay`` from eqs (1), (2), (11), (12)."""
    p = PARAMS if p is None else p
    delta = u[0]
    fxf, fyf, fxr, fyr = (x[i] for i in LS_FORCE_INDEX)
    cd, sd = math.cos(delta), math.sin(delta)
    ax = (fxf * cd - fyf * sd + fxr) / p["m"]
    ay = (fyf * cd + fxf * sd + fyr) / p["m"]
    return np.array([x[2], x[3], x[4], ax, ay])


def run_ls(ts, delta, Tb, z, e, Q0=0.1, P0=1e6, R0=R0_DEFAULT, p=None):
    """The 17-state linear stochastic EKF (thesis eqs (44)-(54), initial values (66)-(68)).

    As printed in the thesis, ``Q = Q0 I(17)`` and ``L = I(17)``.

    Args:
        ts: sample times (T,); delta, Tb: inputs (T,); z: measurements (T, 5).
        e: initial offset; ``x0 = [vx0 - e, e, e, wf0, wr0, 0, ..., 0]``.
        Q0: process-noise intensity, a scalar (``Q = Q0 I``, the thesis) or the diagonal (17,).
        P0: initial variance; R0: measurement variances.
        p: parameters.

    Returns:
        ``(estimates, pdiag)``, each (T, 17).
    """
    p = PARAMS if p is None else p
    x0 = np.zeros(17)
    x0[:5] = VX0 - e, e, e, VX0 / p["Rw"], VX0 / p["Rw"]
    us = np.column_stack([delta, Tb])
    return run_ekf(
        lambda x, u: ls_f(x, u, p),
        lambda x, u: ls_h(x, u, p),
        ts,
        us,
        z,
        x0,
        P0 * np.eye(17),
        np.diag(np.broadcast_to(np.asarray(Q0, dtype=float), (17,))),
        np.diag(R0),
    )


# ---------------------------------------------------------------------------------------------
# Nonlinear deterministic EKF (MODEL.md section 7, thesis section 3.2)
# ---------------------------------------------------------------------------------------------

R_ND = (1e-5, 0.01, 0.01)  # variances of [r, ax, ay]


def nd_forces(x, u, p=None):
    """Tire forces ``(Fxf, Fyf, Fxr, Fyr)`` of the ND design model at state ``x`` (8,).

    ``u = [delta, wf_meas, wr_meas]``; ``lambda`` is the last state.
    """
    p = PARAMS if p is None else p
    vx, vy, r, zs, zs_dot, theta, theta_dot, lam = x
    delta, wf, wr = u
    sf, sr = suspension_forces(zs, theta, zs_dot, theta_dot, p)
    fzf, fzr = normal_loads(sf, sr, p)
    return tire_forces(vx, vy, r, wf, wr, delta, fzf, fzr, lam, p)


def nd_f(x, u, p=None):
    """ND design model: eqs (1)-(3), (6), (7), Burckhardt tires, ``lambda_dot = 0`` (55).

    Args:
        x: ``[vx, vy, r, zs, zs_dot, theta, theta_dot, lambda]`` (8,).
        u: ``[delta, wf_meas, wr_meas]``.
        p: parameters.

    Returns:
        ``x_dot`` (8,).
    """
    p = PARAMS if p is None else p
    vx, vy, r, zs, zs_dot, theta, theta_dot, _ = x.tolist()
    delta = u[0]
    fxf, fyf, fxr, fyr = nd_forces(x.tolist(), u, p)
    vx_dot, vy_dot, r_dot = body_accel(vx, vy, r, delta, fxf, fyf, fxr, fyr, p)
    sf, sr = suspension_forces(zs, theta, zs_dot, theta_dot, p)
    zs_ddot, theta_ddot = heave_pitch_accel(sf, sr, delta, fxf, fyf, fxr, p)
    return np.array([vx_dot, vy_dot, r_dot, zs_dot, zs_ddot, theta_dot, theta_ddot, 0.0])


def nd_h(x, u, p=None):
    """ND measurement ``[r, ax, ay]`` with the tire forces at the estimate (eqs (11)-(12))."""
    p = PARAMS if p is None else p
    delta = u[0]
    fxf, fyf, fxr, fyr = nd_forces(x.tolist(), u, p)
    cd, sd = math.cos(delta), math.sin(delta)
    ax = (fxf * cd - fyf * sd + fxr) / p["m"]
    ay = (fyf * cd + fxf * sd + fyr) / p["m"]
    return np.array([x[2], ax, ay])


def run_nd(ts, delta, wf_meas, wr_meas, z, e, P0=1e6, q_lambda=0.0, iterations=1, p=None):
    """The 8-state nonlinear deterministic EKF (thesis eqs (55)-(65), initial values (69)-(70)).

    Args:
        ts: sample times (T,); delta: steer (T,); wf_meas, wr_meas: measured wheel speeds (T,).
        z: measurements (T, 5) or (T, 3); only ``[r, ax, ay]`` are used.
        e: initial offset; ``x0 = [vx0 - e, e, e, 0, 0, 0, 0, 1.1]``.
        P0: initial variance; q_lambda: random-walk intensity on lambda (0 in the thesis).
        iterations: Gauss-Newton iterations of the measurement update (1 = plain EKF).
        p: parameters.

    Returns:
        ``(estimates, pdiag, forces)``: (T, 8), (T, 8) and the tire forces at the estimate
        (T, 4) ``[Fxf, Fyf, Fxr, Fyr]``.
    """
    p = PARAMS if p is None else p
    z = np.asarray(z, dtype=float)
    z3 = z[:, [0, 3, 4]] if z.shape[1] == 5 else z
    x0 = np.array([VX0 - e, e, e, 0.0, 0.0, 0.0, 0.0, 1.1])
    us = np.column_stack([delta, wf_meas, wr_meas])
    Qc = np.zeros((8, 8))
    Qc[7, 7] = q_lambda
    xs, pdiag = run_ekf(
        lambda x, u: nd_f(x, u, p),
        lambda x, u: nd_h(x, u, p),
        ts,
        us,
        z3,
        x0,
        P0 * np.eye(8),
        Qc,
        np.diag(R_ND),
        iterations,
    )
    forces = np.full((len(ts), 4), np.nan)
    with np.errstate(all="ignore"):
        for k in range(len(ts)):
            if np.all(np.isfinite(xs[k])):
                forces[k] = nd_forces(xs[k].tolist(), us[k], p)
    return xs, pdiag, forces


# ---------------------------------------------------------------------------------------------
# The whole pipeline
# ---------------------------------------------------------------------------------------------

RMSE_KEYS = ("vx", "vy", "r", "Fxf", "Fyf", "Fxr", "Fyr")


def _rmse(est, true, mask):
    """Root-mean-square error over the samples selected by ``mask`` (NaN if any is NaN)."""
    return float(np.sqrt(np.mean((est[mask] - true[mask]) ** 2)))


def _diverged(est):
    """True if the estimate is non-finite anywhere or ``|vx_hat| > 1e3``."""
    return bool(not np.all(np.isfinite(est)) or np.any(np.abs(est[:, 0]) > 1e3))


def run_pipeline(e=0.1, seed=0, nd_iterations=1, rate_hz=1000.0, window=(0.5, 3.0)):
    """Simulate, sample, and run the kinematic, LS and ND estimators.

    Args:
        e: initial-state offset of both filters.
        seed: sensor-noise seed.
        nd_iterations: Gauss-Newton iterations of the ND update.
        rate_hz: sample rate [Hz].
        window: ``(t0, t1)`` [s] over which the RMSE is computed (inclusive).

    Returns:
        dict with ``rmse`` (estimator -> quantity -> float; the kinematic estimator has only
        ``vx, vy``), ``diverged`` (bool, any filter), ``diverged_by`` (estimator -> bool),
        ``times`` (stage -> seconds), and the raw ``sim``, ``z``, ``kin``, ``ls``, ``nd`` arrays.
    """
    times = {}
    t0 = time.perf_counter()
    sim = simulate_plant(rate_hz=rate_hz)
    times["plant"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    z = sample_sensors(sim, seed)
    kin = kinematic(sim, z)
    times["sensors+kinematic"] = time.perf_counter() - t0

    ts = sim["ts"]
    delta, torque = sim["inputs"][:, 0], sim["inputs"][:, 1]
    t0 = time.perf_counter()
    ls_x, ls_p = run_ls(ts, delta, torque, z, e)
    times["LS"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    nd_x, nd_p, nd_F = run_nd(ts, delta, z[:, 1], z[:, 2], z, e, iterations=nd_iterations)
    times["ND"] = time.perf_counter() - t0

    mask = (ts >= window[0]) & (ts <= window[1])
    true = np.column_stack([sim["states"][:, :3], sim["forces"]])
    est = {
        "kinematic": kin,
        "ls": np.column_stack([ls_x[:, :3], ls_x[:, list(LS_FORCE_INDEX)]]),
        "nd": np.column_stack([nd_x[:, :3], nd_F]),
    }
    rmse = {}
    for name, val in est.items():
        keys = RMSE_KEYS[: val.shape[1]]
        rmse[name] = {key: _rmse(val[:, j], true[:, j], mask) for j, key in enumerate(keys)}
    diverged_by = {"ls": _diverged(ls_x), "nd": _diverged(nd_x)}
    return {
        "rmse": rmse,
        "diverged": any(diverged_by.values()),
        "diverged_by": diverged_by,
        "times": times,
        "sim": sim,
        "z": z,
        "kin": kin,
        "ls": {"x": ls_x, "pdiag": ls_p},
        "nd": {"x": nd_x, "pdiag": nd_p, "forces": nd_F},
    }


def _print_report(out, e, seed, nd_iterations):
    """Print the stage times, the true-trajectory ranges and the RMSE table."""
    print(f"numpy baseline: e={e} seed={seed} nd_iterations={nd_iterations}")
    for stage, seconds in out["times"].items():
        print(f"  time {stage:<18s} {seconds:8.3f} s")
    s = out["sim"]["states"]
    print(
        f"  true: vx(3 s)={s[-1, 0]:.3f} m/s, vy in [{s[:, 1].min():.3f}, {s[:, 1].max():.3f}]"
        f" m/s, r in [{s[:, 2].min():.3f}, {s[:, 2].max():.3f}] rad/s"
    )
    print("  RMSE over t in [0.5, 3.0] s:")
    print("  " + f"{'':<10s}" + "".join(f"{k:>10s}" for k in RMSE_KEYS) + "  diverged")
    for name, row in out["rmse"].items():
        cells = "".join(f"{row[k]:10.4g}" if k in row else f"{'-':>10s}" for k in RMSE_KEYS)
        flag = out["diverged_by"].get(name, "")
        print(f"  {name:<10s}{cells}  {flag}")


def main(argv=None):
    """Command-line entry point: time :func:`run_pipeline` and print the RMSE table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--e", type=float, default=0.1, help="initial-state offset")
    parser.add_argument("--seed", type=int, default=0, help="sensor-noise seed")
    parser.add_argument("--nd-iterations", type=int, default=1, help="ND update iterations")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    out = run_pipeline(e=args.e, seed=args.seed, nd_iterations=args.nd_iterations)
    total = time.perf_counter() - t0
    _print_report(out, args.e, args.seed, args.nd_iterations)
    print(f"  total wall time {total:.3f} s")


if __name__ == "__main__":
    main()
