"""The RTS smoother over a long log (`vke estimate --smooth`), for `workflows.logs`.

The forward pass is the log runner's own filter (`logs._Runner`; its table is the filter's,
number for number): run with `moments=True`, each piece also returns what the backward pass
reads of every sample (`filters.smoother.FilterMoments`: the filtered x and P, the
prediction x_pred, P_pred from the sample before and its Phi; the symmetric matrices
packed to their upper triangles, `pack_moments`), and a `MomentStore` appends them row by
row to a temporary file. The backward pass (`smooth_log`) then walks the log from its end
in chunks of `length` rows (the last chunk padded, so every chunk runs one compiled
program), reads each chunk's rows back and smooths them (`filters.smoother.smooth_moments`),
carrying the smoothed moments of the chunk's first row to the chunk before: no filter runs
twice. Memory: a few chunks' moments and the (T, k) estimate tables, never T covariances;
disk: 8 (2 n + n (n + 1) + n^2) bytes a row (2.6 kB for the 12-state ND filter, 5 kB for
the 17-state LS one), removed when the store is closed.
"""

import os
import tempfile

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._constants import ESTIMATE_NAMES
from ..filters.ekf import FilterResult
from ..filters.smoother import FilterMoments, end_carry, smooth_moments

# Pieces of the forward pass kept on the device before they are written (JAX keeps running
# the next ones meanwhile).
_IN_FLIGHT = 2


def _triangle(n: int):
    """(the upper triangle's (rows, columns), the packed position of each (i, j))."""
    rows, cols = np.triu_indices(n)
    position = np.zeros((n, n), np.int32)
    position[rows, cols] = np.arange(len(rows))
    return (rows, cols), np.maximum(position, position.T)


def pack_moments(moments: FilterMoments):
    """(T, w) rows: x, the upper triangle of P, x_pred, that of P_pred, Phi."""
    T, n = moments.x.shape
    (rows, cols), _ = _triangle(n)
    return jnp.concatenate([moments.x, moments.P[:, rows, cols], moments.x_pred,
                            moments.P_pred[:, rows, cols], moments.Phi.reshape(T, n * n)],
                           axis=1)  # fmt: skip


def unpack_moments(rows, n: int) -> FilterMoments:
    """The `FilterMoments` of `pack_moments`' rows (n states)."""
    _, position = _triangle(n)
    m = n * (n + 1) // 2
    x, P, x_pred, P_pred, Phi = jnp.split(rows, np.cumsum([n, m, n, m]), axis=1)
    return FilterMoments(x, P[:, position], x_pred, P_pred[:, position],
                         Phi.reshape(-1, n, n))  # fmt: skip


def row_width(n: int) -> int:
    """Numbers per row of `pack_moments` for n states."""
    return 2 * n + n * (n + 1) + n * n


class MomentStore:
    """The forward pass's moments of a log, row after row, in a temporary file.

    `append` the (padded) pieces of the forward pass in order, then `read` rows back; `close`
    (or leaving a `with` block) removes the file, also after an error.

    Args:
        n: number of states.
        directory: where the temporary folder is made; None: the system's (`TMPDIR`). A
            /tmp in memory (tmpfs) would hold the whole file in RAM: `vke estimate` puts it
            beside its output file instead.
    """

    def __init__(self, n: int, directory: str | None = None):
        self.n = n
        self.width = row_width(n)
        self.rows = 0  # rows written
        self._pending = []  # (device rows, valid rows) not written yet
        self._dir = tempfile.TemporaryDirectory(prefix="vke_smooth_", dir=directory)
        self._file = open(os.path.join(self._dir.name, "moments.f8"), "w+b")  # noqa: SIM115

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def append(self, rows, valid: int) -> None:
        """The next `valid` rows of the log: the first of a piece's packed rows (device)."""
        self._pending.append((rows, valid))
        while len(self._pending) > _IN_FLIGHT:
            self._write(*self._pending.pop(0))

    def flush(self) -> None:
        """Write the pieces still pending."""
        while self._pending:
            self._write(*self._pending.pop(0))

    def _write(self, rows, valid):
        block = np.ascontiguousarray(np.asarray(rows)[:valid], np.float64)
        self._file.seek(self.rows * self.width * 8)
        self._file.write(block.data)
        self.rows += valid

    def read(self, start: int, stop: int) -> np.ndarray:
        """Rows start:stop, (stop - start, width)."""
        self.flush()
        count = (stop - start) * self.width
        self._file.seek(start * self.width * 8)
        data = np.fromfile(self._file, np.float64, count)
        return data.reshape(stop - start, self.width)

    def close(self) -> None:
        self._pending = []
        if not self._file.closed:
            self._file.close()
        self._dir.cleanup()


@eqx.filter_jit
def _backward(est, carry, rows, us, valid, offset, diverged_index):
    moments = unpack_moments(rows, carry.x.shape[0])
    carry, (x, P_diag, _, y, y_std) = smooth_moments(
        est.model, moments, us, carry=carry, options=est.options, valid=valid, offset=offset,
        diverged_index=diverged_index, outputs_in_scan=False,
    )  # fmt: skip
    # Only the reported columns leave the program (`as_run` reads the outputs).
    T = x.shape[0]
    zero = jnp.zeros(T)  # the innovation terms: unused (XLA drops them)
    result = FilterResult(
        ts=zero, x=x, P_diag=P_diag, P=None, outputs=y, outputs_std=y_std,
        innovation=jnp.zeros((T, 0)), innovation_cov=jnp.zeros((T, 0, 0)), loglik=zero,
        nis=zero, num_measured=jnp.zeros(T, jnp.int32), diverged=jnp.array(False),
        diverged_index=diverged_index,
    )  # fmt: skip
    sm = est.as_run(result)
    return carry, (sm.estimate, sm.std, sm.lam, sm.lam_std)


def smooth_log(est, store: MomentStore, us, *, length: int, never: int, diverged_index: int):
    """Smoothed estimate columns of a whole log from its forward pass's moments.

    Args:
        est: the `FilterEstimator` whose filter ran the forward pass. store: that pass's
            `MomentStore` (the rows of the log from its first on; after a divergence it may
            end early). us: (T, p) the log's inputs (NumPy, validated). length: rows per
            chunk of the backward pass. never: the `diverged_index` of a run that does not
            diverge. diverged_index: the forward pass's (`never` if it did not diverge).

    Returns:
        (estimate (T, 7), std (T, 7), lam (T,), lam_std (T,)) as NumPy arrays; NaN on the
        rows without moments (after a divergence; from `diverged_index` on the values are
        the filter's held ones).
    """
    T = len(us)
    store.flush()
    stored = min(store.rows, T)
    carry = end_carry(store.n, never=never)
    d = jnp.asarray(diverged_index, jnp.int32)
    # Filled in place, chunk by chunk from the end: a long log's columns exist once.
    columns = None
    for i in reversed(range(0, stored, length)):
        n = min(length, stored - i)
        pad = length - n
        rows, u = store.read(i, i + n), us[i : i + n]
        if pad:
            rows = np.concatenate([rows, np.broadcast_to(rows[-1], (pad, rows.shape[1]))])
            u = np.concatenate([u, np.broadcast_to(u[-1], (pad, u.shape[1]))])
        valid = np.arange(length) < n
        carry, sm = _backward(est, carry, rows, u, valid, jnp.asarray(i, jnp.int32), d)
        sm = [np.asarray(a) for a in sm]
        if columns is None:
            columns = tuple(np.full((T, *a.shape[1:]), np.nan, a.dtype) for a in sm)
        for column, a in zip(columns, sm, strict=True):
            column[i : i + n] = a[:n]
    if columns is None:  # no moments at all: the first row diverged
        k = len(ESTIMATE_NAMES)
        columns = (np.full((T, k), np.nan), np.full((T, k), np.nan), np.full(T, np.nan),
                   np.full(T, np.nan))  # fmt: skip
    return columns
