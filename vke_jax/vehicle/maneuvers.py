"""Manoeuvres as data: steer angle, brake torque and road friction scale over time.

A manoeuvre is an `equinox.Module` whose numeric fields are leaves (so a batch of
manoeuvres is a `vmap`) and which says where its signals jump, so that the ODE solver steps
exactly to those instants instead of straddling them. To define a new one, subclass
`AbstractManeuver` in your own code and implement its four methods; nothing in vke_jax
needs editing:

    >>> import jax.numpy as jnp
    >>> class Slalom(AbstractManeuver):
    ...     amplitude: float = 0.03
    ...     def steer(self, t): return self.amplitude * jnp.sin(2 * jnp.pi * 0.5 * t)
    ...     def brake_torque(self, t): return jnp.zeros_like(t)
    ...     def friction_scale(self, t): return jnp.ones_like(t)
    ...     def jump_times(self): return jnp.zeros((0,))

Conventions at a jump (what a sample taken exactly at a jump time shows): each manoeuvre
documents it; the thesis manoeuvre keeps lambda = 1 at t = 0.6 s (it writes "t <= 0.6") and
shows the released inputs at t = 1.8 s (it writes "at t = 1.8 sec these inputs change").
"""

import abc

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._checks import check_finite, check_increasing, check_positive, is_concrete
from .._types import Array, ArrayLike, Float, ScalarLike


class AbstractManeuver(eqx.Module):
    """Interface of a manoeuvre: inputs u1 = [delta, Tb] and the road's lambda over time."""

    @abc.abstractmethod
    def steer(self, t: Float[Array, ""]) -> Float[Array, ""]:
        """Front road-wheel steer angle delta(t) [rad]."""

    @abc.abstractmethod
    def brake_torque(self, t: Float[Array, ""]) -> Float[Array, ""]:
        """Total brake torque Tb(t) [N m], >= 0 (split Kb front, 1-Kb rear)."""

    @abc.abstractmethod
    def friction_scale(self, t: Float[Array, ""]) -> Float[Array, ""]:
        """Road friction scale lambda(t) [-] multiplying the Burckhardt curve."""

    @abc.abstractmethod
    def jump_times(self) -> Float[Array, " jumps"]:
        """Times [s] where any signal jumps or kinks; the solver steps exactly to them."""

    def inputs(self, t: ScalarLike) -> tuple[Float[Array, ""], Float[Array, ""], Float[Array, ""]]:
        """(delta, Tb, lambda) at time t [rad, N m, -]; `t` may be a Python float."""
        t = jnp.asarray(t, dtype=float)
        return (
            jnp.asarray(self.steer(t), dtype=float),
            jnp.asarray(self.brake_torque(t), dtype=float),
            jnp.asarray(self.friction_scale(t), dtype=float),
        )


class ThesisManeuver(AbstractManeuver):
    """The thesis' braking-in-a-turn on a road whose friction drops (MODEL.md section 5).

    delta = `steer_angle`, Tb = `torque` for t < `release_time`, both 0 after;
    lambda = `lam_before` for t <= `drop_time`, `lam_after` after.

    Attributes:
        torque: brake torque while braking [N m] (1400).
        steer_angle: steer angle while braking [rad] (0.05).
        release_time: time the driver releases brake and steer [s] (1.8).
        drop_time: time the road friction drops [s] (0.6).
        lam_before, lam_after: friction scale before and after the drop [-] (1, 0.3/0.85).
    """

    torque: ScalarLike = 1400.0
    steer_angle: ScalarLike = 0.05
    release_time: ScalarLike = 1.8
    drop_time: ScalarLike = 0.6
    lam_before: ScalarLike = 1.0
    lam_after: ScalarLike = 0.3 / 0.85

    def __check_init__(self):
        check_positive("ThesisManeuver.torque", self.torque, allow_zero=True)
        check_positive("ThesisManeuver.lam_before", self.lam_before)
        check_positive("ThesisManeuver.lam_after", self.lam_after)

    def steer(self, t):
        return jnp.where(t < self.release_time, self.steer_angle, 0.0)

    def brake_torque(self, t):
        return jnp.where(t < self.release_time, self.torque, 0.0)

    def friction_scale(self, t):
        return jnp.where(t <= self.drop_time, self.lam_before, self.lam_after)

    def jump_times(self):
        return jnp.stack(
            [jnp.asarray(self.drop_time, float), jnp.asarray(self.release_time, float)]
        )


class StepSteer(AbstractManeuver):
    """Step steer (ISO 7401): delta jumps from 0 to `steer_angle` at `t_step`.

    A sample at exactly `t_step` shows the stepped value. Optional constant brake torque and
    friction scale.

    Attributes:
        steer_angle: road-wheel angle after the step [rad] (0.04).
        t_step: step time [s] (0.5).
        torque: constant brake torque [N m] (0).
        lam: friction scale [-] (1).
    """

    steer_angle: ScalarLike = 0.04
    t_step: ScalarLike = 0.5
    torque: ScalarLike = 0.0
    lam: ScalarLike = 1.0

    def steer(self, t):
        return jnp.where(t >= self.t_step, self.steer_angle, 0.0)

    def brake_torque(self, t):
        return jnp.full_like(t, self.torque)

    def friction_scale(self, t):
        return jnp.full_like(t, self.lam)

    def jump_times(self):
        return jnp.reshape(jnp.asarray(self.t_step, float), (1,))


class SineWithDwell(AbstractManeuver):
    """Sine with dwell, the ESC test of FMVSS No. 126 (NHTSA, 2007).

    A sine of `frequency` (0.7 Hz) starts at `t_start`; after 3/4 of a cycle it holds its
    (negative) peak for `dwell` (0.5 s), then completes the last quarter cycle and returns
    to zero. FMVSS 126 states the amplitude at the steering wheel (a multiple of the angle
    that gives 0.3 g steady state); here `amplitude` is the road-wheel angle [rad].

    Attributes:
        amplitude: road-wheel steer amplitude [rad] (0.08).
        frequency: sine frequency [Hz] (0.7).
        dwell: hold time at the second peak [s] (0.5).
        t_start: start of the sine [s] (0.2).
        lam: friction scale [-] (1).
    """

    amplitude: ScalarLike = 0.08
    frequency: ScalarLike = 0.7
    dwell: ScalarLike = 0.5
    t_start: ScalarLike = 0.2
    lam: ScalarLike = 1.0

    def __check_init__(self):
        check_positive("SineWithDwell.frequency", self.frequency)
        check_positive("SineWithDwell.dwell", self.dwell, allow_zero=True)

    def steer(self, t):
        tau = t - self.t_start
        quarter = 0.25 / self.frequency
        w = 2.0 * jnp.pi * self.frequency
        first = self.amplitude * jnp.sin(w * tau)
        last = self.amplitude * jnp.sin(w * (tau - self.dwell))
        delta = jnp.where(tau < 3 * quarter, first, -self.amplitude)
        delta = jnp.where(tau >= 3 * quarter + self.dwell, last, delta)
        return jnp.where((tau < 0) | (tau > 4 * quarter + self.dwell), 0.0, delta)

    def brake_torque(self, t):
        return jnp.zeros_like(t)

    def friction_scale(self, t):
        return jnp.full_like(t, self.lam)

    def jump_times(self):
        quarter = 0.25 / self.frequency
        t0 = jnp.asarray(self.t_start, float)
        return jnp.stack(
            [t0, t0 + 3 * quarter, t0 + 3 * quarter + self.dwell, t0 + 4 * quarter + self.dwell]
        )


class FrictionStep(AbstractManeuver):
    """Constant steer and brake torque on a road whose lambda steps at `t_step`.

    A sample at exactly `t_step` shows the new friction.

    Attributes:
        lam_before, lam_after: friction scale before/after [-] (1, 0.4).
        t_step: time of the step [s] (1.0).
        steer_angle: constant steer [rad] (0.03). torque: constant brake torque [N m] (800).
    """

    lam_before: ScalarLike = 1.0
    lam_after: ScalarLike = 0.4
    t_step: ScalarLike = 1.0
    steer_angle: ScalarLike = 0.03
    torque: ScalarLike = 800.0

    def steer(self, t):
        return jnp.full_like(t, self.steer_angle)

    def brake_torque(self, t):
        return jnp.full_like(t, self.torque)

    def friction_scale(self, t):
        return jnp.where(t >= self.t_step, self.lam_after, self.lam_before)

    def jump_times(self):
        return jnp.reshape(jnp.asarray(self.t_step, float), (1,))


class FrictionRamp(AbstractManeuver):
    """Constant steer and brake on a road whose lambda ramps linearly over [t_start, t_end].

    Attributes:
        lam_before, lam_after: friction scale before/after [-] (1, 0.4).
        t_start, t_end: ramp start and end [s] (0.8, 1.6), t_end > t_start.
        steer_angle: constant steer [rad] (0.03). torque: constant brake torque [N m] (800).
    """

    lam_before: ScalarLike = 1.0
    lam_after: ScalarLike = 0.4
    t_start: ScalarLike = 0.8
    t_end: ScalarLike = 1.6
    steer_angle: ScalarLike = 0.03
    torque: ScalarLike = 800.0

    def __check_init__(self):
        check_positive("FrictionRamp.t_end - t_start", self.t_end - self.t_start)

    def steer(self, t):
        return jnp.full_like(t, self.steer_angle)

    def brake_torque(self, t):
        return jnp.full_like(t, self.torque)

    def friction_scale(self, t):
        frac = jnp.clip((t - self.t_start) / (self.t_end - self.t_start), 0.0, 1.0)
        return self.lam_before + frac * (self.lam_after - self.lam_before)

    def jump_times(self):
        return jnp.stack([jnp.asarray(self.t_start, float), jnp.asarray(self.t_end, float)])


class TabulatedManeuver(AbstractManeuver):
    """A manoeuvre from a user's sampled input table (e.g. a logged drive).

    Between samples the signals are held (`interpolation="zoh"`, a sample at a table time
    shows that row) or linearly interpolated (`"linear"`); outside the table the end values
    are held. Every table time is given to the solver as a jump/kink time.

    Args (fields):
        times: sample times, shape (n,), strictly increasing [s].
        delta: steer angle, shape (n,) [rad].
        Tb: brake torque, shape (n,) [N m].
        lam: friction scale, shape (n,) [-]; defaults to ones.
        interpolation: "zoh" or "linear" (static).

    Example:
        >>> import numpy as np
        >>> t = np.linspace(0, 3, 31)
        >>> m = TabulatedManeuver(t, 0.02 * np.sin(t), np.zeros(31))
    """

    times: Float[Array, " n"]
    delta: Float[Array, " n"]
    Tb: Float[Array, " n"]
    lam: Float[Array, " n"]
    interpolation: str = eqx.field(static=True)

    def __init__(
        self,
        times: Float[ArrayLike, " n"],
        delta: Float[ArrayLike, " n"],
        Tb: Float[ArrayLike, " n"],
        lam: Float[ArrayLike, " n"] | None = None,
        *,
        interpolation: str = "zoh",
    ):
        if interpolation not in ("zoh", "linear"):
            raise ValueError(f"interpolation must be 'zoh' or 'linear', got {interpolation!r}.")
        columns = {"times": times, "delta": delta, "Tb": Tb}
        if lam is not None:
            columns["lam"] = lam
        if all(is_concrete(v) for v in columns.values()):
            shapes = {k: np.shape(v) for k, v in columns.items()}
            n = shapes["times"]
            if len(n) != 1 or n[0] < 2:
                raise ValueError(f"times must be a 1-D array of at least 2 samples, got {n}.")
            for name, shape in shapes.items():
                if shape != n:
                    raise ValueError(f"{name} has shape {shape}, expected {n} like times.")
            for name, value in columns.items():
                check_finite(f"TabulatedManeuver.{name}", value)
            check_increasing(
                "TabulatedManeuver.times", times,
                message=lambda i, t_i, _: "TabulatedManeuver.times must be strictly "
                f"increasing; sample {i} (t = {t_i}) does not increase.",
            )  # fmt: skip
            if lam is not None:
                check_positive("TabulatedManeuver.lam", lam)
        self.times = jnp.asarray(times, float)
        self.delta = jnp.asarray(delta, float)
        self.Tb = jnp.asarray(Tb, float)
        self.lam = jnp.ones_like(self.times) if lam is None else jnp.asarray(lam, float)
        self.interpolation = interpolation

    def _lookup(self, t, values):
        if self.interpolation == "linear":
            return jnp.interp(t, self.times, values)
        index = jnp.clip(jnp.searchsorted(self.times, t, side="right") - 1, 0, values.shape[0] - 1)
        return values[index]

    def steer(self, t):
        return self._lookup(t, self.delta)

    def brake_torque(self, t):
        return self._lookup(t, self.Tb)

    def friction_scale(self, t):
        return self._lookup(t, self.lam)

    def jump_times(self):
        return self.times


MANEUVERS: dict[str, type[AbstractManeuver]] = {
    "thesis": ThesisManeuver,
    "step-steer": StepSteer,
    "sine-dwell": SineWithDwell,
    "friction-step": FrictionStep,
    "friction-ramp": FrictionRamp,
}
