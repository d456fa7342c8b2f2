"""The continuous-time (Kalman-Bucy) EKF of the thesis, eqs (47)-(49) and (59)-(61).

`run_filter` (the package default) is continuous-discrete: it predicts between samples and
updates at each sample. This module is the thesis' own form, kept for parity (MODEL.md
section 7): one ODE for the estimate and its covariance,

    x_hat' = f(x_hat, u) + K (z - h(x_hat, u)),     K = P H^T Rc^-1,
    P'     = A P + P A^T + L Q L^T - K Rc K^T,       (K Rc K^T = P H^T Rc^-1 H P)

(eqs (49), (61) with the erratum K R K^-1 -> K R K^T), integrated by an adaptive diffrax
solver over the whole record. The ODE state is the concatenation [x_hat, vec(P)].

Sampled signals. Between samples z and u are held (zero-order hold). The interval
(t_k, t_{k+1}] assimilates sample k+1 (z_{k+1} with h(., u_{k+1})) while the dynamics use
u_k, the pairing `run_filter` uses (its prediction holds u_k, its update at t_{k+1} uses
z_{k+1}, u_{k+1}), so the two agree to O(dt). The sample times are the controller's
`jump_ts`: no step straddles a sample, and the solver restarts on the right side of each.

Noise densities. R is the model's per-sample covariance. A discrete white sequence of
variance R at interval dt has the same low-frequency power spectral density as continuous
white noise of density R dt (both give the same variance, R dt / T, of a T-second average),
so the filter uses Rc = R dt, dt the current sample interval. A measured input's noise
(`model.input_noise`, held over dt) likewise enters as densities: D Sigma_u D^T dt in Rc and
B Sigma_u B^T dt in the process noise (`run_filter` adds B Sigma_u B^T dt^2 per interval).

Stiffness and the solver. P0 = 1e6 against Rc = 1e-5 * 1e-3 makes the start extremely
stiff: the covariance collapses like P(t) ~ Rc / (H^2 t) from t0 ~ Rc / (H^2 P0) ~ 1e-14 s,
and the gain's rate K H ~ 1/t. That transient is self-similar: an explicit solver follows it
with steps ~ t that grow geometrically (tens of steps from 1e-14 s to 1e-4 s); afterwards
the closed loop's rate is ~ 2 sqrt(Q/Rc) H ~ 1e4 /s, within the explicit stability limit at
the few steps per 1 ms sample that the hold forces anyway. An implicit solver
(`diffrax.Kvaerno5`) needs the Jacobian of the (n + n^2)-state field and an LU per step
(n = 17: 306 x 306); on the LS filter it did not finish a 50-sample record in two CPU
minutes, for no fewer steps. So the default solver is the explicit `diffrax.Dopri5` (the
Dormand-Prince pair of MATLAB's ode45, which the thesis used) with a max-norm error test
(ode45's per-component test), which keeps Table 3 comparable.

What an explicit step does fail at is the start transient: a step that overshoots leaves
the model's range or makes the covariance indefinite. Such a stage gets an infinite
derivative and `_error_norm` turns the resulting NaN error into a rejection (diffrax would
otherwise propose a NaN step and stall), so the step is retried smaller. With that, both
forms run the thesis manoeuvre at 8e-4 (benchmarks/bench_continuous.py). The default
`form="information"` integrates Y = P^-1, normalised by the prior,

    Y' = -Y A - A^T Y - Y G Y + H^T Rc^-1 H,     x_hat' = f + Y^-1 H^T Rc^-1 (z - h),

whose start is not stiff at all (Y grows linearly from P0^-1), and whose relative
tolerance acts on the well-determined directions (large Y). Both forms solve the same
Riccati equation (a test checks both against the continuous algebraic Riccati equation).

Batching. `run_continuous_filter` `jit`s and `vmap`s. A vmapped adaptive solve is one
while-loop: every run takes a step per iteration until the slowest run has finished, so a
batch costs (most steps of any run) x (batch) lanes of work, not the sum of the runs' steps.
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._linalg import cho_solve_unrolled, cholesky_unrolled, spd_inverse_unrolled, symmetrize
from .._solver_stats import SolveStatistics, no_host_callbacks, save_at, solve_statistics
from .._types import ArrayLike, Float, ScalarLike
from ._innovation import gain, innovation_terms, is_healthy, masked_measurement, output_moments
from .ekf import AbstractDesignModel, FilterResult, _check_run_inputs

FORMS = ("covariance", "information")


# The step statistics and outcome of one continuous-time filter solve (cf. Table 3): the
# statistics every adaptive solve of the package reports (`_solver_stats.SolveStatistics`).
# The mean step is (t_end - t0) / num_accepted, as ode45's statistics give it; steps clipped
# a hair before a sample time are left out of min_step; `failure_message(result)` says what
# a non-zero result code means.
ContinuousStats = SolveStatistics


class ContinuousOptions(eqx.Module):
    """How `run_continuous_filter` integrates (the estimators' `continuous=` argument).

    Attributes:
        rtol, atol: the solver's tolerances (thesis: ode45 at RelTol = AbsTol = 8e-4).
        form: "information" (default) or "covariance" (the thesis' P equation).
        max_steps: the solver's step budget per run.
        record_steps: record step times, for `ContinuousStats.min_step`.
    """

    rtol: float = 8e-4
    atol: float = 8e-4
    form: str = eqx.field(static=True, default="information")
    max_steps: int = eqx.field(static=True, default=100_000)
    record_steps: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        if self.form not in FORMS:
            raise ValueError(f"form must be one of {FORMS}, got {self.form!r}.")
        for name in ("rtol", "atol"):
            value = getattr(self, name)
            if isinstance(value, int | float) and not value > 0:
                raise ValueError(f"{name} must be > 0, got {value}.")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}.")

    def as_kwargs(self) -> dict:
        """The keyword arguments of `run_continuous_filter`."""
        return {"rtol": self.rtol, "atol": self.atol, "form": self.form,
                "max_steps": self.max_steps, "record_steps": self.record_steps}  # fmt: skip


# This module's own result code (diffrax's are >= 0): sample times that are not strictly
# increasing, found inside a compiled program (`run_continuous_filter` checks concrete
# times on the host first; a traced check would be a host callback).
UNORDERED_TIMES = -1


def failure_message(code) -> str:
    """diffrax's explanation of a result code of `ContinuousStats.result` (or this
    module's, `UNORDERED_TIMES`)."""
    messages = diffrax.RESULTS._index_to_message
    code = int(code)
    if code == UNORDERED_TIMES:
        return ("the sample times ts are not strictly increasing and finite; sort the "
                "record and drop repeated times")  # fmt: skip
    if 0 <= code < len(messages):
        return messages[code] or "success"
    return f"unknown diffrax result code {code}"


class ContinuousSolveError(RuntimeError):
    """Raised by `check_solves` when some continuous-time filter solves failed."""


def solve_failures(stats: ContinuousStats, *, labels=None) -> list[str]:
    """One line per failed run (any batch shape): which run, why, after how many steps.

    Args:
        stats: the stats of one run or of a vmapped batch.
        labels: optional callable index-tuple -> str naming a run (e.g. offset and seed).

    Returns:
        The lines, empty when every solve reached the final time.
    """
    success = np.asarray(stats.success)
    codes = np.broadcast_to(np.asarray(stats.result), success.shape)
    steps = np.broadcast_to(np.asarray(stats.num_steps), success.shape)
    reached = np.broadcast_to(np.asarray(stats.t_end), success.shape)
    lines = []
    failed = zip(*np.nonzero(~success), strict=True) if success.ndim else [()] * int(~success)
    for idx in failed:
        idx = tuple(int(i) for i in idx)
        name = labels(idx) if labels is not None else (f"run {idx}" if idx else "the run")
        lines.append(
            f"{name}: {failure_message(codes[idx])} (after {int(steps[idx])} steps, at "
            f"t = {float(reached[idx]):.6g} s)"
        )
    return lines


def check_solves(stats: ContinuousStats, *, labels=None) -> None:
    """Raise `ContinuousSolveError` naming every failed run (any batch shape) and why.

    Args:
        stats: the stats of one run or of a vmapped batch.
        labels: optional callable index-tuple -> str naming a run (e.g. offset and seed).

    Raises:
        ContinuousSolveError: when any run did not reach the final time.
    """
    lines = solve_failures(stats, labels=labels)
    if not lines:
        return
    raise ContinuousSolveError(
        f"{len(lines)} of {max(np.size(stats.success), 1)} continuous-time filter solves "
        "failed:\n  "
        + "\n  ".join(lines)
        + "\nIncrease max_steps, loosen rtol/atol, or use form='information'."
    )


def _error_norm(error):
    # ode45's per-component (max) test. A step through an undefined region (an infinite
    # stage derivative, see `_vector_field`) has a NaN error; diffrax would then propose a
    # NaN step and stall, so it counts as infinite: rejected, and the step shrinks. The NaN
    # is replaced before the reduction: XLA's CPU max-reduction does not always propagate
    # NaN (in a 64-lane vmapped solve an all-NaN error reduced to -inf, which diffrax
    # accepted, and every step after it kept the same size).
    def leaf_max(leaf):
        magnitude = jnp.abs(leaf)
        return jnp.max(jnp.where(jnp.isnan(magnitude), jnp.inf, magnitude), initial=0.0)

    return jnp.max(jnp.stack([leaf_max(leaf) for leaf in jax.tree.leaves(error)]))


def _pieces(model, x, u_dyn, u_meas, z, dt):
    """f, A, G on one interval and its masked measurement with the density Rc = R dt."""
    fx = model.dynamics(x, u_dyn)
    A = jax.jacfwd(model.dynamics)(x, u_dyn)
    L = model.noise_input(x, u_dyn)
    G = L @ model.continuous_process_noise() @ L.T
    Sigma_u = model.input_noise()
    if Sigma_u is not None:
        B = jax.jacfwd(model.dynamics, argnums=1)(x, u_dyn)
        G = G + dt * (B @ Sigma_u @ B.T)
    meas = masked_measurement(model, x, u_meas, z, interval=dt, joint_input_pass=False)
    return fx, A, G, meas


def _vector_field(t, y, args):
    model, ts, us, zs, form, scale = args
    n = len(model.state_names)
    # Interval (t_{j-1}, t_j]; with jump_ts at the samples a step ends just before t_j and
    # the next starts just after it, so `side="left"` picks the right interval.
    j = jnp.clip(jnp.searchsorted(ts, t, side="left"), 1, ts.shape[0] - 1)
    dt = ts[j] - ts[j - 1]
    x, M = y[:n], y[n:].reshape(n, n)
    fx, A, G, meas = _pieces(model, x, us[j - 1], us[j], zs[j], dt)
    innovation, H, Rc = meas.innovation, meas.H, meas.R
    chol_R = cholesky_unrolled(Rc)
    if form == "covariance":
        P = M
        K = gain(chol_R, H, P)
        x_dot = fx + K @ innovation
        AP = A @ P
        M_dot = symmetrize(AP + AP.T + G - K @ Rc @ K.T)
        healthy = is_healthy(model, x, P)
    else:
        # M = scale * Y, scale_ij = s_i s_j with s = sqrt(diag P0) (see `_solve`).
        Y = M / scale
        chol_Y = cholesky_unrolled(Y)
        x_dot = (
            fx
            + cho_solve_unrolled(chol_Y, H.T @ cho_solve_unrolled(chol_R, innovation[:, None]))[
                :, 0
            ]
        )
        YA = Y @ A
        Y_dot = -YA - YA.T - Y @ G @ Y + H.T @ cho_solve_unrolled(chol_R, H)
        M_dot = symmetrize(Y_dot * scale)
        healthy = is_healthy(model, x, Y) & jnp.all(jnp.isfinite(chol_Y))
    dy = jnp.concatenate([x_dot, M_dot.reshape(-1)])
    # A stage outside the model's range (an explicit step overshooting the start transient)
    # gets an infinite derivative: the step's error is infinite and the controller rejects
    # it and retries smaller. A run that truly diverges then exhausts max_steps and is
    # reported as failed (see `check_solves`), never as NaNs.
    return jnp.where(healthy, dy, jnp.inf)


def _solve(model, x0, P0, ts, us, zs, *, rtol, atol, solver, form, max_steps, record_steps):
    """The diffrax solve of [x_hat, vec(M)] over the record; (solution, scale of M)."""
    n, T = x0.shape[0], ts.shape[0]
    # The information form integrates Y = P^-1 normalised by the prior, M_ij = s_i s_j Y_ij
    # with s = sqrt(diag P0) (M0 = the inverse correlation, I for a diagonal P0): the
    # absolute tolerance then means "relative to the prior's information", not 8e-4 against
    # a Y of 1e-6 (which left the start uncontrolled and let Y turn indefinite).
    s = jnp.sqrt(jnp.diagonal(P0))
    scale = jnp.outer(s, s) if form == "information" else jnp.ones((n, n), P0.dtype)
    M0 = P0 if form == "covariance" else spd_inverse_unrolled(P0) * scale
    y0 = jnp.concatenate([x0, symmetrize(M0).reshape(-1)])
    controller = diffrax.ClipStepSizeController(
        diffrax.PIDController(rtol=rtol, atol=atol, norm=_error_norm),
        jump_ts=ts[1:-1] if T > 2 else None,
    )
    # No host callback in the program (diffrax's `error_if` input checks trace as NaN
    # poisoning; `run_continuous_filter` checked concrete inputs on the host and a failed
    # solve is a result flag), so JAX can keep it in the persistent compilation cache.
    with no_host_callbacks():
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(_vector_field),
            diffrax.Dopri5() if solver is None else solver,
            t0=ts[0],
            t1=ts[-1],
            dt0=None,
            y0=y0,
            args=(model, ts, us, zs, form, scale),
            saveat=save_at(ts, record_steps=record_steps),
            stepsize_controller=controller,
            max_steps=max_steps,
            throw=False,
        )
    return sol, scale


def _covariances(Ms, form, scale):
    """P at the samples from the saved M (the information form inverts, NaN where M is not
    finite)."""
    if form == "covariance":
        return jax.vmap(symmetrize)(Ms)
    n = Ms.shape[-1]
    finite = jnp.all(jnp.isfinite(Ms), axis=(1, 2))
    safe = jnp.where(finite[:, None, None], Ms, jnp.eye(n, dtype=Ms.dtype))
    return jnp.where(
        finite[:, None, None], jax.vmap(lambda M: spd_inverse_unrolled(M) * scale)(safe), jnp.nan
    )


def _hold_last_good(model, xs, Ps, x0, P0, success):
    """(xs, Ps) held at the last good estimate from the first unhealthy sample on (the prior
    if none), with (diverged, diverged_index) as `FilterResult` reports them."""
    T = xs.shape[0]
    healthy = jax.vmap(lambda x, P: is_healthy(model, x, P))(xs, Ps)
    first_bad = jnp.where(jnp.all(healthy), T, jnp.argmin(healthy)).astype(jnp.int32)
    diverged = ~success | (first_bad < T)
    keep = jnp.arange(T, dtype=jnp.int32) < first_bad
    last = jnp.maximum(first_bad - 1, 0)
    x_good = jnp.where(first_bad > 0, xs[last], x0)
    P_good = jnp.where(first_bad > 0, Ps[last], P0)
    xs = jnp.where(keep[:, None], xs, x_good)
    Ps = jnp.where(keep[:, None, None], Ps, P_good)
    index = jnp.where(diverged, jnp.minimum(first_bad, T - 1), T).astype(jnp.int32)
    return xs, Ps, diverged, index


def _at_sample(model, x, P, u, z):
    """Outputs with their std, and the residual's innovation terms, at one sample."""
    y, y_std = output_moments(model, x, P, u)
    _, info = innovation_terms(P, masked_measurement(model, x, u, z, joint_input_pass=False))
    return y, y_std, info


def run_continuous_filter(
    model: AbstractDesignModel,
    x0: Float[ArrayLike, " n"],
    P0: Float[ArrayLike, "n n"],
    ts: Float[ArrayLike, " T"],
    us: Float[ArrayLike, "T p"],
    zs: Float[ArrayLike, "T m"],
    *,
    rtol: ScalarLike = 8e-4,
    atol: ScalarLike = 8e-4,
    solver: diffrax.AbstractAdaptiveSolver | None = None,
    form: str = "information",
    max_steps: int = 100_000,
    record_steps: bool = True,
    full_covariance: bool = False,
) -> tuple[FilterResult, ContinuousStats]:
    """Run the continuous-time (Kalman-Bucy) EKF, eqs (47)-(49)/(59)-(61), over one record.

    The prior (x0, P0) is the estimate at ts[0] (the first sample's z is not used); the ODE
    is integrated to ts[-1] and saved at every sample time. See the module docstring for
    the hold, the density Rc = R dt and the solver choice. `jit` and `vmap` freely; the solve
    never raises (diffrax `throw=False`): a failed run is flagged (`stats.success`,
    `stats.result`, `result.diverged`) and holds its last good estimate; call
    `check_solves(stats)` for an error naming the failed runs.

    Args:
        model: the design model. x0: (n,) prior mean. P0: (n, n) prior covariance.
        ts: (T,) strictly increasing sample times [s], T >= 2. us: (T, p) inputs.
        zs: (T, m) measurements (NaN = missing).
        rtol, atol: the solver's tolerances (thesis: 8e-4, ode45's RelTol = AbsTol).
        solver: a diffrax adaptive solver (default `diffrax.Dopri5()`, ode45's pair).
        form: "information" (integrate Y = P^-1 scaled by the prior; default) or
            "covariance" (integrate P, as the thesis does); see the module docstring.
        max_steps: the solver's step budget.
        record_steps: record step times for `min_step` (max_steps floats of memory per run).
        full_covariance: also return P at every sample.

    Returns:
        (FilterResult at the sample times, ContinuousStats). The innovation, S = H P H^T + R,
        NIS and log-likelihood are evaluated at the estimate at each sample (a residual, not
        a one-step-ahead innovation).

    Example:
        >>> result, stats = run_continuous_filter(model, x0, P0, ts, us, zs)  # doctest: +SKIP
        >>> check_solves(stats)  # doctest: +SKIP
    """
    if form not in FORMS:
        raise ValueError(f"form must be one of {FORMS}, got {form!r}.")
    if np.shape(ts)[:1] and np.shape(ts)[0] < 2:
        raise ValueError("the continuous-time filter needs at least 2 sample times.")
    _check_run_inputs(model, x0, P0, ts, us, zs)
    ts = jnp.asarray(ts, float)
    x0 = jnp.asarray(x0, float)
    P0 = jnp.asarray(P0, float)
    us = jnp.asarray(us, float)
    zs = jnp.asarray(zs, float)
    n, T = x0.shape[0], ts.shape[0]
    sol, scale = _solve(
        model, x0, P0, ts, us, zs, rtol=rtol, atol=atol, solver=solver, form=form,
        max_steps=max_steps, record_steps=record_steps,
    )  # fmt: skip
    ys = sol.ys[0]
    solved = solve_statistics(sol, ts[0], ts[-1], record_steps=record_steps, skip_slivers=True)
    # Traced times were not checked on the host (diffrax's checks only poison with NaN).
    ordered = jnp.all(jnp.isfinite(ts)) & jnp.all(ts[1:] > ts[:-1])
    solved = eqx.tree_at(
        lambda s: (s.success, s.result), solved,
        (solved.success & ordered, jnp.where(ordered, solved.result, UNORDERED_TIMES)),
    )  # fmt: skip
    xs, Ps, diverged, diverged_index = _hold_last_good(
        model, ys[:, :n], _covariances(ys[:, n:].reshape(T, n, n), form, scale), x0, P0,
        solved.success,
    )  # fmt: skip
    y, y_std, info = jax.vmap(lambda x, P, u, z: _at_sample(model, x, P, u, z))(xs, Ps, us, zs)
    result = FilterResult(
        ts=ts,
        x=xs,
        P_diag=jnp.diagonal(Ps, axis1=1, axis2=2),
        P=Ps if full_covariance else None,
        outputs=y,
        outputs_std=y_std,
        innovation=info.innovation,
        innovation_cov=info.innovation_cov,
        loglik=info.loglik,
        nis=info.nis,
        num_measured=info.num_measured,
        diverged=diverged,
        diverged_index=diverged_index,
    )
    return result, solved


def summarize_stats(stats: ContinuousStats) -> dict:
    """Table-3-like summary of a batch of solves (any batch shape), JSON-ready.

    Returns:
        {"runs", "failed", "accepted_mean", "rejected_mean", "min_step" (smallest over the
        runs) [s], "mean_step" (mean over the runs) [s], "t_end_min" (the earliest time a
        run reached) [s]}.
    """
    ok = np.asarray(stats.success).reshape(-1)
    return {
        "runs": int(ok.size),
        "failed": int((~ok).sum()),
        "accepted_mean": float(np.mean(np.asarray(stats.num_accepted))),
        "rejected_mean": float(np.mean(np.asarray(stats.num_rejected))),
        "min_step": float(np.nanmin(np.asarray(stats.min_step))),
        "mean_step": float(np.mean(np.asarray(stats.mean_step))),
        "t_end_min": float(np.min(np.asarray(stats.t_end))),
    }
