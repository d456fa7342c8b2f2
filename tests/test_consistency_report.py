"""Consistency reported where the errors are (issue 15): coverage / mean z^2 in summary.json,
summary.md and metrics.json, computed from the runs; its bad inputs; NaN std of the LS
filter's unobservable vx, vy; the `ls_tuned` estimator.

Small sizes: 100 Hz records of 1.5 s (the window [0.5, 3] s then holds 1 s of samples), the
LS filters and the kinematic estimator plus the 4-state ND with static load transfer (which
has lambda), 2 seeds; the Monte-Carlo batch is 4 runs in one chunk, all kept.
"""

import jax
import numpy as np
import pytest

import vke_jax as vk
from vke_jax.estimators import truth_of
from vke_jax.evaluation import consistency
from vke_jax.evaluation.metrics import window_mask
from vke_jax.workflows.montecarlo import monte_carlo
from vke_jax.workflows.report import consistency_table, summary_dict, summary_markdown
from vke_jax.workflows.reproduction import consistency_summary, reproduce

RATE, DURATION = 100.0, 1.5
# The reproduction at the thesis' 1 kHz, the rate the default ND's noise is tuned at (at
# 100 Hz its vx is under-covered on some seeds: docs/model.md, "Honest uncertainty").
REP_RATE = 1000.0
ESTIMATORS = ("kinematic", "ls_tuned", "nd_static", "nd")
FORCES = ("Fxf", "Fyf", "Fxr", "Fyr")


@pytest.fixture(scope="module")
def rep():
    return reproduce(estimators=ESTIMATORS, seeds=2, offsets=(0.1, 0.5), rate=REP_RATE,
                     duration=DURATION)  # fmt: skip


@pytest.fixture(scope="module")
def mc():
    return monte_carlo(np.linspace(0.1, 0.9, 4), estimators=("ls_tuned", "kinematic"),
                       chunk_size=4, keep=4, rate=RATE, duration=DURATION,
                       progress=False)  # fmt: skip


def _by_hand(err, std, mask):
    """cover3 and msz straight from the definition (NumPy, no package code)."""
    e, s = err[..., mask], std[..., mask]
    return float(np.mean(np.abs(e) <= 3 * s)), float(np.mean((e / s) ** 2))


def test_coverage_stats_exact_and_errors():
    err = np.array([[0.5, 4.0, np.nan], [1.0, -1.0, 2.0]])
    std = np.array([[1.0, 1.0, 1.0], [1.0, 1.0, np.nan]])
    stats = consistency.coverage_stats(err, std, np.array([True, True, True]))
    assert stats == {"cover3": 0.75, "msz": pytest.approx((0.25 + 16 + 1 + 1) / 4)}
    with pytest.raises(ValueError, match="mask holds no sample"):
        consistency.coverage_stats(err, std, np.zeros(3, bool))
    with pytest.raises(ValueError, match="no sample with a finite error and std"):
        consistency.coverage_stats(err, np.full_like(std, np.nan), np.ones(3, bool))
    ones = np.ones((2, 2))
    with pytest.raises(ValueError, match="over 2 runs that all diverged"):
        consistency.coverage_table(("vx", "vy"), ones, ones, ones, np.zeros(2, bool))
    # A quantity with no counted sample (NaN std everywhere) is absent, not NaN.
    table = consistency.coverage_table(("vx", "vy"), ones, ones, np.array([[0.0, 2.0]] * 2),
                                       np.array([True, False]))  # fmt: skip
    assert table == {"vy": {"cover3": 0.5, "msz": 0.5}}
    with pytest.raises(ValueError, match=r"the window \[5, 6\] s holds no sample"):
        consistency.check_window_samples(np.linspace(0, 3, 4), (5.0, 6.0))


def test_reproduce_consistency_is_computed_from_the_runs(rep):
    rows = consistency_summary(rep)
    assert [(r["estimator"], r["e"]) for r in rows] == [
        (name, e) for name in ESTIMATORS for e in (0.1, 0.5)
    ]
    by = {(r["estimator"], r["e"]): r for r in rows}
    for e in (0.1, 0.5):
        assert by[("kinematic", e)]["quantities"] == {}  # no covariance
        # LS: vx, vy unobservable (NaN std) are absent; lambda is not an LS state.
        assert set(by[("ls_tuned", e)]["quantities"]) == {"r", *FORCES}
        assert set(by[("nd_static", e)]["quantities"]) == set(consistency.COVERAGE_NAMES)
    # One number recomputed by hand from the returned arrays (seeds that did not diverge).
    mask = np.asarray(window_mask(rep.traj.ts, vk.WINDOW))
    truth = np.asarray(truth_of(rep.traj))
    runs = rep.runs["nd_static"]
    ok = ~np.asarray(runs.diverged[1])
    assert ok.any()
    err = np.asarray(runs.estimate[1])[ok, :, 4] - truth[:, 4]
    cover, msz = _by_hand(err, np.asarray(runs.std[1])[ok, :, 4], mask)
    got = by[("nd_static", 0.5)]["quantities"]["Fyf"]
    assert got["cover3"] == pytest.approx(cover, rel=1e-12)
    assert got["msz"] == pytest.approx(msz, rel=1e-9)
    lam_err = np.asarray(runs.lam[1])[ok] - np.asarray(rep.traj.lam)
    cover, msz = _by_hand(lam_err, np.asarray(runs.lam_std[1])[ok], mask)
    assert by[("nd_static", 0.5)]["quantities"]["lam"]["msz"] == pytest.approx(msz, rel=1e-9)
    # The LS std of vx, vy is NaN (unobservable), the estimate is there.
    ls = rep.runs["ls_tuned"]
    assert np.isnan(np.asarray(ls.std[..., :2])).all()
    assert np.isfinite(np.asarray(ls.estimate[..., :2])).all()


def test_the_default_nd_covers_its_errors(rep):
    # 4 runs (2 seeds x 2 offsets), 1.5 s at 1 kHz: the default ND's +-3 std covers >= 90% of its
    # errors (the earlier default, nd_inputs, covered 23-38% of vx, vy, r), mean z^2 <= 3.
    by = {(r["estimator"], r["e"]): r["quantities"] for r in consistency_summary(rep)}
    for e in (0.1, 0.5):
        for name in ("vx", "vy", "r", "lam", *FORCES):
            q = by[("nd", e)][name]
            assert q["cover3"] >= 0.9 and q["msz"] <= 3.0, (e, name, q)


def test_reproduce_summary_json_and_md(rep):
    summary = summary_dict(rep, rate_hz=REP_RATE, seeds=2)
    assert summary["consistency"] == consistency_summary(rep)
    for row in summary["consistency"]:
        assert {"estimator", "e", "quantities", "diverged", "runs"} <= set(row)
        for stats in row["quantities"].values():
            assert set(stats) == {"cover3", "msz"}
            assert 0 <= stats["cover3"] <= 1 and np.isfinite(stats["msz"]) and stats["msz"] >= 0
    text = summary_markdown(summary, rep.estimators, 1.0)
    assert "## Consistency of the reported standard deviations" in text
    assert "| ls_tuned | 0.5 | - | - |" in text  # vx, vy: no std


def test_all_diverged_rows_say_so():
    row = {"estimator": "x", "e": 0.5, "quantities": {}, "diverged": 2, "runs": 2,
           "note": "all 2 runs diverged"}  # fmt: skip
    assert "| x | 0.5 | all 2 runs diverged |" in "\n".join(consistency_table([row]))


def test_reproduce_window_without_samples_is_an_error(rep):
    with pytest.raises(ValueError, match="holds no sample of the run"):
        consistency_summary(rep, (10.0, 20.0))


def test_montecarlo_window_without_samples_is_an_error_before_work():
    with pytest.raises(ValueError, match="contains no sample"):
        monte_carlo([0.1], estimators=("ls_tuned",), duration=0.3, progress=False)


def test_ls_tuned_is_registered_and_honest(rep):
    est = vk.get_estimator("ls_tuned")
    assert est.unobservable == ("vx", "vy") and "1e6" in est.description
    assert vk.get_estimator("ls").unobservable == ("vx", "vy")
    q = np.diag(np.asarray(est.model.Q))
    assert q[[5, 8, 11, 14]].tolist() == [1e6] * 4 and q[0] == 0.1
    rows = {(r["estimator"], r["e"]): r["quantities"] for r in consistency_summary(rep)}
    # Its forces cover (the thesis Q0's: 11-47%) even on this short, coarse run.
    for e in (0.1, 0.5):
        for f in FORCES:
            assert rows[("ls_tuned", e)][f]["cover3"] >= 0.95, (e, f, rows[("ls_tuned", e)][f])
            assert rows[("ls_tuned", e)][f]["msz"] <= 3.0, (e, f, rows[("ls_tuned", e)][f])
    with pytest.raises(ValueError, match="unobservable names"):
        est.replace(unobservable=("speed",))


def test_montecarlo_metrics_consistency(mc):
    summary = mc.summary()
    entry = summary["ls_tuned"]
    assert {"anees", "anis", "nees_bounds", "consistency"} <= set(entry)
    table = entry["consistency"]
    assert set(table) == {"r", *FORCES}  # vx, vy unobservable: absent
    assert summary["kinematic"]["consistency"] == {}
    # Recomputed from the kept runs (all 4 kept; none diverged).
    run = mc.per_run["ls_tuned"]
    assert not run.diverged.any()
    mask = (mc.ts >= mc.window[0]) & (mc.ts <= mc.window[1])
    kept = mc.kept.runs["ls_tuned"]
    for q in ("r", "Fxr"):
        j = vk.ESTIMATE_NAMES.index(q)
        cover, msz = _by_hand(kept.estimate[..., j] - mc.kept.truth[..., j], kept.std[..., j],
                              mask)  # fmt: skip
        assert table[q]["cover3"] == pytest.approx(cover, rel=1e-12)
        assert table[q]["msz"] == pytest.approx(msz, rel=1e-9)
    assert run.counted.shape == (4, 8) and np.all(run.counted[:, :2] == 0)


def test_montecarlo_coverage_figure(mc):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vke_jax.plots.montecarlo import coverage_figure

    fig = coverage_figure(mc)
    labels = [t.get_text() for t in fig.axes[0].get_xticklabels()]
    assert labels == list(consistency.COVERAGE_NAMES)
    plt.close(fig)


def test_nees_loss_skips_unobservable_quantities():
    from vke_jax.workflows.tuning.losses import make_loss

    with pytest.raises(ValueError, match="no quantity left"):
        make_loss("nees", "ls", quantities=("vx", "vy"))
    assert callable(make_loss("nees", "ls"))


@pytest.fixture(autouse=True, scope="module")
def _x64():
    assert jax.config.jax_enable_x64
