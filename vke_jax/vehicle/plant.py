"""The 9-state true vehicle model and `simulate` (thesis eqs (1)-(26), MODEL.md sec. 3-5).

State x = [vx, vy, r, omega_f, omega_r, z_s, theta, z_s_dot, theta_dot] in
[m/s, m/s, rad/s, rad/s, rad/s, m, rad, m/s, rad/s].
"""

import contextlib

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import check_finite, check_increasing, is_concrete
from .._solver_stats import failure_message, no_host_callbacks, save_at, solve_statistics
from .._types import Array, ArrayLike, Bool, Float, Int, RealLike, ScalarLike
from ..exported_programs import persistent_program
from .body import (
    heave_pitch_accelerations,
    normal_loads,
    planar_accelerations,
    suspension_forces,
    wheel_accelerations,
)
from .maneuvers import AbstractManeuver
from .params import VehicleParams
from .tire import TireParams, tire_forces

STATE_NAMES = ("vx", "vy", "r", "omega_f", "omega_r", "z_s", "theta", "z_s_dot", "theta_dot")
FORCE_NAMES = ("Fxf", "Fyf", "Fxr", "Fyr")
# Below this longitudinal speed the slips (divided by the contact speed) are ill-conditioned
# and the thesis' model is not meant to be used: the car is essentially stopped.
MIN_SPEED = 1.0
DEFAULT_TOLERANCE = 1e-8  # `simulate`'s rtol and atol
DEFAULT_MAX_STEPS = 16384
SPEED_MESSAGE = f"vx0 must be >= MIN_SPEED = {MIN_SPEED} m/s."


def initial_state(
    vx0: ScalarLike = 25.0, vehicle: VehicleParams | None = None
) -> Float[Array, " 9"]:
    """The thesis' initial state, eq (36): rolling straight at `vx0` [m/s], wheels free-rolling."""
    vehicle = VehicleParams() if vehicle is None else vehicle
    omega = vx0 / vehicle.Rw
    zero = jnp.zeros(())
    return jnp.stack([jnp.asarray(vx0, float), zero, zero, omega, omega, zero, zero, zero, zero])


class PlantOutputs(eqx.Module):
    """Everything the plant computes at one instant, besides the state derivative.

    Attributes:
        forces: (4,) tire forces [Fxf, Fyf, Fxr, Fyr] [N].
        loads: (2,) normal loads [Fzf, Fzr] [N].
        accelerations: (2,) sensed accelerations [ax, ay] [m/s^2] (eqs (11)-(12)).
    """

    forces: Float[Array, " 4"]
    loads: Float[Array, " 2"]
    accelerations: Float[Array, " 2"]


def plant_dynamics(
    x: Float[Array, " 9"],
    delta: ScalarLike,
    Tb: ScalarLike,
    lam: ScalarLike,
    vehicle: VehicleParams,
    tire: TireParams,
) -> tuple[Float[Array, " 9"], PlantOutputs]:
    """The plant's vector field x_dot = f(x, u1) and its outputs, eqs (1)-(26).

    Args:
        x: state (9,), see the module docstring.
        delta: steer angle [rad]. Tb: total brake torque [N m]. lam: friction scale [-].
        vehicle, tire: parameters.

    Returns:
        (x_dot (9,), PlantOutputs).
    """
    vx, vy, r, wf, wr, zs, theta, zs_dot, theta_dot = x
    Sf, Sr = suspension_forces(zs, theta, zs_dot, theta_dot, vehicle)
    Fzf, Fzr = normal_loads(Sf, Sr, vehicle)
    forces = tire_forces(vx, vy, r, wf, wr, delta, Fzf, Fzr, lam, vehicle, tire)
    vx_dot, vy_dot, r_dot, ax, ay = planar_accelerations(vx, vy, r, delta, forces, vehicle)
    wf_dot, wr_dot = wheel_accelerations(forces[0], forces[2], Tb, vehicle)
    zs_ddot, theta_ddot = heave_pitch_accelerations(Sf, Sr, delta, forces, vehicle)
    x_dot = jnp.stack(
        [vx_dot, vy_dot, r_dot, wf_dot, wr_dot, zs_dot, theta_dot, zs_ddot, theta_ddot]
    )
    outputs = PlantOutputs(
        forces=jnp.stack(forces), loads=jnp.stack([Fzf, Fzr]), accelerations=jnp.stack([ax, ay])
    )
    return x_dot, outputs


def plant_vector_field(t, x, args):
    """diffrax vector field: args = (vehicle, tire, maneuver)."""
    vehicle, tire, maneuver = args
    delta, Tb, lam = maneuver.inputs(t)
    return plant_dynamics(x, delta, Tb, lam, vehicle, tire)[0]


class SolverStats(eqx.Module):
    """Step statistics of one adaptive solve (as the thesis' Table 3 reports).

    Attributes:
        num_steps: steps attempted. num_accepted, num_rejected: accepted / rejected steps.
        min_step, mean_step: smallest and mean accepted step [s] (NaN when not recorded).
        success: whether the solve reached the final time (with `throw=False`, also False
            for an initial speed below `MIN_SPEED`, which is then not raised).
        result: diffrax's result code (0 = success; `failure_message` says what it means).
    """

    num_steps: Int[Array, ""]
    num_accepted: Int[Array, ""]
    num_rejected: Int[Array, ""]
    min_step: Float[Array, ""]
    mean_step: Float[Array, ""]
    success: Bool[Array, ""]
    result: Int[Array, ""]


class Trajectory(eqx.Module):
    """A simulated run sampled at the sensor times.

    Attributes:
        ts: (T,) sample times [s].
        states: (T, 9) true states (see `STATE_NAMES`).
        forces: (T, 4) tire forces [Fxf, Fyf, Fxr, Fyr] [N].
        loads: (T, 2) normal loads [Fzf, Fzr] [N].
        accelerations: (T, 2) [ax, ay] [m/s^2], eqs (11)-(12).
        inputs: (T, 2) [delta [rad], Tb [N m]].
        lam: (T,) friction scale [-].
        stats: the solver's step statistics.

    At a manoeuvre's jump time, the row shows the manoeuvre's own value at that instant (its
    docstring says which side); states are continuous there.
    """

    ts: Float[Array, " T"]
    states: Float[Array, "T 9"]
    forces: Float[Array, "T 4"]
    loads: Float[Array, "T 2"]
    accelerations: Float[Array, "T 2"]
    inputs: Float[Array, "T 2"]
    lam: Float[Array, " T"]
    stats: SolverStats


def sample_times(rate: RealLike = 1000.0, duration: RealLike = 3.0) -> Float[Array, " T"]:
    """Sample times t = 0, 1/rate, ..., up to `duration` inclusive [s].

    Args:
        rate: sample rate [Hz], > 0 (a Python number: it sets the array length).
        duration: run length [s], > 0.

    Returns:
        (floor(duration * rate + 1e-9) + 1,) times; 3001 at 1000 Hz over 3 s.
    """
    rate, duration = float(rate), float(duration)
    if not rate > 0 or not np.isfinite(rate):
        raise ValueError(f"the sample rate must be a positive number of Hz, got {rate}.")
    if not duration > 0 or not np.isfinite(duration):
        raise ValueError(f"the duration must be a positive number of seconds, got {duration}.")
    n = int(np.floor(duration * rate + 1e-9)) + 1
    return jnp.arange(n, dtype=float) / rate


def _check_ts(ts) -> None:
    if not is_concrete(ts):
        return
    arr = np.asarray(ts, float)
    if arr.ndim != 1 or arr.size < 2:
        raise ValueError(f"sample times must be a 1-D array of at least 2 times, got {arr.shape}.")
    check_finite("sample times", arr)
    if arr[0] < 0:
        raise ValueError(f"sample times must start at t >= 0, got {arr[0]}.")
    check_increasing(
        "sample times", arr,
        message=lambda i, t_i, _: f"sample times must be strictly increasing; sample {i} "
        f"(t = {t_i}) does not increase. Pass sorted, distinct times.",
    )  # fmt: skip


def _check_x0(x0) -> None:
    if not is_concrete(x0):
        return
    arr = np.asarray(x0, float)
    if arr.shape != (9,):
        raise ValueError(
            f"x0 must have shape (9,) = {list(STATE_NAMES)}, got {arr.shape}. For a batch, "
            "use jax.vmap over simulate."
        )
    check_finite("x0", arr)
    if arr[0] < MIN_SPEED:
        raise ValueError(
            f"x0[0] = vx0 = {arr[0]} m/s: the slips are undefined at low speed; vx0 must be "
            f">= MIN_SPEED = {MIN_SPEED} m/s."
        )


def simulate(
    vehicle: VehicleParams,
    tire: TireParams,
    maneuver: AbstractManeuver,
    x0: Float[ArrayLike, " 9"] | None = None,
    *,
    rate: RealLike = 1000.0,
    duration: RealLike = 3.0,
    ts: Float[ArrayLike, " T"] | None = None,
    rtol: ScalarLike = DEFAULT_TOLERANCE,
    atol: ScalarLike = DEFAULT_TOLERANCE,
    solver: diffrax.AbstractAdaptiveSolver | None = None,
    max_steps: int = DEFAULT_MAX_STEPS,
    record_steps: bool = True,
    throw: bool = True,
) -> Trajectory:
    """Simulate the true vehicle, saving at the sensor sample times.

    Uses diffrax with an adaptive solver (default `Tsit5`) and a PID step-size controller
    that steps exactly to the manoeuvre's jump times (so no step straddles a jump). It `jit`s,
    `vmap`s over any numeric leaf of the arguments, and differentiates (reverse mode through
    `diffrax.RecursiveCheckpointAdjoint`).

    Args:
        vehicle: vehicle parameters.
        tire: the tire law: `BurckhardtParams` or `MagicFormulaParams`, or a (front, rear)
            pair of them (`tire_forces`).
        maneuver: the inputs and road friction over time.
        x0: (9,) initial state; default `initial_state(25.0)`, the thesis' eq (36).
        rate: sensor sample rate [Hz] (ignored when `ts` is given).
        duration: run length [s] (ignored when `ts` is given).
        ts: (T,) explicit, strictly increasing sample times [s], starting at t0 = ts[0].
        rtol, atol: the solver's relative/absolute tolerances.
        solver: a diffrax adaptive solver.
        max_steps: the solver's step budget.
        record_steps: record the accepted step times to report min/mean step sizes (costs
            `max_steps` floats of memory per run).
        throw: raise when the solve fails (diffrax's message says why). Called outside a
            trace, the check runs on the host after the solve (a `RuntimeError`), so the
            compiled solve holds no host callback and the persistent compilation cache can
            keep it; under a caller's `jit`/`vmap` it is diffrax's own `throw`. With False
            nothing raises and no host callback is compiled: a failure (or a traced initial
            speed below `MIN_SPEED`) is reported in `stats.success` / `stats.result`, the
            states after it are NaN/inf, and traced sample times that diffrax refuses give
            NaN states; compiled pipelines use this and check the flags on the host.

    Returns:
        A `Trajectory`.

    Example:
        >>> from vke_jax import VehicleParams, BurckhardtParams, ThesisManeuver, simulate
        >>> traj = simulate(VehicleParams(), BurckhardtParams(), ThesisManeuver())
        >>> traj.states.shape
        (3001, 9)
    """
    ts = sample_times(rate, duration) if ts is None else jnp.asarray(ts, float)
    _check_ts(ts)
    x0 = initial_state(25.0, vehicle) if x0 is None else jnp.asarray(x0, float)
    _check_x0(x0)
    # Tolerances may be traced (e.g. swept under one `jit`); then only concrete ones are checked.
    if is_concrete((rtol, atol)) and not (float(rtol) > 0 and float(atol) > 0):
        raise ValueError(f"rtol and atol must be > 0, got rtol={rtol}, atol={atol}.")
    # Outside a trace the inputs are checked above and the solve's outcome below, on the
    # host: a host callback (error_if, diffrax's throw) would keep the program out of the
    # persistent compilation cache.
    eager = is_concrete((vehicle, tire, maneuver, x0, ts, rtol, atol))
    if throw and not eager:
        x0 = eqx.error_if(x0, x0[0] < MIN_SPEED, SPEED_MESSAGE)

    raises = throw and not eager  # diffrax's own throw, under the caller's trace
    # Called eagerly, the solve is its own program, kept traced on disk where the persistent
    # cache is on (`exported_programs`): a later process loads it instead of tracing
    # diffrax again. The outputs stay outside it, eager: fused into the solve's program they
    # would differ in the last digits.
    solve = _kept_solution if eager else plant_solution
    sol = solve(vehicle, tire, maneuver, x0, ts, rtol=rtol, atol=atol, solver=solver,
                max_steps=max_steps, record_steps=record_steps, throw=raises)  # fmt: skip
    return trajectory_of(sol, vehicle, tire, maneuver, x0, ts, record_steps=record_steps,
                         raise_on_failure=throw and eager, flag_low_speed=not throw)  # fmt: skip


def plant_solution(
    vehicle: VehicleParams,
    tire: TireParams,
    maneuver: AbstractManeuver,
    x0: Float[Array, " 9"],
    ts: Float[Array, " T"],
    *,
    rtol: ScalarLike = DEFAULT_TOLERANCE,
    atol: ScalarLike = DEFAULT_TOLERANCE,
    solver: diffrax.AbstractAdaptiveSolver | None = None,
    max_steps: int = DEFAULT_MAX_STEPS,
    record_steps: bool = True,
    throw: bool = False,
) -> diffrax.Solution:
    """The plant's diffrax solve alone, unchecked: `simulate` without its checks and outputs.

    `simulate` compiles it as its own program when called eagerly and computes the outputs
    with `trajectory_of`.

    Args:
        vehicle, tire, maneuver, rtol, atol, max_steps, record_steps: as in `simulate`.
        x0: (9,) initial state. ts: (T,) sample times [s] (checked by the caller).
        solver: a diffrax adaptive solver (default `Tsit5`).
        throw: diffrax's `throw` (a host callback); False flags a failure in `sol.result`.

    Returns:
        diffrax's `Solution`: `ys[0]` the (T, 9) states at `ts`.
    """
    solver = diffrax.Tsit5() if solver is None else solver
    jumps = jnp.asarray(maneuver.jump_times(), float)
    # diffrax's ClipStepSizeController indexes out of bounds with an empty jump_ts.
    controller = diffrax.ClipStepSizeController(
        diffrax.PIDController(rtol=rtol, atol=atol), jump_ts=jumps if jumps.size else None
    )
    with contextlib.nullcontext() if throw else no_host_callbacks():
        return diffrax.diffeqsolve(
            diffrax.ODETerm(plant_vector_field),
            solver,
            t0=ts[0],
            t1=ts[-1],
            dt0=None,
            y0=x0,
            args=(vehicle, tire, maneuver),
            saveat=save_at(ts, record_steps=record_steps),
            stepsize_controller=controller,
            max_steps=max_steps,
            throw=throw,
        )


_kept_solution = persistent_program(plant_solution)


def trajectory_of(
    sol: diffrax.Solution,
    vehicle: VehicleParams,
    tire: TireParams,
    maneuver: AbstractManeuver,
    x0: Float[Array, " 9"],
    ts: Float[Array, " T"],
    *,
    record_steps: bool = True,
    raise_on_failure: bool = True,
    flag_low_speed: bool = False,
) -> Trajectory:
    """The `Trajectory` of a `plant_solution`: the states and the plant's outputs at `ts`.

    Args:
        sol: `plant_solution(vehicle, tire, maneuver, x0, ts, record_steps=...)`.
        vehicle, tire, maneuver, x0, ts, record_steps: the solve's arguments.
        raise_on_failure: raise `RuntimeError` (diffrax's message) when the solve failed;
            needs a concrete `sol`.
        flag_low_speed: also flag `stats.success` False where x0's vx < `MIN_SPEED`.

    Returns:
        A `Trajectory` of T samples.
    """
    if raise_on_failure and sol.result != diffrax.RESULTS.successful:
        raise RuntimeError(failure_message(sol.result._value))
    states = sol.ys[0]
    inputs = jax.vmap(maneuver.inputs)(ts)
    _, outputs = jax.vmap(plant_dynamics, in_axes=(0, 0, 0, 0, None, None))(
        states, *inputs, vehicle, tire
    )
    # Steps that end a hair before a jump time are clipped by the controller; they are
    # reported like any other accepted step.
    solved = solve_statistics(sol, ts[0], ts[-1], record_steps=record_steps, mean_over_t1=True)
    stats = SolverStats(
        num_steps=solved.num_steps,
        num_accepted=solved.num_accepted,
        num_rejected=solved.num_rejected,
        min_step=solved.min_step,
        mean_step=solved.mean_step,
        success=solved.success & (x0[0] >= MIN_SPEED) if flag_low_speed else solved.success,
        result=solved.result,
    )
    return Trajectory(
        ts=ts,
        states=states,
        forces=outputs.forces,
        loads=outputs.loads,
        accelerations=outputs.accelerations,
        inputs=jnp.stack(inputs[:2], axis=-1),
        lam=inputs[2],
        stats=stats,
    )
