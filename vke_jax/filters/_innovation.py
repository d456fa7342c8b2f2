"""What every form of the filter computes at a measurement, written once.

The continuous-discrete EKF (`ekf.step`, `ekf.update`, and through them the chunked log
runner) and the continuous-time filter (`continuous`) share: the masking of missing
measurements, the innovation covariance S and its gain, the NIS and log-likelihood from a
Cholesky factor, the reported outputs with their standard deviation, and the health check
that flags divergence.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._linalg import cho_solve_unrolled, cholesky_unrolled, logdet_from_cholesky, symmetrize
from .._types import Array, Bool, Float


class UpdateInfo(NamedTuple):
    """What the measurement update reports: innovation, S, log-likelihood, NIS, count."""

    innovation: Array
    innovation_cov: Array
    loglik: Array
    nis: Array
    num_measured: Array


def value_and_jacobian(fn, argnums, *args):
    """(fn(*args), its Jacobians w.r.t. `argnums`) from one forward-mode pass.

    The value comes out of the same pass as the Jacobian (`has_aux`), so the traced program
    holds fn once rather than twice.
    """

    def twice(*a):
        value = fn(*a)
        return value, value

    jac, value = jax.jacfwd(twice, argnums=argnums, has_aux=True)(*args)
    return value, jac


class MaskedMeasurement(NamedTuple):
    """One measurement linearised at x, with its missing (NaN) entries taken out.

    A missing entry has a zero innovation, a zero H row and a unit, decoupled entry of the
    noise covariance: it then contributes nothing to a gain, the NIS or the log-likelihood.

    Attributes:
        z_filled: (m,) z with the missing entries set to 0.
        present: (m,) which entries were measured. mask: (m,) the same as 0/1 floats.
        innovation: (m,) z - h(x, u), 0 where missing.
        H: (m, n) dh/dx at x, zero rows where missing.
        R: (m, m) the masked noise covariance (R_eff), or density Rc = R dt.
    """

    z_filled: Float[Array, " m"]
    present: Bool[Array, " m"]
    mask: Float[Array, " m"]
    innovation: Float[Array, " m"]
    H: Float[Array, "m n"]
    R: Float[Array, "m m"]


def masked_measurement(
    model, x, u, z, *, interval=None, joint_input_pass=True
) -> MaskedMeasurement:
    """Linearise the measurement at (x, u) and mask the missing entries of z.

    The noise is the model's R plus, for a measured input, D Sigma_u D^T (D = dh/du).

    Args:
        model: the design model. x: (n,) state. u: (p,) input. z: (m,) measurement, NaN
            where missing.
        interval: None for the per-sample covariance R (the continuous-discrete update);
            the sample interval dt [s] for the continuous-time filter's density R dt.
        joint_input_pass: with a measured input, take D from the same forward pass as H
            (the traced program then holds h once); False: from a pass of its own. The two
            agree to rounding, but the continuous-time filter's stiff start amplifies
            rounding (a 1-ulp change of x0 moves its ND estimate by 1e-3), so it keeps the
            order of operations its results were made with.

    Returns:
        A `MaskedMeasurement`.
    """
    present = jnp.isfinite(z)
    mask = present.astype(x.dtype)
    R = model.measurement_noise()
    Sigma_u = model.input_noise()
    if Sigma_u is not None and joint_input_pass:
        z_lin, (H, D) = value_and_jacobian(model.measurement, (0, 1), x, u)
    else:
        z_lin, H = value_and_jacobian(model.measurement, 0, x, u)
        if Sigma_u is not None:
            D = jax.jacfwd(model.measurement, argnums=1)(x, u)
    if Sigma_u is not None:
        R = R + D @ Sigma_u @ D.T
    if interval is not None:
        R = R * interval
    R_eff = R * (mask[:, None] * mask[None, :]) + jnp.diag(1.0 - mask)
    z_filled = jnp.where(present, z, 0.0)
    return MaskedMeasurement(z_filled, present, mask, *_masked(z_filled, mask, z_lin, H), R_eff)


def relinearise(
    model, x: Float[Array, " n"], u: Float[Array, " p"], meas: MaskedMeasurement
) -> tuple[Float[Array, " m"], Float[Array, "m n"]]:
    """The masked innovation and H of `meas`'s measurement, linearised at another x.

    Returns:
        (innovation (m,), H (m, n)), zero where the measurement is missing.
    """
    z_lin, H = value_and_jacobian(model.measurement, 0, x, u)
    return _masked(meas.z_filled, meas.mask, z_lin, H)


def _masked(z_filled, mask, z_lin, H):
    return (z_filled - z_lin) * mask, H * mask[:, None]


def innovation_covariance(
    P: Float[Array, "n n"], H: Float[Array, "m n"], R: Float[Array, "m m"]
) -> tuple[Float[Array, "m m"], Float[Array, "m m"]]:
    """S = H P H^T + R (kept symmetric) and its lower Cholesky factor."""
    S = symmetrize(H @ P @ H.T + R)
    return S, cholesky_unrolled(S)


def gain(
    chol: Float[Array, "m m"], H: Float[Array, "m n"], P: Float[Array, "n n"]
) -> Float[Array, "n m"]:
    """K = P H^T C^-1 from the Cholesky factor of C.

    C is S for the discrete update's gain, or the density Rc for the Kalman-Bucy gain
    P H^T Rc^-1.
    """
    return cho_solve_unrolled(chol, H @ P).T


def nis_and_loglik(
    chol: Float[Array, "m m"], innovation: Float[Array, " m"], mask: Float[Array, " m"]
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """The NIS y^T S^-1 y and log N(y; 0, S) over the measured entries, from chol(S)."""
    nis = innovation @ cho_solve_unrolled(chol, innovation[:, None])[:, 0]
    count = jnp.sum(mask)
    loglik = -0.5 * (nis + logdet_from_cholesky(chol) + count * jnp.log(2.0 * jnp.pi))
    return nis, loglik


def innovation_terms(
    P: Float[Array, "n n"], meas: MaskedMeasurement
) -> tuple[Float[Array, "m m"], UpdateInfo]:
    """The Cholesky factor of S = H P H^T + R_eff and what an update reports about meas.

    Args:
        P: (n, n) the covariance the measurement is predicted with.
        meas: the `masked_measurement` (per-sample R).

    Returns:
        (chol(S) (m, m), `UpdateInfo`).
    """
    S, chol = innovation_covariance(P, meas.H, meas.R)
    nis, loglik = nis_and_loglik(chol, meas.innovation, meas.mask)
    count = jnp.sum(meas.present.astype(jnp.int32))
    return chol, UpdateInfo(meas.innovation, S, loglik, nis, count)


def output_moments(
    model, x: Float[Array, " n"], P: Float[Array, "n n"], u: Float[Array, " p"]
) -> tuple[Float[Array, " k"], Float[Array, " k"]]:
    """The reported outputs y = g(x, u) and their std by linearisation.

    Var(y) = J P J^T + D Sigma_u D^T with J = dg/dx and, for a model with measured inputs
    (`input_noise` not None), D = dg/du: an output computed from a measured input (the ND
    forces from the measured wheel speeds) carries that input's noise besides the state's
    uncertainty. The cross-covariance of the posterior with the current input's noise is
    neglected (a design model that needs it exactly carries the input as a state).

    Args:
        model: the design model. x: (n,) state. P: (n, n) its covariance. u: (p,) input.

    Returns:
        (y (k,), std (k,)) in the outputs' units.
    """
    Sigma_u = model.input_noise()
    y = model.outputs(x, u)
    if Sigma_u is None:
        J = jax.jacfwd(model.outputs)(x, u)
        y_var = jnp.einsum("kn,nm,km->k", J, P, J)
    else:
        J, D = jax.jacfwd(model.outputs, argnums=(0, 1))(x, u)
        y_var = jnp.einsum("kn,nm,km->k", J, P, J) + jnp.einsum("kp,pq,kq->k", D, Sigma_u, D)
    return y, jnp.sqrt(jnp.maximum(y_var, 0.0))


def is_healthy(model, x: Float[Array, " n"], P: Float[Array, "n n"]) -> Bool[Array, ""]:
    """False when the estimate has diverged: a non-finite x or P, a non-positive variance
    (a diagonal entry of P, or of the information matrix Y), or `model.is_plausible` false.
    """
    return (
        jnp.all(jnp.isfinite(x))
        & jnp.all(jnp.isfinite(P))
        & jnp.all(jnp.diagonal(P) > 0)
        & model.is_plausible(x)
    )
