"""runs.csv of a Monte-Carlo batch: one row per run and estimator."""

from .._constants import ESTIMATE_NAMES
from .files import atomic_open
from .tables import format_cell, write_rows

RUNS_COLUMNS = ("run", "e", "seed", "vx0", "estimator", *[f"rmse_{q}" for q in ESTIMATE_NAMES],
                "nees_mean", "nis_mean", "lam_rmse", "lam_recovery_time", "diverged_time",
                "nonfinite", "diverged")  # fmt: skip


def write_runs_csv(path: str, result) -> None:
    """Write `RUNS_COLUMNS`, one row per run and estimator (estimators in their run order).

    Floats keep full float64 precision; NaN (not defined: a quantity the estimator does not
    report, no divergence, no lambda) is an empty cell; the flags are 0/1.

    Args:
        path: the CSV file. result: a `MonteCarloResult`.
    """

    def row(i, name, run):
        return [i, format_cell(result.offsets[i]), int(result.seeds[i]),
                format_cell(result.vx0[i]), name, *[format_cell(v) for v in run.rmse[i]],
                *[format_cell(getattr(run, k)[i]) for k in ("nees_mean", "nis_mean", "lam_rmse",
                                                            "lam_recovery_time", "diverged_time")],
                int(run.nonfinite[i]), int(run.diverged[i])]  # fmt: skip

    rows = [row(i, name, result.per_run[name]) for name in result.names
            for i in range(result.runs)]  # fmt: skip
    with atomic_open(path, newline="") as handle:
        write_rows(handle, [RUNS_COLUMNS, *rows])
