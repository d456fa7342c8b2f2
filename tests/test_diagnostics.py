"""Model-fit diagnostics: wrong units or signs that pass the range checks are flagged from
the innovations, with a likely cause; a correct log is not."""

import re

import jax
import numpy as np
import pytest

from vke_jax import BurckhardtParams, ThesisManeuver, VehicleParams, sample_sensors, simulate
from vke_jax.evaluation.diagnostics import (
    FIT_MARGIN,
    FitMonitor,
    chi2_quantile,
    default_fit_margin,
)
from vke_jax.filters.models.linear_stochastic import LinearStochasticModel
from vke_jax.io import write_csv
from vke_jax.workflows.logs import estimate, estimate_csv, output_columns

RATE = 100.0
DURATION = 2.0
# The default ND filter (wheel speeds as states); the thresholds were calibrated on
# `nd_inputs` and hold for it (benchmarks/fit_false_alarms.py --estimator nd).
ND = "nd"


@pytest.fixture(scope="module")
def record():
    traj = simulate(VehicleParams(), BurckhardtParams(), ThesisManeuver(), rate=RATE,
                    duration=DURATION)  # fmt: skip
    z = np.asarray(sample_sensors(traj, key=jax.random.key(3)))
    return {"t": np.asarray(traj.ts), "delta": np.asarray(traj.inputs[:, 0]),
            "Tb": np.asarray(traj.inputs[:, 1]), "r": z[:, 0], "omega_f": z[:, 1],
            "omega_r": z[:, 2], "ax": z[:, 3], "ay": z[:, 4]}  # fmt: skip


def _case(record, name):
    c = {k: v.copy() for k, v in record.items()}
    if name == "g":
        c["ax"] /= 9.81
        c["ay"] /= 9.81
    elif name == "m/s":
        c["omega_f"] *= VehicleParams().Rw
        c["omega_r"] *= VehicleParams().Rw
    elif name == "negated Tb":
        c["Tb"] = -c["Tb"]
    elif name == "zero wheel speeds":
        c["omega_f"][1:30] = 0.0
        c["omega_r"][1:30] = 0.0
    elif name == "squeezed":
        c["t"] = c["t"] * (1e-3 / c["t"][-1])
    return c


@pytest.fixture(scope="module")
def correct(record):
    return {f: estimate(record, estimator=f) for f in (ND, "ls")}


def test_a_correct_log_gives_no_warning(correct):
    for f, est in correct.items():
        assert est.fit.ok, (f, est.fit.message)
        assert est.fit.message == "" and est.fit.causes == ()
        assert est.columns == output_columns(f) and est.columns[-1] == "fit_ok"
        np.testing.assert_array_equal(est.column("fit_ok"), 1.0)


@pytest.mark.parametrize(
    ("name", "estimator", "cause"),
    [
        ("g", ND, r"ax and ay look \d+\.\dx too small .*given in g\? Multiply them by 9\.81"),
        ("m/s", ND, r"wheel speeds look .*given in m/s\? Divide omega_f, omega_r by the wheel"),
        ("zero wheel speeds", ND, r"omega_f and omega_r are 0 in 29 row\(s\) \(rows 1 to 29\)"),
        ("squeezed", "ls", r"span 0\.001 s .*the times look squeezed"),
        ("negated Tb", "ls", r"Tb is negative in \d+ of the \d+ braking rows.*Negate Tb"),
    ],
)
def test_wrong_units_and_signs_are_flagged(record, name, estimator, cause):
    est = estimate(_case(record, name), estimator=estimator)
    fit = est.fit
    assert not fit.ok
    # From the innovations: rows marked, a span and the worst signals named.
    assert fit.misfit_rows > 0 and fit.worst, (name, fit)
    assert (est.column("fit_ok") == 0).sum() >= fit.misfit_rows
    a, b = fit.span
    assert est.column("t")[0] <= a <= b <= est.column("t")[-1]
    assert f"the log does not fit the {estimator} design model from t = " in fit.message
    assert f"worst {fit.worst[0][0]} (" in fit.message
    # And the likely cause, computed from the data: it concerns the whole log, so every
    # row is marked.
    assert len(fit.causes) == 1
    assert re.search(cause, fit.causes[0]), fit.causes
    np.testing.assert_array_equal(est.column("fit_ok"), 0.0)


def test_a_squeezed_time_base_is_named_from_the_data_where_the_nd_jump_tests_absorb_it(record):
    # Each squeezed interval (5 us for 10 ms of driving) makes the wheel speeds run away
    # from the prediction; the default ND filter's torque jump test widens the prediction
    # by what each sample shows, so its innovations stay within their bounds. The time base
    # check names the cause, and every row is marked.
    est = estimate(_case(record, "squeezed"), estimator=ND)
    assert not est.fit.ok and est.fit.misfit_rows == 0, est.fit
    assert len(est.fit.causes) == 1 and "the times look squeezed" in est.fit.causes[0]
    np.testing.assert_array_equal(est.column("fit_ok"), 0.0)


def test_a_cause_in_the_data_marks_every_row_where_the_innovations_do_not_see_it(record, tmp_path):
    # The LS force random walks absorb accelerations in g: no innovation exceeds its bound,
    # the data checks name the cause, and fit_ok is 0 on every row, in memory and streamed.
    wrong = _case(record, "g")
    est = estimate(wrong, estimator="ls")
    assert not est.fit.ok and est.fit.misfit_rows == 0 and "given in g?" in est.fit.message
    np.testing.assert_array_equal(est.column("fit_ok"), 0.0)
    path = str(tmp_path / "g.csv")
    write_csv(path, list(wrong), np.column_stack(list(wrong.values())))
    run = estimate_csv(path, str(tmp_path / "out.csv"), estimator="ls", chunk_size=50)
    np.testing.assert_array_equal(run.kept, est.table)


def test_chi2_quantile_matches_scipy():
    stats = pytest.importorskip("scipy.stats")
    for k in (10, 50, 150, 1000):
        np.testing.assert_allclose(chi2_quantile(k), stats.chi2.ppf(0.999, k), rtol=0.01)
    np.testing.assert_allclose(chi2_quantile(3), stats.chi2.ppf(0.999, 3), rtol=0.02)


def test_monitor_windows_across_blocks_equal_one_block():
    rng = np.random.default_rng(1)
    T = 300
    t = np.arange(T) * 0.01
    nu = rng.standard_normal((T, 3))
    nu[150:200, 1] += 40.0  # a burst in one signal
    present = rng.random((T, 3)) > 0.1
    sig = {"omega_f": np.full(T, 70.0), "omega_r": np.full(T, 70.0)}
    whole = FitMonitor(("r", "ax", "ay"), wheel_radius=0.33)
    ok = whole.block(t, sig, nu, present)
    parts = FitMonitor(("r", "ax", "ay"), wheel_radius=0.33)
    ok_parts = np.concatenate(
        [parts.block(t[i : i + 70], {k: v[i : i + 70] for k, v in sig.items()},
                     nu[i : i + 70], present[i : i + 70]) for i in range(0, T, 70)]
    )  # fmt: skip
    np.testing.assert_array_equal(ok, ok_parts)
    assert not ok[150:200].all() and ok[:150].all()
    report = whole.report()
    assert report.worst[0][0] == "ax" and report.span[0] >= t[150]
    assert "no likely cause found" in report.message
    # On a log the user trusts, the other reading: the filter itself lost track there.
    assert "if the log is right, the filter lost track of the state in that span" in report.message


def test_margins_are_named_constants():
    assert default_fit_margin(LinearStochasticModel()) > FIT_MARGIN
    with pytest.raises(ValueError, match=r"window \[s\] and margin must be > 0"):
        FitMonitor(("r",), wheel_radius=0.3, window=0.0)
