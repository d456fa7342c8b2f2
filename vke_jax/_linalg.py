"""Small dense linear algebra written in plain jnp, unrolled for a static size.

The innovation covariances of the filters are 3x3 or 5x5. LAPACK calls
(`jnp.linalg.solve`, `cholesky`) inside the filter's `lax.scan` deadlock under `shard_map` on
several CPU devices at large batches (the device threads wait on LAPACK's shared pool), and
for such tiny matrices the unrolled form is also faster. Under `vmap` every scalar below is a
batch vector, so the unrolled code vectorises across runs.
"""

import jax.numpy as jnp

from ._types import Array, Float


def cholesky_unrolled(S: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """Lower Cholesky factor L of a small symmetric positive definite S (S = L L^T).

    A non-positive pivot gives NaN entries (which the filter reports as divergence).
    """
    n = S.shape[-1]
    L = [[jnp.zeros((), S.dtype) for _ in range(n)] for _ in range(n)]
    for j in range(n):
        pivot = S[j, j] - sum((L[j][k] * L[j][k] for k in range(j)), jnp.zeros((), S.dtype))
        L[j][j] = jnp.sqrt(pivot)
        for i in range(j + 1, n):
            off = S[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), jnp.zeros((), S.dtype))
            L[i][j] = off / L[j][j]
    return jnp.stack([jnp.stack(row) for row in L])


def cho_solve_unrolled(L: Float[Array, "n n"], B: Float[Array, "n k"]) -> Float[Array, "n k"]:
    """Solve (L L^T) X = B by forward and back substitution, unrolled over n."""
    n = L.shape[-1]
    y = []
    for i in range(n):
        acc = B[i]
        for k in range(i):
            acc = acc - L[i, k] * y[k]
        y.append(acc / L[i, i])
    x = [None] * n
    for i in reversed(range(n)):
        acc = y[i]
        for k in range(i + 1, n):
            acc = acc - L[k, i] * x[k]
        x[i] = acc / L[i, i]
    return jnp.stack(x)


def logdet_from_cholesky(L: Float[Array, "n n"]) -> Float[Array, ""]:
    """log det(L L^T) = 2 sum(log diag L)."""
    return 2.0 * jnp.sum(jnp.log(jnp.diagonal(L)))


def normalised_square(err: Float[Array, " n"], P: Float[Array, "n n"]) -> Float[Array, ""]:
    """e^T P^-1 e by the unrolled Cholesky factor of sym(P) (NaN when P is not positive
    definite): the NEES of an error e with covariance P."""
    chol = cholesky_unrolled(symmetrize(P))
    return err @ cho_solve_unrolled(chol, err[:, None])[:, 0]


def symmetrize(P: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """(P + P^T)/2: keeps rounding from making a covariance asymmetric."""
    return 0.5 * (P + P.T)


def spd_inverse_unrolled(M: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """Inverse of a small symmetric positive definite M by the unrolled Cholesky factor.

    Used instead of `jnp.linalg.inv` (LAPACK getrf): two batched LAPACK calls running at once
    in one program (e.g. the LS and ND branches of a reproduction) deadlocked on the shared
    CPU thread pool, as the solves inside the scan did under `shard_map`.
    """
    L = cholesky_unrolled(M)
    return symmetrize(cho_solve_unrolled(L, jnp.eye(M.shape[-1], dtype=M.dtype)))
