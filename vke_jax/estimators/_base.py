"""The estimator interface: what every workflow needs to know about an estimator.

An estimator is a Module that knows its name (the key its results carry in every JSON, CSV
and figure), its label and colour, its design model and filter options, how to build its
inputs and measurements from named signals (a simulated record or a log's columns), its
prior (from the thesis offset e, or from a log's first row), which of `ESTIMATE_NAMES` it
reports, and which of its states have a truth in the plant (for the NEES). Workflows
(`monte_carlo`, `reproduce`, `estimate`, `fit`) loop over estimator objects and never ask
for an estimator by name; the CLI names come from the registry (`estimators.registry`).

`FilterEstimator` is the estimator of any `AbstractDesignModel` run by the EKF core: the
LS, ND, ND-thesis and ND-static estimators are instances of it with their own model,
options and prior settings. Its priors are built by state name (the conventions of this
package: vx, vy, r, omega_f, omega_r, lam, the suspension states z_s, z_s_dot, theta,
theta_dot; every other state starts at 0), so a new design model that uses these names
needs no code of its own. An estimator of another kind (a sigma-point filter, say)
subclasses `AbstractEstimator`.
"""

import abc
import dataclasses
import functools
import math
from collections.abc import Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._constants import ESTIMATE_NAMES
from .._types import Array, Float, ScalarLike
from ..filters.continuous import ContinuousOptions, ContinuousStats, run_continuous_filter
from ..filters.ekf import (
    AbstractDesignModel,
    FilterOptions,
    FilterResult,
    NeesReference,
    run_filter,
)
from ..filters.ekf import select_signals as _select
from ..filters.models._record import sensor_record
from ..vehicle.params import VehicleParams
from ..vehicle.plant import FORCE_NAMES, STATE_NAMES, Trajectory

# The plant's suspension states: their prior variance has its own setting (the thesis'
# P0 = 1e6 calls a heave of a kilometre plausible).
SUSPENSION_STATES = ("z_s", "z_s_dot", "theta", "theta_dot")
# Prior variances of a log start (SI units squared): see `FilterEstimator.log_prior`.
LOG_PRIOR_VAR = {"vx": 1.0, "vy": 1.0, "r": 0.01, "lam": 1.0, "omega": 1.0,
                 "suspension": 1.0, "force": 1e6, "torque": 1e6}  # fmt: skip
THESIS_P0 = 1e6
THESIS_LAMBDA0 = 1.1


def estimator_factory(build):
    """`functools.cache` for the factory of a package estimator, whose arrays are built
    eagerly even when it is first called inside a `jit` or `vmap` trace.

    Without it, a first call under a trace (e.g. `run_ls` inside a jitted function) would
    cache the model's arrays as that trace's tracers, and every later trace would fail with
    an `UnexpectedTracerError`.

    Example:
        >>> factory = estimator_factory(lambda: 0.1 * jnp.eye(2))
        >>> _ = jax.jit(lambda: factory().sum())()
        >>> isinstance(factory(), jax.core.Tracer)
        False
    """

    @functools.cache
    @functools.wraps(build)
    def factory():
        with jax.ensure_compile_time_eval():
            return build()

    return factory


class EstimatorRun(eqx.Module):
    """What one estimator produced on one record.

    Attributes:
        estimate: (T, 7) [vx, vy, r, Fxf, Fyf, Fxr, Fyr] (NaN where the estimator has none).
        std: (T, 7) standard deviations from the covariance (NaN where none).
        diverged: () whether the filter diverged.
        lam: (T,) lambda estimate (NaN where none). lam_std: (T,) its std (NaN where none).
        result: the full filter output, or None (an estimator without a filter).
        solve_stats: the solver's statistics in continuous mode, else None.
    """

    estimate: Float[Array, "T 7"]
    std: Float[Array, "T 7"]
    diverged: Array
    lam: Float[Array, " T"]
    lam_std: Float[Array, " T"]
    result: FilterResult | None
    solve_stats: ContinuousStats | None = None


def record_signals(traj: Trajectory, z: Float[Array, "T 5"]) -> dict[str, Float[Array, " T"]]:
    """The named signals of a simulated record: the inputs delta, Tb and the sensors.

    Args:
        traj: the trajectory (its inputs [delta, Tb]). z: (T, 5) sensor record
            [r, omega_f, omega_r, ax, ay].

    Returns:
        {"delta", "Tb", "r", "omega_f", "omega_r", "ax", "ay"}: (T,) arrays in SI units.
    """
    return sensor_record(traj.inputs[:, 0], traj.inputs[:, 1], z)


# The net torques on the front and rear wheel that a design model may carry as states.
TORQUE_NAMES = ("tau_f", "tau_r")


def plant_truth(
    traj: Trajectory, vehicle: VehicleParams | None = None
) -> dict[str, Float[Array, " T"]]:
    """The true value of every named quantity of a trajectory.

    Args:
        traj: a simulated trajectory.
        vehicle: the plant's parameters, for the brake split Kb (default `VehicleParams()`).

    Returns:
        {name: (T,)} for the plant states (vx, vy, r, omega_f, omega_r, z_s, theta,
        z_s_dot, theta_dot), the tire forces (Fxf, Fyf, Fxr, Fyr), lambda ("lam") and the
        net wheel torques ("tau_f" = -Kb Tb, "tau_r" = -(1 - Kb) Tb) [N m].
    """
    Kb = (VehicleParams() if vehicle is None else vehicle).Kb
    truth = {n: traj.states[:, i] for i, n in enumerate(STATE_NAMES)}
    truth.update({n: traj.forces[:, i] for i, n in enumerate(FORCE_NAMES)})
    truth["lam"] = traj.lam
    truth["tau_f"] = -Kb * traj.inputs[:, 1]
    truth["tau_r"] = -(1.0 - Kb) * traj.inputs[:, 1]
    return truth


def truth_of(traj: Trajectory) -> Float[Array, "T 7"]:
    """The true [vx, vy, r, Fxf, Fyf, Fxr, Fyr] of a trajectory."""
    return jnp.concatenate([traj.states[:, :3], traj.forces], axis=-1)


class AbstractEstimator(eqx.Module):
    """Interface of an estimator (see the module docstring).

    Concrete estimators give `name`, `label`, `color` (static strings) and implement the
    abstract methods; `model` is None for an estimator without a design model.
    """

    name: eqx.AbstractVar[str]
    label: eqx.AbstractVar[str]
    color: eqx.AbstractVar[str]
    # The design model (None for an estimator without one, e.g. the kinematic).
    model: eqx.AbstractVar[AbstractDesignModel | None]

    @property
    def description(self) -> str:
        """One sentence on what the estimator is (reports); empty by default."""
        return ""

    @property
    def input_names(self) -> tuple[str, ...]:
        """The signals among `signal_names` that are inputs (held when a log's cell is
        empty); the others are measurements (skipped when missing)."""
        return () if self.model is None else tuple(self.model.input_names)

    @property
    @abc.abstractmethod
    def signal_names(self) -> tuple[str, ...]:
        """The named signals the estimator reads (a log's required columns, without t)."""

    @property
    @abc.abstractmethod
    def reported(self) -> tuple[str, ...]:
        """Which of `ESTIMATE_NAMES` the estimator reports (the others are NaN)."""

    @property
    def has_lambda(self) -> bool:
        """Whether it estimates the road friction scale lambda."""
        return False

    @property
    def nees_states(self) -> tuple[int, ...]:
        """Indices of the states that have a truth in the plant (the NEES dof is their
        count); () for an estimator without a covariance."""
        return ()

    @property
    def nis_dof(self) -> int:
        """Entries of the measurement (the NIS dof); 0 without an innovation."""
        return 0

    @abc.abstractmethod
    def run(
        self,
        ts: Float[Array, " T"],
        signals: Mapping[str, Float[Array, " T"]],
        x0: Float[Array, " n"] | None,
        P0: Float[Array, "n n"] | None,
        *,
        continuous: ContinuousOptions | None = None,
    ) -> EstimatorRun:
        """Run on named signals from the prior (x0, P0) (ignored without a model).

        Args:
            ts: (T,) sample times [s]. signals: {name: (T,)} with `signal_names`.
            x0, P0: the prior at ts[0]. continuous: run the continuous-time form instead.
        """

    @abc.abstractmethod
    def offset_prior(self, e: ScalarLike, traj: Trajectory, *, continuous: bool = False):
        """The thesis prior (x0, P0) with initial offset e [m/s, m/s, rad/s] on a simulated
        record (its true initial state gives the speed), for the continuous-time form when
        `continuous`; (None, None) without a model."""

    @abc.abstractmethod
    def log_prior(self, first_row: Mapping[str, float], **start):
        """The prior (x0, P0) of a log from its first row (NumPy); (None, None) without a
        model. `start` are overrides (vx0, vy0, r0, lam0, var_*)."""

    def at_interval(self, dt: float) -> "AbstractEstimator":
        """This estimator set up for records sampled every dt [s] (a host float): a filter
        whose design model has a `max_step` gets enough prediction sub-steps; any other
        estimator is returned as it is."""
        return self

    def truth_states(self, traj: Trajectory) -> Float[Array, "T k"]:
        """The plant's truth of the `nees_states`, (T, k)."""
        raise NotImplementedError(f"{type(self).__name__} has no states with a truth.")

    def run_record(
        self,
        traj: Trajectory,
        z: Float[Array, "T 5"],
        e: ScalarLike,
        *,
        continuous: ContinuousOptions | None = None,
        nees: bool = False,
    ) -> EstimatorRun:
        """Run on a simulated record: sensor record z, thesis prior with offset e.

        Args:
            traj: the true trajectory (T samples; its inputs and initial state are used).
            z: (T, 5) sensor record [r, omega_f, omega_r, ax, ay].
            e: initial offset [m/s, m/s, rad/s] of vx, vy, r.
            continuous: run the continuous-time (Kalman-Bucy) form with these settings.
            nees: have the run compute the NEES of `nees_states` against the plant's truth
                at each sample (`result.nees`, read by `consistency.nees_nis_series`),
                where the estimator can (a filter in discrete time); its covariances need
                not be kept then. Ignored otherwise.
        """
        x0, P0 = self.offset_prior(e, traj, continuous=continuous is not None)
        return self.run(traj.ts, record_signals(traj, z), x0, P0, continuous=continuous)

    def replace(self, **changes) -> "AbstractEstimator":
        """A copy with the named fields changed (e.g. `name=`, `model=`, `options=`).

        `eqx.tree_at` changes a leaf (say `lambda est: est.model.Q`) but not the static
        `name`, `label` and `color`: a new estimator to register needs a new name.
        """
        return dataclasses.replace(self, **changes)


def for_forward_runs(est: AbstractEstimator) -> AbstractEstimator:
    """`est` with its filter's scan step not checkpointed (`FilterOptions(checkpoint=False)`).

    For programs that nothing differentiates (the reproduction, the Monte Carlo): there
    `jax.checkpoint` computes the same numbers (bit for bit) but costs tracing time, since
    every `vmap` level batches the checkpointed step once more (about 2.3 of the default
    reproduction's 8 s of tracing on the 2-core box). An estimator without filter options,
    or already without checkpointing, is returned as it is.

    Example:
        >>> from vke_jax import get_estimator
        >>> for_forward_runs(get_estimator("ls")).options.checkpoint
        False
    """
    options = getattr(est, "options", None)
    if isinstance(options, FilterOptions) and options.checkpoint:
        return est.replace(options=dataclasses.replace(options, checkpoint=False))
    return est


def _column(values, names, name, T):
    return values[:, names.index(name)] if name in names else jnp.full((T,), jnp.nan)


class FilterEstimator(AbstractEstimator):
    """The estimator of a design model run by the EKF core (final).

    Attributes:
        name, label, color: registry key, legend text, matplotlib colour (static).
        model: the design model (`AbstractDesignModel`).
        description: one sentence for reports (static).
        options: `run_filter` options.
        lam0: prior lambda of the thesis start [-] (eq (69): 1.1).
        P0: prior variance of the thesis start (thesis 1e6) [SI units squared].
        suspension_P0: prior variance of the suspension states z_s, z_s_dot, theta,
            theta_dot in the thesis start (None: `P0`).
        continuous_suspension_P0: the same in continuous mode, which has no discrete update
            to apply state bounds after (None: `P0`).
        thesis_filter: which of the thesis' two filters ("ls", "nd") this is a version of,
            for comparisons with the thesis' own numbers (its Table 3); None: neither.
        unobservable: outputs (names among `ESTIMATE_NAMES` and "lam") that no
            measurement informs, so their variance stays at the prior's: their std is
            reported as NaN (static; e.g. ("vx", "vy") for the LS filter), the estimate is
            kept.

    Example:
        >>> from vke_jax import default_nd_model, get_estimator
        >>> nd = get_estimator("nd")
        >>> slow = nd.replace(name="nd_slow", model=default_nd_model(q_lambda=1e-4))
        >>> slow.name, slow.reported[:3], len(slow.nees_states)
        ('nd_slow', ('vx', 'vy', 'r'), 12)
    """

    name: str = eqx.field(static=True)
    label: str = eqx.field(static=True)
    color: str = eqx.field(static=True)
    model: AbstractDesignModel
    options: FilterOptions = FilterOptions()
    lam0: float = THESIS_LAMBDA0
    P0: float = THESIS_P0
    suspension_P0: float | None = None
    continuous_suspension_P0: float | None = None
    thesis_filter: str | None = eqx.field(static=True, default=None)
    description: str = eqx.field(static=True, default="")
    unobservable: tuple[str, ...] = eqx.field(static=True, default=())

    def __check_init__(self):
        unknown = [n for n in self.unobservable if n not in (*ESTIMATE_NAMES, "lam")]
        if unknown:
            raise ValueError(f"unobservable names {unknown} are not among "
                             f"{[*ESTIMATE_NAMES, 'lam']}.")  # fmt: skip

    @property
    def signal_names(self):
        return tuple(dict.fromkeys((*self.model.input_names, *self.model.measurement_names)))

    @property
    def reported(self):
        return tuple(n for n in ESTIMATE_NAMES if n in self.model.output_names)

    @property
    def has_lambda(self):
        return "lam" in self.model.output_names

    @property
    def nees_states(self):
        truth = (*STATE_NAMES, *FORCE_NAMES, *TORQUE_NAMES, "lam")
        return tuple(i for i, n in enumerate(self.model.state_names) if n in truth)

    @property
    def nis_dof(self):
        return len(self.model.measurement_names)

    def at_interval(self, dt):
        step = self.model.max_step
        if step is None or not (math.isfinite(dt) and dt > 0):
            return self
        substeps = max(self.options.substeps, math.ceil(dt / step - 1e-9))
        if substeps == self.options.substeps:
            return self
        return self.replace(options=dataclasses.replace(self.options, substeps=substeps))

    def truth_states(self, traj):
        truth = plant_truth(traj, getattr(self.model, "vehicle", None))
        names = self.model.state_names
        return jnp.stack([truth[names[i]] for i in self.nees_states], axis=-1)

    def select_signals(self, signals):
        """(us (T, p), zs (T, m)) of the design model from named signals."""
        return _select(self.model, signals)

    def run(self, ts, signals, x0, P0, *, continuous=None, reference=None):
        """As `AbstractEstimator.run`; `reference` (a `NeesReference`, discrete time only):
        the result's NEES of those states, computed inside the filter's scan."""
        if reference is not None and continuous is not None:
            raise ValueError(
                f"{self.name}: a NeesReference (the NEES inside the filter's scan) works in "
                "discrete time only; pass continuous=None, or leave it out and take the NEES "
                "from full covariances (`run_continuous_filter(..., full_covariance=True)`, "
                "then `consistency.nees`)"
            )
        u, y = self.select_signals(signals)
        if continuous is None:
            result = run_filter(self.model, x0, P0, ts, u, y, options=self.options,
                                reference=reference)  # fmt: skip
            stats = None
        else:
            result, stats = run_continuous_filter(
                self.model, x0, P0, ts, u, y, **continuous.as_kwargs()
            )
        return self.as_run(result, stats)

    def run_record(self, traj, z, e, *, continuous=None, nees=False):
        if not (nees and self.nees_states) or continuous is not None:
            return super().run_record(traj, z, e, continuous=continuous)
        x0, P0 = self.offset_prior(e, traj)
        reference = NeesReference(self.nees_states, self.truth_states(traj))
        return self.run(traj.ts, record_signals(traj, z), x0, P0, reference=reference)

    def as_run(self, result: FilterResult, stats: ContinuousStats | None = None) -> EstimatorRun:
        """The `EstimatorRun` of a filter result: outputs mapped onto `ESTIMATE_NAMES`."""
        names, T = self.model.output_names, result.ts.shape[0]

        def table(values):
            return jnp.stack([_column(values, names, n, T) for n in ESTIMATE_NAMES], axis=-1)

        if names[: len(ESTIMATE_NAMES)] == ESTIMATE_NAMES:  # the usual layout: a slice
            estimate = result.outputs[:, : len(ESTIMATE_NAMES)]
            std = result.outputs_std[:, : len(ESTIMATE_NAMES)]
        else:
            estimate, std = table(result.outputs), table(result.outputs_std)
        lam_std = _column(result.outputs_std, names, "lam", T)
        if self.unobservable:  # a prior's std says nothing: NaN, "no information"
            hide = jnp.asarray([n in self.unobservable for n in ESTIMATE_NAMES])
            std = jnp.where(hide[None, :], jnp.nan, std)
            lam_std = jnp.full_like(lam_std, jnp.nan) if "lam" in self.unobservable else lam_std
        return EstimatorRun(
            estimate, std, result.diverged, _column(result.outputs, names, "lam", T),
            lam_std, result, stats,
        )  # fmt: skip

    def offset_prior(self, e, traj, *, continuous: bool = False):
        """The thesis prior (eqs (66), (69)) with offset e, by state name.

        x0: vx = vx0 - e, vy = e, r = e, omega_f and omega_r their true initial values,
        lam = `lam0`, every other state 0. P0: diag(`P0`), the suspension states
        `suspension_P0` (or `continuous_suspension_P0` with `continuous`) when set.
        """
        truth0 = {n: traj.states[0, i] for i, n in enumerate(STATE_NAMES)}
        start = {"vx": truth0["vx"] - e, "vy": e, "r": e, "omega_f": truth0["omega_f"],
                 "omega_r": truth0["omega_r"], "lam": self.lam0}  # fmt: skip
        sus = self.continuous_suspension_P0 if continuous else self.suspension_P0
        names = self.model.state_names
        x0 = jnp.stack([jnp.asarray(start.get(n, 0.0), float) for n in names])
        big = jnp.asarray(self.P0, float)
        sus = big if sus is None else jnp.asarray(sus, float)
        return x0, jnp.diag(jnp.stack([sus if n in SUSPENSION_STATES else big for n in names]))

    def log_prior(
        self,
        first_row: Mapping[str, float],
        *,
        vx0: float | None = None,
        vy0: float = 0.0,
        r0: float | None = None,
        lam0: float = 1.0,
        var_vx: float = LOG_PRIOR_VAR["vx"],
        var_vy: float = LOG_PRIOR_VAR["vy"],
        var_r: float = LOG_PRIOR_VAR["r"],
        var_lam: float = LOG_PRIOR_VAR["lam"],
        var_suspension: float | None = None,
        var_omega: float = LOG_PRIOR_VAR["omega"],
        var_force: float = LOG_PRIOR_VAR["force"],
        var_torque: float = LOG_PRIOR_VAR["torque"],
    ) -> tuple[np.ndarray, np.ndarray]:
        """The prior of a log from its first row, by state name.

        x0: vx = Rw (omega_f + omega_r) / 2, r = the first r (0 if missing), vy = vy0,
        lam = lam0, omega_f and omega_r the first row's, every other state 0. P0 diagonal:
        var_vx, var_vy, var_r, var_lam, var_omega (wheel speeds), var_suspension
        (z_s, z_s_dot, theta, theta_dot; default the estimator's `suspension_P0`, else
        `LOG_PRIOR_VAR["suspension"]`), var_torque (the wheel torques tau_f, tau_r, mean
        0), var_force (every other state: the LS force chains).

        Args:
            first_row: {signal: value} of the first row (omega_f, omega_r, r).
            vx0 [m/s], vy0 [m/s], r0 [rad/s], lam0 [-]: overrides of the start.
            var_*: prior variances [SI units squared].

        Returns:
            (x0 (n,), P0 (n, n)) as NumPy arrays.

        Raises:
            ValueError: a start speed that is not > 0, or missing wheel speeds for a model
                that has them as states.
        """
        names = self.model.state_names
        wf, wr = float(first_row["omega_f"]), float(first_row["omega_r"])
        vx = float(self.model.vehicle.Rw) * (wf + wr) / 2.0 if vx0 is None else float(vx0)
        r_first = float(first_row.get("r", 0.0))
        r = (r_first if math.isfinite(r_first) else 0.0) if r0 is None else float(r0)
        if not (math.isfinite(vx) and vx > 0):
            raise ValueError(
                f"the start speed vx0 = {vx} m/s (from the first row's wheel speeds) must be "
                "> 0; the filters need a moving car: drop the standstill rows or pass vx0."
            )
        if {"omega_f", "omega_r"} & set(names) and not (math.isfinite(wf) and math.isfinite(wr)):
            raise ValueError(f"the first row needs both wheel speeds for the {self.name} start.")
        if var_suspension is None:
            own = self.suspension_P0
            var_suspension = LOG_PRIOR_VAR["suspension"] if own is None else float(own)
        mean = {"vx": vx, "vy": vy0, "r": r, "lam": lam0, "omega_f": wf, "omega_r": wr}
        var = {"vx": var_vx, "vy": var_vy, "r": var_r, "lam": var_lam, "omega_f": var_omega,
               "omega_r": var_omega, **dict.fromkeys(TORQUE_NAMES, var_torque),
               **dict.fromkeys(SUSPENSION_STATES, var_suspension)}  # fmt: skip
        x0 = np.array([mean.get(n, 0.0) for n in names], float)
        P0 = np.diag([var.get(n, var_force) for n in names]).astype(float)
        return x0, P0
