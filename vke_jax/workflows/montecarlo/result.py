"""What a Monte-Carlo batch returns: per-run metrics, per-sample aggregates, the summary.

The per-device program reduces its block of runs to per-sample means over the runs that did
not diverge (`consistency.average_over_runs`) and their count (`BlockMeans`); the host pools
the blocks of every chunk and device into `StepMetrics` with `pool_blocks`.
"""

from typing import NamedTuple

import equinox as eqx
import numpy as np

from ..._constants import ESTIMATE_NAMES
from ...evaluation import consistency
from ...evaluation.metrics import stats_over_runs


class RunMetrics(NamedTuple):
    """Per-run metrics of one estimator, with a leading batch axis of B runs.

    Attributes:
        rmse: (B, 7) RMSE over the window of [vx, vy, r, Fxf, Fyf, Fxr, Fyr] (NaN where the
            estimator does not report the quantity) [m/s, m/s, rad/s, N].
        nees_mean, nis_mean: (B,) time-averaged NEES and NIS over the window (NaN without a
            covariance).
        diverged: (B,) bool. diverged_time: (B,) first divergence time [s] (NaN if none).
        converge_time: (B, 7) `consistency.time_to_converge` with `CONVERGE_BAND` [s].
        lam_rmse: (B,) lambda RMSE over the window [-]; lam_recovery_time: (B,) [s]; both
            NaN for an estimator without lambda.
        nonfinite: (B,) bool, a NaN or inf in a reported estimate.
        covered, z2_sum, counted: (B, 8) `consistency.coverage_sums` over the window of
            [vx, vy, r, Fxf, Fyf, Fxr, Fyr, lam] (`consistency.COVERAGE_NAMES`): samples
            with |error| <= 3 std, the sum of (error / std)^2, and the samples with a
            finite error and std.
    """

    rmse: np.ndarray
    nees_mean: np.ndarray
    nis_mean: np.ndarray
    diverged: np.ndarray
    diverged_time: np.ndarray
    converge_time: np.ndarray
    lam_rmse: np.ndarray
    lam_recovery_time: np.ndarray
    nonfinite: np.ndarray
    covered: np.ndarray
    z2_sum: np.ndarray
    counted: np.ndarray


class StepMetrics(NamedTuple):
    """Per-sample aggregates of one estimator over the runs that did not diverge.

    Attributes:
        anees, anis: (T,) ANEES and ANIS (NaN without a covariance or without a good run).
        runs_ok: the number of runs that did not diverge.
        err_mean, err_std: (T, 7) error envelope of [vx, vy, r, Fxf, Fyf, Fxr, Fyr].
    """

    anees: np.ndarray
    anis: np.ndarray
    runs_ok: int
    err_mean: np.ndarray
    err_std: np.ndarray


class BlockMeans(NamedTuple):
    """Per-sample means over the good runs of one block (one device's share of a chunk).

    Attributes:
        nees, nis: (..., T). err, err_sq: (..., T, 7) error and squared error.
        runs_ok: (...) the block's good runs (the weight of its means when pooled).
    """

    nees: np.ndarray
    nis: np.ndarray
    err: np.ndarray
    err_sq: np.ndarray
    runs_ok: np.ndarray


class KeptRun(NamedTuple):
    """Full trajectories of one estimator for the kept runs: estimate, std (K, T, 7), lam
    (K, T) (NaN where the estimator has none)."""

    estimate: np.ndarray
    std: np.ndarray
    lam: np.ndarray


class KeptRuns(NamedTuple):
    """The first K runs in full.

    Attributes:
        truth: (K, T, 7) true [vx, vy, r, Fxf, Fyf, Fxr, Fyr]. truth_lam: (K, T) true lambda.
        runs: {estimator name: `KeptRun`}.
    """

    truth: np.ndarray
    truth_lam: np.ndarray
    runs: dict


def pool_blocks(blocks: list[BlockMeans]) -> StepMetrics:
    """Pool block means (each with a leading axis of blocks) into `StepMetrics`.

    A block's mean counts with its number of good runs; a block without one (NaN means)
    counts with weight 0.
    """
    counts = np.concatenate([np.asarray(b.runs_ok, float).reshape(-1) for b in blocks])
    total = float(np.sum(counts))
    denom = total if total > 0 else np.nan

    def pooled(field):
        means = np.concatenate([np.asarray(getattr(b, field)) for b in blocks])
        w = counts.reshape((-1,) + (1,) * (means.ndim - 1))
        return np.sum(np.where(w > 0, w * means, 0.0), axis=0) / denom

    mean, mean_sq = pooled("err"), pooled("err_sq")
    return StepMetrics(
        anees=pooled("nees"),
        anis=pooled("nis"),
        runs_ok=int(round(total)),
        err_mean=mean,
        err_std=np.sqrt(np.maximum(mean_sq - mean**2, 0.0)),
    )


class MonteCarloResult(eqx.Module):
    """Per-run metrics and per-sample aggregates of a Monte-Carlo batch (NumPy arrays).

    Attributes:
        offsets, seeds, vx0: (B,) the runs' offsets e, noise seeds and true initial speeds.
        ts: (T,) sample times [s]. window: the RMSE/consistency window [s].
        estimators: the estimator objects run (their `name` keys the dicts below).
        per_run: {estimator name: `RunMetrics`}.
        per_step: {estimator name: `StepMetrics`}.
        kept: `KeptRuns` of the first K runs, or None.
        devices, chunk_size: how it ran. compile_s, run_s, wall_s: compile time, time of the
            chunks after compiling, total time of the call [s].
    """

    offsets: np.ndarray
    seeds: np.ndarray
    vx0: np.ndarray
    ts: np.ndarray
    window: tuple
    estimators: tuple
    per_run: dict
    per_step: dict
    kept: KeptRuns | None
    devices: int
    chunk_size: int
    compile_s: float
    run_s: float
    wall_s: float

    @property
    def runs(self) -> int:
        """The number of runs B."""
        return int(self.offsets.shape[0])

    @property
    def names(self) -> tuple[str, ...]:
        """The estimators' names, in the order they ran."""
        return tuple(est.name for est in self.estimators)

    def summary(self, probability: float = 0.95) -> dict:
        """{estimator: {"rmse_mean", "rmse_p95", "rmse_std": {q: ...}, "diverged",
        "nonfinite", "anees", "anis", "nees_bounds", "nis_bounds", "consistency", ...}}.

        RMSE statistics are over the runs that did not diverge (`stats_over_runs`);
        "anees"/"anis" are the per-sample ANEES/ANIS averaged over the window, and the
        bounds are `chi2_bounds` for that number of runs. "consistency" is {q: {"cover3",
        "msz"}}: 3-sigma coverage and mean (error / std)^2 of each reported quantity (and
        "lam") over the window and the good runs, `consistency.coverage_table` ({} without a
        std, None when every run diverged). The lambda entries are there for estimators with
        lambda.
        """
        in_window = (self.ts >= self.window[0]) & (self.ts <= self.window[1])
        out = {}
        for est in self.estimators:
            run, step = self.per_run[est.name], self.per_step[est.name]
            entry = _rmse_entries(est, run)
            entry["diverged"] = int(run.diverged.sum())
            entry["nonfinite"] = int(run.nonfinite.sum())
            entry["runs_ok"] = n_ok = int(step.runs_ok)
            dofs = (("nees", len(est.nees_states)), ("nis", est.nis_dof))
            for stat, dof in dofs:
                if est.nees_states and dof > 0 and n_ok > 0:
                    per_sample = getattr(step, "a" + stat)[in_window]
                    bounds = consistency.chi2_bounds(n_ok, dof, probability)
                    entry["a" + stat] = float(np.mean(per_sample))
                    entry[stat + "_bounds"] = list(bounds)
                    entry[stat + "_dof"] = dof
                    entry["a" + stat + "_fraction_inside"] = consistency.fraction_inside(
                        per_sample, bounds
                    )
                else:
                    entry["a" + stat], entry[stat + "_bounds"] = None, None
            entry["consistency"] = _consistency_entry(est, run)
            if est.has_lambda:
                entry.update(_lambda_entries(run))
            out[est.name] = entry
        return out


def _rmse_entries(est, run: RunMetrics) -> dict:
    """RMSE statistics and convergence per reported quantity, over the good runs."""
    ok = ~run.diverged
    entry = {"rmse_mean": {}, "rmse_p95": {}, "rmse_std": {}, "converge_time_median": {},
             "converged_fraction": {}}  # fmt: skip
    for q in est.reported:
        j = ESTIMATE_NAMES.index(q)
        stats = stats_over_runs(run.rmse[:, j], ok)
        entry["rmse_mean"][q] = stats["mean"]
        entry["rmse_p95"][q] = stats["p95"]
        entry["rmse_std"][q] = stats["std"]
        tc = run.converge_time[ok, j]
        done = np.isfinite(tc)
        entry["converge_time_median"][q] = float(np.median(tc[done])) if done.any() else None
        entry["converged_fraction"][q] = float(done.mean()) if tc.size else None
    return entry


def _consistency_entry(est, run: RunMetrics) -> dict | None:
    """{q: {"cover3", "msz"}} over the window and the runs that did not diverge (None when
    all diverged); a quantity without a std (NaN everywhere) is absent."""
    ok = ~np.asarray(run.diverged, bool)
    if not ok.any():
        return None
    names = (*est.reported, *(("lam",) if est.has_lambda else ()))
    keep = [consistency.COVERAGE_NAMES.index(q) for q in names]
    return consistency.coverage_table(
        names, run.covered[:, keep], run.z2_sum[:, keep], run.counted[:, keep], ok
    )


def _lambda_entries(run: RunMetrics) -> dict:
    ok = ~run.diverged
    lam_ok, rec = run.lam_rmse[ok], run.lam_recovery_time[ok]
    recovered = np.isfinite(rec)
    return {
        "lam_rmse_mean": float(np.mean(lam_ok)) if lam_ok.size else None,
        "lam_recovery_time_median": float(np.nanmedian(rec)) if recovered.any() else None,
        "lam_recovered_fraction": float(recovered.mean()) if rec.size else None,
    }
