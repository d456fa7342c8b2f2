"""A car-agnostic continuous-discrete extended Kalman filter core.

A design model (`AbstractDesignModel`) gives the dynamics f(x, u), the measurement h(x, u),
the process-noise input map L(x, u) and the noise covariances. The core:

- predicts between samples: the state by RK4 on f, the covariance by the discrete
  propagation P <- Phi P Phi^T + Qd with Phi = I + A h + (A h)^2/2 and
  Qd = G h + (A G + G A^T) h^2/2 (or its positive semi-definite midpoint form, the
  model's `noise_discretisation`), G = L Q L^T (the second-order Taylor/Van Loan
  discretisation of P_dot = A P + P A^T + L Q L^T), over `substeps` sub-intervals;
- updates at each sample in Joseph form with Cholesky solves, optionally iterated
  (Gauss-Newton, the iterated EKF), and keeps P symmetric;
- skips the missing (NaN) entries of a measurement;
- optionally applies the model's interval constraints on the state after each (sub-)update
  by Gaussian PDF truncation (`FilterOptions(constrain=True)`, `filters.constraints`);
- flags divergence (a non-finite or non-positive covariance, a non-finite or implausible
  state) per run, and from then on holds the last good estimate, so one bad run does not
  turn a batch into NaNs.

A = df/dx and H = dh/dx come from `jax.jacfwd` of the model's own functions. Everything runs in
one `lax.scan` over the samples, with `jax.checkpoint` on the step so that reverse-mode
gradients through a long run need memory for the carry only.
"""

import abc
from collections.abc import Mapping
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._batching import batched_like
from .._checks import check_covariance, check_finite, check_increasing, is_concrete
from .._linalg import normalised_square, symmetrize
from .._types import Array, ArrayLike, Bool, Float, Int
from ._innovation import (
    MaskedMeasurement,
    UpdateInfo,
    gain,
    innovation_covariance,
    innovation_terms,
    is_healthy,
    masked_measurement,
    output_moments,
    relinearise,
    value_and_jacobian,
)
from .constraints import truncate


class AbstractDesignModel(eqx.Module):
    """Interface of a filter's design model: the model the EKF believes in.

    Concrete models hold their parameters as fields (pytree leaves) and implement the
    abstract methods. Shapes: state (n,), input (p,), measurement (m,), process noise (q,).
    """

    @property
    @abc.abstractmethod
    def state_names(self) -> tuple[str, ...]:
        """Names of the state entries, length n."""

    @property
    @abc.abstractmethod
    def measurement_names(self) -> tuple[str, ...]:
        """Names of the measured signals, length m."""

    @property
    def input_names(self) -> tuple[str, ...]:
        """Names of the input signals, length p (what `select_signals` looks up; a model
        that is only run on arrays may leave it empty)."""
        return ()

    @abc.abstractmethod
    def dynamics(self, x: Float[Array, " n"], u: Float[Array, " p"]) -> Float[Array, " n"]:
        """x_dot = f(x, u)."""

    @abc.abstractmethod
    def measurement(self, x: Float[Array, " n"], u: Float[Array, " p"]) -> Float[Array, " m"]:
        """z = h(x, u), the noise-free measurement."""

    @abc.abstractmethod
    def process_noise(self) -> Float[Array, "q q"]:
        """Q: spectral density of the white process noise w (x_dot = f + L w)."""

    def continuous_process_noise(self) -> Float[Array, "q q"]:
        """Q for the continuous-time mode (`filters.continuous`), which has no sample to
        choose an `adaptive_noise` from: by default `process_noise()`."""
        return self.process_noise()

    @abc.abstractmethod
    def measurement_noise(self) -> Float[Array, "m m"]:
        """R: per-sample covariance of the measurement noise."""

    def input_noise(self) -> Float[Array, "p p"] | None:
        """Covariance of the noise on *measured* inputs (None: the inputs are exact).

        A measured input (the ND filter's wheel speeds) enters h and f with its sensor noise.
        The core adds D Sigma_u D^T (D = dh/du) to the innovation covariance and
        B Sigma_u B^T dt^2 (B = df/du, the input held over dt) to the prediction.
        """
        return None

    @property
    def max_step(self) -> float | None:
        """The longest prediction sub-step [s] at which the model's dynamics stay accurate
        (stiff dynamics), or None for no limit (static). `FilterEstimator.at_interval`
        raises `FilterOptions.substeps` to keep each sub-step within it."""
        return None

    @property
    def noise_discretisation(self) -> str:
        """How the core discretises the process noise over a (sub)step h (static):

        - "taylor": Qd = G h + (A G + G A^T) h^2 / 2 (the second-order Taylor series of
          Van Loan's integral; indefinite when a state without noise is coupled to a noisy
          one strongly enough, e.g. vx to a noisy wheel speed at a low sample rate);
        - "midpoint": Qd = h Phi(h/2) G Phi(h/2)^T with Phi(h/2) = I + A h/2, equal to
          second order and positive semi-definite by construction.
        """
        return "taylor"

    def propagate_covariance(
        self,
        A: Float[Array, "n n"],
        P: Float[Array, "n n"],
        G: Float[Array, "n n"],
        h: Float[Array, ""],
    ) -> tuple[Float[Array, "n n"], Float[Array, "n n"]] | None:
        """The discrete covariance propagation over a (sub)step h [s] written for the model's
        own structure, or None (the default): the core's dense form.

        A model whose A = df/dx has a known sparsity (a block that does not depend on the
        state, rows that are zero) can return (Phi P Phi^T + Qd, Phi) computed block by
        block, with Phi = I + A h + (A h)^2/2 and Qd the model's `noise_discretisation` of
        G = L Q L^T, the numbers of the dense form to rounding. A: (n, n) the Jacobian at
        the sub-step's start (from `jax.jacfwd`). P: (n, n) the covariance. The core
        symmetrises the result and adds the measured inputs' noise. `FilterOptions(
        structured=False)` runs the dense form instead (the reference the tests compare
        against).
        """
        return None

    def noise_input(self, x: Float[Array, " n"], u: Float[Array, " p"]) -> Float[Array, "n q"]:
        """L = df/dw; the identity unless a model says otherwise."""
        return jnp.eye(x.shape[0], dtype=x.dtype)

    @property
    def output_names(self) -> tuple[str, ...]:
        """Names of the reported outputs (default: the states)."""
        return self.state_names

    def outputs(self, x: Float[Array, " n"], u: Float[Array, " p"]) -> Float[Array, " k"]:
        """Reported quantities y = g(x, u) (default: the state); their std comes from P."""
        return x

    def is_plausible(self, x: Float[Array, " n"]) -> Bool[Array, ""]:
        """False where the estimate has left the model's physical range (divergence)."""
        return jnp.array(True)

    def state_bounds(self) -> tuple[Float[ArrayLike, " n"], Float[ArrayLike, " n"]] | None:
        """Physical interval (lo, hi) of each state, +-inf where unbounded (None: none).

        Used only with `FilterOptions(constrain=True)`: the bounds are then information
        that the filter applies by PDF truncation after each update.
        """
        return None

    def gain_scale(
        self,
        x: Float[Array, " n"],
        P: Float[Array, "n n"],
        u: Float[Array, " p"],
        present: Bool[Array, " m"],
    ) -> Float[Array, " n"] | None:
        """Factors in [0, 1] on the rows of the Kalman gain at the prior (x, P), or None
        (the default) for the plain gain.

        A factor below 1 makes that state partly a "consider" state for this sample
        (Schmidt): it is updated by less than the optimal gain would, and the Joseph form
        keeps P the covariance of the estimate actually made. A model uses it where its
        linearisation would take information that is not there (a parameter whose
        sensitivity is not known better than its own size). `present`: (m,) which entries
        of z are measured. The continuous-discrete update applies it to every (sub-)update
        of the sample; the continuous-time mode (`filters.continuous`) ignores it.
        """
        return None

    def adaptive_noise(
        self,
        x: Float[Array, " n"],
        P: Float[Array, "n n"],
        u: Float[Array, " p"],
        dt: Float[Array, ""],
        meas: MaskedMeasurement,
        info: UpdateInfo,
        chol: Float[Array, "m m"],
    ) -> Float[Array, "n n"] | None:
        """Extra prior covariance for this sample, chosen from what the sample shows, or None
        (the default: the process noise alone).

        For a parameter that is constant but may jump (a road's friction), a random walk
        strong enough to follow the jump makes the prediction too uncertain wherever the
        parameter holds still. A model can instead keep the walk small and add, at the
        sample whose innovation shows a jump, the variance that the jump needs ("adjustable
        level process noise", Bar-Shalom, Li and Kirubarajan 2001, sec. 11.2), or a walk
        only while nothing measures the parameter. The filter adds the (n, n) result to the
        predicted P before the gain, the reported innovation covariance, the NIS and the
        likelihood are computed, and the smoother sees it as that sample's process noise.
        `dt`: the interval since the previous sample [s] (0 at the first). `meas`, `info`,
        `chol`: the sample's measurement linearised at x, its innovation moments with P
        (before the extra covariance) and the Cholesky factor of their S. The result must
        be symmetric positive semi-definite. The continuous-time mode (`filters.continuous`)
        ignores it.
        """
        return None


def select_signals(
    model: AbstractDesignModel, named: Mapping[str, ArrayLike]
) -> tuple[Float[Array, "T p"], Float[Array, "T m"]]:
    """The model's inputs and measurements, picked by name from a record of named signals.

    Args:
        model: the design model (its `input_names` and `measurement_names`).
        named: {signal name: (T,) array}, e.g. the columns of a log or of a simulated
            sensor record; extra signals are ignored.

    Returns:
        (us (T, p), zs (T, m)) in the model's order.

    Raises:
        ValueError: naming a signal the model needs that `named` lacks.

    Example:
        >>> from vke_jax import NonlinearDeterministicModel
        >>> ones = jnp.ones(4)
        >>> named = {n: ones for n in ("delta", "omega_f", "omega_r", "r", "ax", "ay")}
        >>> us, zs = select_signals(NonlinearDeterministicModel(), named)
        >>> us.shape, zs.shape
        ((4, 3), (4, 3))
    """
    for role, names in (("input", model.input_names), ("measurement", model.measurement_names)):
        missing = [n for n in names if n not in named]
        if missing:
            raise ValueError(
                f"{type(model).__name__} needs the {role} signal(s) {missing}; the record "
                f"has {sorted(named)}."
            )

    def stack(names):
        return jnp.stack([jnp.asarray(named[n], float) for n in names], -1)

    return stack(model.input_names), stack(model.measurement_names)


class FilterOptions(eqx.Module):
    """Numerical settings of the continuous-discrete EKF (all static configuration).

    Attributes:
        substeps: prediction sub-steps per sample interval (RK4 state + discrete P).
        iterations: Gauss-Newton iterations of the measurement update; 1 is the plain EKF
            update, more is the iterated EKF (robust to a strongly nonlinear h when P is
            large).
        splits: sub-updates per sample for the first `split_samples` samples (see `update`);
            1 is the plain update.
        split_ratio: growth factor of the sub-updates' information shares.
        split_samples: how many leading samples use the split update (the rest are plain;
            the split is what makes a huge prior like P0 = 1e6 I safe, and it is only needed
            while P is large).
        full_covariance: also return P at every sample (T, n, n); otherwise its diagonal.
        checkpoint: `jax.checkpoint` the scan step (reverse mode stores only the carry).
        constrain: apply the model's `state_bounds` after every (sub-)update by Gaussian
            PDF truncation (`filters.constraints`).
        structured: propagate the covariance with the model's `propagate_covariance` where
            it has one; False: the dense form (the reference, same numbers to rounding).
    """

    substeps: int = eqx.field(static=True, default=1)
    iterations: int = eqx.field(static=True, default=1)
    splits: int = eqx.field(static=True, default=1)
    split_ratio: float = eqx.field(static=True, default=10.0)
    split_samples: int = eqx.field(static=True, default=0)
    full_covariance: bool = eqx.field(static=True, default=False)
    checkpoint: bool = eqx.field(static=True, default=True)
    constrain: bool = eqx.field(static=True, default=False)
    structured: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"substeps must be an int >= 1, got {self.substeps!r}.")
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"iterations must be an int >= 1, got {self.iterations!r}.")
        if not (isinstance(self.splits, int) and self.splits >= 1):
            raise ValueError(f"splits must be an int >= 1, got {self.splits!r}.")
        if not (isinstance(self.split_samples, int) and self.split_samples >= 0):
            raise ValueError(f"split_samples must be an int >= 0, got {self.split_samples!r}.")
        if not self.split_ratio > 0:
            raise ValueError(f"split_ratio must be > 0, got {self.split_ratio!r}.")


class FilterResult(eqx.Module):
    """Per-sample output of one filter run (posterior at each sample time).

    Attributes:
        ts: (T,) sample times [s].
        x: (T, n) state estimates.
        P_diag: (T, n) diagonal of the covariance.
        P: (T, n, n) covariance, or None unless `full_covariance`.
        outputs: (T, k) reported quantities (`model.outputs`), e.g. vx, vy, r and forces.
        outputs_std: (T, k) their standard deviation by linearisation, sqrt(J P J^T).
        innovation: (T, m) z - h(x_prior) (0 where a measurement is missing).
        innovation_cov: (T, m, m) S = H P_prior H^T + R.
        loglik: (T,) log N(innovation; 0, S) over the measured entries.
        nis: (T,) normalised innovation squared, innovation^T S^-1 innovation.
        num_measured: (T,) how many entries of z were present.
        diverged: () whether the run diverged.
        diverged_index: () first sample where it did, or T when it did not.
        nees: (T,) NEES of the reference states against their true values (`NeesReference`)
            computed at each sample inside the run, or None without a reference.
    """

    ts: Float[Array, " T"]
    x: Float[Array, "T n"]
    P_diag: Float[Array, "T n"]
    P: Float[Array, "T n n"] | None
    outputs: Float[Array, "T k"]
    outputs_std: Float[Array, "T k"]
    innovation: Float[Array, "T m"]
    innovation_cov: Float[Array, "T m m"]
    loglik: Float[Array, " T"]
    nis: Float[Array, " T"]
    num_measured: Int[Array, " T"]
    diverged: Bool[Array, ""]
    diverged_index: Int[Array, ""]
    nees: Float[Array, " T"] | None = None


class NeesReference(NamedTuple):
    """True values of some states, for a NEES computed inside the run (`FilterResult.nees`).

    With it a run need not return its (T, n, n) covariances for the NEES to be computed
    afterwards: a Monte-Carlo batch then writes and reads a few numbers per sample instead.
    The numbers are those of `consistency.nees` on the full covariances.

    Attributes:
        states: indices of the states with a truth (a tuple of ints, static).
        truth: (T, k) their true values at the sample times.
    """

    states: tuple[int, ...]
    truth: Float[Array, "T k"]


def _rk4(f, x, h, k1):
    """One classical RK4 step of x' = f(x) from x, given its first stage k1 = f(x)."""

    # The later stages as a loop, not inlined: the traced program then holds f once instead
    # of three times (smaller programs that trace and compile faster, derivatives above all).
    # The sum is accumulated in the order of k1 + 2 k2 + 2 k3 + k4.
    def stage(carry, coeffs):
        acc, k = carry
        node, weight = coeffs
        k = f(x + node * h * k)
        return (acc + weight * k, k), None

    coeffs = (jnp.array([0.5, 0.5, 1.0], x.dtype), jnp.array([2.0, 2.0, 1.0], x.dtype))
    (acc, _), _ = jax.lax.scan(stage, (k1, k1), coeffs)
    return x + (h / 6.0) * acc


def predict(
    model: AbstractDesignModel,
    x: Float[Array, " n"],
    P: Float[Array, "n n"],
    u: Float[Array, " p"],
    dt: Float[Array, ""],
    *,
    substeps: int = 1,
    structured: bool = True,
) -> tuple[Float[Array, " n"], Float[Array, "n n"]]:
    """Propagate (x, P) over an interval dt [s] with the input u held (zero-order hold).

    `structured`: use the model's `propagate_covariance` where it has one (False: the dense
    form).

    Returns:
        (x, P) at the end of the interval.
    """
    return _predict(model, x, P, u, dt, substeps, transition=False, structured=structured)


def predict_with_transition(
    model: AbstractDesignModel,
    x: Float[Array, " n"],
    P: Float[Array, "n n"],
    u: Float[Array, " p"],
    dt: Float[Array, ""],
    *,
    substeps: int = 1,
    structured: bool = True,
) -> tuple[Float[Array, " n"], Float[Array, "n n"], Float[Array, "n n"]]:
    """`predict`, and the transition matrix of its covariance propagation.

    Phi is the product Phi_s ... Phi_1 of the substeps' Phi (the last substep's on the
    left), so that the predicted P equals Phi P Phi^T + Qd with Qd the prediction of P = 0
    (A and G depend on x only). The smoother's gain P Phi^T P_pred^-1 needs it. (x, P) are
    the numbers `predict` gives.

    Returns:
        (x, P, Phi) at the end of the interval; Phi (n, n).
    """
    return _predict(model, x, P, u, dt, substeps, transition=True, structured=structured)


def _predict(model, x, P, u, dt, substeps, *, transition, structured=True):
    n = x.shape[0]
    eye = jnp.eye(n, dtype=x.dtype)
    Q = model.process_noise()
    Sigma_u = model.input_noise()
    midpoint_noise = model.noise_discretisation == "midpoint"
    h = dt / substeps

    def f(state):
        return model.dynamics(state, u)

    def substep(x, P):
        if Sigma_u is None:
            k1, A = value_and_jacobian(model.dynamics, 0, x, u)
        else:
            k1, (A, B) = value_and_jacobian(model.dynamics, (0, 1), x, u)
        L = model.noise_input(x, u)
        G = L @ Q @ L.T
        # The held input's noise is one draw per sample: over the substeps the terms add up
        # to B Sigma_u B^T dt^2.
        input_noise = None if Sigma_u is None else (h * dt) * (B @ Sigma_u @ B.T)
        propagated = model.propagate_covariance(A, P, G, h) if structured else None
        if propagated is None:
            Ah = A * h
            Phi = eye + Ah + 0.5 * Ah @ Ah
            if midpoint_noise:
                # h Phi(h/2) G Phi(h/2)^T: the same to O(h^2), positive semi-definite always.
                half = eye + 0.5 * Ah
                Qd = h * (half @ G @ half.T)
            else:
                AG = A @ G
                Qd = G * h + 0.5 * h * h * (AG + AG.T)
            if input_noise is not None:
                # Into Qd before the sum, as the dense form always did: the same rounding,
                # so the results made with it stay bit for bit.
                Qd = Qd + input_noise
            P_next = Phi @ P @ Phi.T + Qd
        else:
            P_next, Phi = propagated
            if input_noise is not None:
                P_next = P_next + input_noise
        P = symmetrize(P_next)
        return _rk4(f, x, h, k1), P, Phi

    def one(carry, _):
        x, P, _ = substep(*carry)
        return (x, P), None

    if not transition:
        if substeps == 1:
            (x, P), _ = one((x, P), None)
        else:
            (x, P), _ = jax.lax.scan(one, (x, P), None, length=substeps)
        return x, P

    def with_transition(carry, _):
        x, P, Phi_total = carry
        x, P, Phi = substep(x, P)
        return (x, P, Phi @ Phi_total), None

    if substeps == 1:
        (x, P, Phi), _ = with_transition((x, P, eye), None)
    else:
        (x, P, Phi), _ = jax.lax.scan(with_transition, (x, P, eye), None, length=substeps)
    return x, P, Phi


def split_weights(splits: int, ratio: float) -> np.ndarray:
    """Information fractions beta_j (summing to 1) of a split update, growing by `ratio`.

    The first sub-updates carry a tiny share of the measurement's information, so the
    estimate moves along the nonlinear measurement manifold in small, re-linearised steps
    (a discrete homotopy from prior to posterior) instead of one long tangent step.
    """
    beta = np.asarray(ratio, float) ** np.arange(splits)
    return beta / beta.sum()


class _Prior(NamedTuple):
    """What every way of assimilating one sample shares: the masked measurement linearised
    at the prior, its gain K, the model's gain factors (None: none), and what the update
    reports."""

    meas: MaskedMeasurement
    K: Array
    scale: Array | None
    info: UpdateInfo


def _prior_terms(model, x, P, z, u, dt) -> tuple[Array, _Prior]:
    """(the predicted P the sample is assimilated with, its `_Prior`): P plus the model's
    `adaptive_noise` for this sample, if any."""
    meas = masked_measurement(model, x, u, z)
    chol, info = innovation_terms(P, meas)
    extra = model.adaptive_noise(x, P, u, jnp.asarray(dt, x.dtype), meas, info, chol)
    if extra is not None:
        P = P + extra
        chol, info = innovation_terms(P, meas)
    scale = model.gain_scale(x, P, u, meas.present)
    return P, _Prior(meas, _scaled(scale, gain(chol, meas.H, P)), scale, info)


def _scaled(scale, K):
    return K if scale is None else scale[:, None] * K


def _gain(P, H, R, scale):
    return _scaled(scale, gain(innovation_covariance(P, H, R)[1], H, P))


def _assimilate(model, x, P, u, prior: _Prior, *, iterations, splits, split_ratio, bounds):
    """(x, P) after assimilating the sample described by `prior` (see `update`)."""
    eye = jnp.eye(x.shape[0], dtype=x.dtype)

    meas = prior.meas
    measured = jnp.any(meas.present)

    def sub_update(x, P, R_sub, y, H, K):
        # (y, H, K): the linearisation at x and its gain for R_sub.
        x_ref = x
        for i in range(iterations):
            if i > 0:
                y, H = relinearise(model, x, u, meas)
                K = _gain(P, H, R_sub, prior.scale)
            x = x_ref + K @ (y - H @ (x_ref - x))
        IKH = eye - K @ H
        P = symmetrize(IKH @ P @ IKH.T + K @ R_sub @ K.T)
        if bounds is None:
            return x, P
        # Only after a real update: a sample with nothing measured leaves (x, P) as they are,
        # so the constraint is not applied twice (e.g. at a chunk seam of `logs.estimate`).
        x_c, P_c = truncate(x, P, *bounds)
        return jnp.where(measured, x_c, x), jnp.where(measured, P_c, P)

    if splits == 1:
        # The prior's gain, not a second one: inside the split-start branch XLA could not
        # share it with `_prior_terms`.
        return sub_update(x, P, meas.R, meas.innovation, meas.H, prior.K)

    # A scan, not an unrolled loop: the compiled program stays the size of one update.
    def body(carry, beta):
        x, P = carry
        R_sub = meas.R / beta
        y, H = relinearise(model, x, u, meas)
        return sub_update(x, P, R_sub, y, H, _gain(P, H, R_sub, prior.scale)), None

    weights = jnp.asarray(split_weights(splits, split_ratio), dtype=x.dtype)
    (x, P), _ = jax.lax.scan(body, (x, P), weights)
    return x, P


def update(
    model: AbstractDesignModel,
    x: Float[Array, " n"],
    P: Float[Array, "n n"],
    z: Float[Array, " m"],
    u: Float[Array, " p"],
    *,
    iterations: int = 1,
    splits: int = 1,
    split_ratio: float = 10.0,
    bounds: tuple[Float[ArrayLike, " n"], Float[ArrayLike, " n"]] | None = None,
    dt: Float[ArrayLike, ""] = 0.0,
) -> tuple[Float[Array, " n"], Float[Array, "n n"], UpdateInfo]:
    """Measurement update at one sample, Joseph form, NaN entries of z skipped.

    With `iterations` > 1 each (sub-)update is iterated (Gauss-Newton on the MAP problem):
    x_{i+1} = x + K_i (z - h(x_i) - H_i (x - x_i)), K_i from H_i = dh/dx(x_i); P uses the
    last linearisation. With `splits` > 1 the measurement is assimilated as `splits`
    sequential sub-updates with covariances R / beta_j (`split_weights`), each re-linearised
    at the current estimate. For a linear model both options give exactly the plain update.
    With `bounds` = (lo, hi) each sub-update of a sample with at least one measured entry is
    followed by the PDF truncation of the state to lo <= x <= hi
    (`filters.constraints.truncate`). (x, P) is the prediction; the model's
    `adaptive_noise` for the sample is added to P first, with `dt` [s] the interval it was
    predicted over.

    Returns:
        (x_post, P_post, UpdateInfo). The innovation, S, log-likelihood and NIS are those
        of the prior linearisation (the filter's predictive distribution of z).
    """
    P, prior = _prior_terms(model, x, P, z, u, dt)
    x, P = _assimilate(
        model, x, P, u, prior, iterations=iterations, splits=splits, split_ratio=split_ratio,
        bounds=bounds,
    )  # fmt: skip
    return x, P, prior.info


def _check_reference(model, reference: NeesReference, T: int) -> None:
    n, states = len(model.state_names), tuple(reference.states)
    if (
        not states
        or len(set(states)) != len(states)
        or not all(isinstance(i, int | np.integer) and 0 <= i < n for i in states)
    ):
        raise ValueError(f"NeesReference.states must be distinct state indices in [0, {n}) "
                         f"of {list(model.state_names)}, got {states}.")  # fmt: skip
    if np.shape(reference.truth) != (T, len(states)):
        raise ValueError(f"NeesReference.truth must have shape (T, k) = ({T}, {len(states)}) "
                         f"(one column per state), got {np.shape(reference.truth)}.")  # fmt: skip


def _check_run_inputs(model, x0, P0, ts, us, zs) -> None:
    n, m = len(model.state_names), len(model.measurement_names)
    shapes = {"x0": np.shape(x0), "P0": np.shape(P0), "ts": np.shape(ts), "us": np.shape(us),
              "zs": np.shape(zs)}  # fmt: skip
    if shapes["x0"] != (n,):
        raise ValueError(f"x0 must have shape ({n},) = {list(model.state_names)}, got "
                         f"{shapes['x0']}.")  # fmt: skip
    if shapes["P0"] != (n, n):
        raise ValueError(f"P0 must have shape ({n}, {n}), got {shapes['P0']}.")
    if len(shapes["ts"]) != 1 or shapes["ts"][0] < 1:
        raise ValueError(f"ts must be a 1-D array of sample times, got shape {shapes['ts']}.")
    T = shapes["ts"][0]
    if len(shapes["zs"]) != 2 or shapes["zs"] != (T, m):
        raise ValueError(
            f"measurements must have shape (T, {m}) = (len(ts), {list(model.measurement_names)})"
            f" = ({T}, {m}), got {shapes['zs']}."
        )
    if len(shapes["us"]) != 2 or shapes["us"][0] != T:
        raise ValueError(f"inputs must have shape ({T}, p) like ts, got {shapes['us']}.")
    _check_noise_shapes(model, x0, us)
    if is_concrete(ts):
        t = np.asarray(ts, float)
        check_finite("ts", t)
        check_increasing("ts", t)
    check_finite("x0", x0)
    check_finite("inputs", us, what="Inputs may not be missing; interpolate them first.")
    check_covariance("P0", P0)
    check_covariance("Q (process noise)", model.process_noise(), definite=False)
    check_covariance("R (measurement noise)", model.measurement_noise())


def _check_noise_shapes(model, x0, us) -> None:
    """The input width and the Q, R (and input-noise) sizes against the design model, named,
    before anything is traced (JAX would clamp or broadcast, or fail deep inside)."""
    n, m, p = len(model.state_names), len(model.measurement_names), len(model.input_names)
    name = type(model).__name__
    if p and np.shape(us)[1] != p:
        raise ValueError(f"inputs must have shape (T, {p}) = (len(ts), {list(model.input_names)})"
                         f" for {name}, got {np.shape(us)}.")  # fmt: skip
    u0 = jax.ShapeDtypeStruct(np.shape(us)[1:], jnp.float64)
    x = jax.ShapeDtypeStruct((n,), jnp.float64)
    q = jax.eval_shape(model.noise_input, x, u0).shape[-1]
    expected = {"Q (process noise)": (model.process_noise(), (q, q)),
                "R (measurement noise)": (model.measurement_noise(), (m, m))}  # fmt: skip
    if model.input_noise() is not None:
        expected["the input noise"] = (model.input_noise(), (np.shape(us)[1],) * 2)
    for label, (value, shape) in expected.items():
        if np.shape(value) != shape:
            raise ValueError(f"{name}'s {label} must have shape {shape}, got {np.shape(value)}.")


class FilterState(NamedTuple):
    """The filter's state between samples: what `step` carries from one sample to the next.

    Attributes:
        x: (n,) posterior mean at time t. P: (n, n) its covariance.
        t: () time of the last sample assimilated [s].
        u: (p,) input at that sample (held until the next one).
        index: () number of samples assimilated so far (the split start looks at it).
        diverged: () whether the run has diverged; from then on (x, P) hold the last good
            estimate. diverged_index: () index of the first diverged sample, or the
            `never` value given to `init_state`.
    """

    x: Float[Array, " n"]
    P: Float[Array, "n n"]
    t: Float[Array, ""]
    u: Float[Array, " p"]
    index: Int[Array, ""]
    diverged: Bool[Array, ""]
    diverged_index: Int[Array, ""]


class StepOutput(NamedTuple):
    """What `step` reports at one sample: the posterior, the outputs and the innovation."""

    x: Float[Array, " n"]
    P: Float[Array, "n n"]
    outputs: Float[Array, " k"]
    outputs_std: Float[Array, " k"]
    info: UpdateInfo


def init_state(
    x0: Float[ArrayLike, " n"],
    P0: Float[ArrayLike, "n n"],
    t0: Float[ArrayLike, ""],
    u0: Float[ArrayLike, " p"],
    *,
    never: int,
) -> FilterState:
    """The state before the first sample: the prior (x0, P0) at time t0 with input u0.

    The first `step` (at t0) then predicts over dt = 0 and updates the prior.

    Args:
        x0: (n,) prior mean. P0: (n, n) prior covariance. t0: time of the first sample [s].
        u0: (p,) input at the first sample. never: the `diverged_index` of a run that does
            not diverge (e.g. the number of samples T).
    """
    return FilterState(
        jnp.asarray(x0, float), jnp.asarray(P0, float), jnp.asarray(t0, float),
        jnp.asarray(u0, float), jnp.array(0, jnp.int32), jnp.array(False),
        jnp.array(never, jnp.int32),
    )  # fmt: skip


def model_bounds(model: AbstractDesignModel, options: "FilterOptions"):
    """The state bounds `step` applies: `model.state_bounds()` with `constrain`, else None.

    Raises:
        ValueError: `constrain=True` for a model without bounds.
    """
    if not options.constrain:
        return None
    bounds = model.state_bounds()
    if bounds is None:
        raise ValueError(
            f"FilterOptions(constrain=True) needs state bounds, but {type(model).__name__}"
            ".state_bounds() returns None."
        )
    return bounds


def step(
    model: AbstractDesignModel,
    state: FilterState,
    t: Float[ArrayLike, ""],
    u: Float[ArrayLike, " p"],
    z: Float[ArrayLike, " m"],
    *,
    options: "FilterOptions | None" = None,
) -> tuple[FilterState, StepOutput]:
    """One sample of the continuous-discrete EKF: predict from `state.t` to t, update with z.

    The prediction holds the previous sample's input `state.u`; the update uses u (NaN
    entries of z are skipped). The first `options.split_samples` samples of a run (by
    `state.index`) use the split update. A sample whose posterior is unhealthy (non-finite,
    a non-positive variance, or `model.is_plausible` false) marks the run diverged, and the
    state then holds its last good estimate. `run_filter` is a `lax.scan` of this function;
    a long log can be run in pieces by carrying the returned state.

    Args:
        model: the design model. state: the filter state after the previous sample.
        t: time of this sample [s], after `state.t`. u: (p,) input. z: (m,) measurement.
        options: numerical settings (default `FilterOptions()`).

    Returns:
        (the new `FilterState`, the `StepOutput` of this sample).
    """
    options = FilterOptions() if options is None else options
    new_state, out, _ = _step(model, state, t, u, z, options, transition=False)
    return new_state, out


def _step(model, state, t, u, z, options, *, transition):
    """`step`, and its prediction (x_pred, P_pred, Phi) (Phi None unless `transition`): the
    smoother stores them instead of predicting a second time."""
    bounds = model_bounds(model, options)
    t = jnp.asarray(t, float)
    u = jnp.asarray(u, float)
    dt = t - state.t
    if transition:
        x_pred, P_pred, Phi = predict_with_transition(
            model, state.x, state.P, state.u, dt, substeps=options.substeps,
            structured=options.structured,
        )  # fmt: skip
    else:
        x_pred, P_pred = predict(model, state.x, state.P, state.u, dt, substeps=options.substeps,
                                 structured=options.structured)  # fmt: skip
        Phi = None

    P_pred, prior = _prior_terms(model, x_pred, P_pred, z, u, dt)

    def assimilate(splits):
        return _assimilate(
            model, x_pred, P_pred, u, prior, iterations=options.iterations, splits=splits,
            split_ratio=options.split_ratio, bounds=bounds,
        )  # fmt: skip

    if options.splits == 1 or options.split_samples == 0:
        x_post, P_post = assimilate(1)
    else:
        # One branch on the assimilation only: the prediction, prior linearisation, health
        # check and outputs are then traced and compiled once (a smaller, faster-compiling
        # program, derivatives above all).
        x_post, P_post = jax.lax.cond(
            state.index < options.split_samples,
            lambda: assimilate(options.splits),
            lambda: assimilate(1),
        )
    healthy = is_healthy(model, x_post, P_post)
    newly = ~state.diverged & ~healthy
    diverged = state.diverged | ~healthy
    x_out = jnp.where(diverged, state.x, x_post)
    P_out = jnp.where(diverged, state.P, P_post)
    y, y_std = output_moments(model, x_out, P_out, u)
    new_state = FilterState(
        x_out, P_out, t, u, state.index + 1, diverged,
        jnp.where(newly, state.index, state.diverged_index),
    )  # fmt: skip
    return new_state, StepOutput(x_out, P_out, y, y_std, prior.info), (x_pred, P_pred, Phi)


def run_steps(
    model: AbstractDesignModel,
    state: FilterState,
    ts: Float[ArrayLike, " T"],
    us: Float[ArrayLike, "T p"],
    zs: Float[ArrayLike, "T m"],
    *,
    options: "FilterOptions | None" = None,
    valid: Bool[ArrayLike, " T"] | None = None,
    reference: NeesReference | None = None,
) -> tuple[FilterState, FilterResult]:
    """`step` over a sequence of samples from a given state (a `lax.scan`); no checks.

    Args:
        model, options: as `step`. state: the state before ts[0] (`init_state`, or the
            final state of a previous piece of the same record).
        ts: (T,) sample times [s]. us: (T, p) inputs. zs: (T, m) measurements (NaN missing).
        valid: (T,) False marks padding samples that leave the state unchanged (their rows
            of the result are to be dropped); None: all samples are real.
        reference: true values of some states (T rows): the result's `nees` per sample.

    Returns:
        (the state after the last valid sample, the `FilterResult` of the T samples).
    """
    options = FilterOptions() if options is None else options
    return _run_steps(model, state, ts, us, zs, options, valid, transition=False,
                      reference=reference)[:2]  # fmt: skip


def _run_steps(model, state, ts, us, zs, options, valid, *, transition, reference=None):
    """`run_steps`, and with `transition` each sample's prediction (x_pred (T, n), P_pred
    (T, n, n), Phi (T, n, n): from the sample before to this one), else None."""
    rows = None if reference is None else np.asarray(reference.states)

    def body(state, inp):
        t, u, z, ok, truth = inp
        new, out, prediction = _step(model, state, t, u, z, options, transition=transition)
        if valid is not None:
            new = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, state)
        nees = None
        if reference is not None:
            nees = normalised_square(out.x[rows] - truth, out.P[rows[:, None], rows[None, :]])
        emitted = (out.x, jnp.diagonal(out.P), out.P if options.full_covariance else None,
                   out.outputs, out.outputs_std, out.info,
                   prediction if transition else None, nees)  # fmt: skip
        return new, emitted

    ts = jnp.asarray(ts, float)
    ok = jnp.ones(ts.shape, bool) if valid is None else jnp.asarray(valid, bool)
    truth = None if reference is None else jnp.asarray(reference.truth, float)
    sequence = (ts, jnp.asarray(us, float), jnp.asarray(zs, float), ok, truth)
    # The carries the posterior decides, batched as the inputs are: the scan's batching
    # rule then settles in one round instead of several (`_batching`).
    x, P, diverged, index = batched_like(
        (state.x, state.P, state.diverged, state.diverged_index), (model, state, sequence)
    )
    state = state._replace(x=x, P=P, diverged=diverged, diverged_index=index)
    state, (x, P_diag, P_full, y, y_std, info, prediction, nees) = jax.lax.scan(
        jax.checkpoint(body) if options.checkpoint else body, state, sequence
    )
    result = FilterResult(
        ts=ts,
        x=x,
        P_diag=P_diag,
        P=P_full,
        outputs=y,
        outputs_std=y_std,
        innovation=info.innovation,
        innovation_cov=info.innovation_cov,
        loglik=info.loglik,
        nis=info.nis,
        num_measured=info.num_measured,
        diverged=state.diverged,
        diverged_index=state.diverged_index,
        nees=nees,
    )
    return state, result, prediction


def run_filter(
    model: AbstractDesignModel,
    x0: Float[ArrayLike, " n"],
    P0: Float[ArrayLike, "n n"],
    ts: Float[ArrayLike, " T"],
    us: Float[ArrayLike, "T p"],
    zs: Float[ArrayLike, "T m"],
    *,
    options: "FilterOptions | None" = None,
    reference: NeesReference | None = None,
) -> FilterResult:
    """Run the continuous-discrete EKF over one record of samples.

    The first sample is an update of the prior (x0, P0) at ts[0]; the filter then predicts
    to each next sample time (with the previous sample's input held) and updates there
    (`step`). NaN entries of `zs` are missing measurements and are skipped. Batch with
    `jax.vmap`.

    Args:
        model: the design model.
        x0: (n,) prior mean at ts[0]. P0: (n, n) prior covariance, positive definite.
        ts: (T,) strictly increasing sample times [s] (need not be uniform).
        us: (T, p) inputs at the sample times.
        zs: (T, m) measurements (NaN = missing).
        options: numerical settings (default `FilterOptions()`).
        reference: the true values of some states (`NeesReference`, T rows): the result's
            `nees` then holds their NEES at each sample, without `full_covariance`.

    Returns:
        A `FilterResult`.

    Example:
        >>> import jax
        >>> import vke_jax as vk
        >>> traj = vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), vk.ThesisManeuver(),
        ...                    rate=100.0, duration=0.5)
        >>> z = vk.sample_sensors(traj, key=jax.random.key(0))
        >>> model = vk.LinearStochasticModel()
        >>> us, zs = model.signals(traj.inputs[:, 0], traj.inputs[:, 1], z)
        >>> x0, P0 = vk.ls_initial_state(0.1)
        >>> result = run_filter(model, x0, P0, traj.ts, us, zs)
        >>> result.x.shape, bool(result.diverged)
        ((51, 17), False)
    """
    options = FilterOptions() if options is None else options
    _check_run_inputs(model, x0, P0, ts, us, zs)
    if reference is not None:
        _check_reference(model, reference, np.shape(ts)[0])
    model_bounds(model, options)
    T = np.shape(ts)[0]
    ts = jnp.asarray(ts, float)
    us = jnp.asarray(us, float)
    state = init_state(x0, P0, ts[0], us[0], never=T)
    return run_steps(model, state, ts, us, zs, options=options, reference=reference)[1]
