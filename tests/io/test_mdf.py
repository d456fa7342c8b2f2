"""`vke estimate` on an MDF4 log: channels at three rates, non-SI units, a channel map.

Two comparisons with SI CSV logs of the same record:
- "nd" on the MDF equals "nd" on the CSV that holds the MDF's information (`resampled_csv`:
  the estimator's inputs interpolated from their stored rates, the measurements only at
  their own samples) to float64 round-off: reading, units, factors, means and the grid are
  exact, and the only approximation is the documented interpolation of the inputs;
- an ND estimator with wheel-speed inputs on the MDF agrees with it on the full-rate CSV
  (`si_csv`: the true inputs at 200 Hz) to the accuracy of that interpolation. Steering is
  constant, then steps to 0 at 1.8 s (interpolated across one 100 Hz interval), and the
  wheel speeds, at 50 Hz, spin down at the brake's onset; the tolerance is stated in the test
  after the start transient (t >= 0.5 s, the thesis' window).
"""

import json
import os

import numpy as np
import pytest

pytest.importorskip("asammdf")
pytest.importorskip("pint")

from conftest import RATE, resampled_columns  # noqa: E402
from helpers import read_csv_table  # noqa: E402

from vke_jax.estimators import estimator_names, get_estimator  # noqa: E402

KINEMATIC_INPUTS = get_estimator("kinematic").input_names

from vke_jax.cli import main  # noqa: E402
from vke_jax.workflows.logs import output_columns  # noqa: E402


@pytest.fixture(scope="module")
def nd_runs(mdf_log, resampled_csv):
    out = {k: str(mdf_log["dir"] / f"nd_{k}.csv") for k in ("mdf", "resampled")}
    rc = (
        main(["estimate", "--log", mdf_log["path"], "--channels", mdf_log["map"], "--out",
              out["mdf"], "--plot"]),
        main(["estimate", "--log", resampled_csv, "--out", out["resampled"]]),
    )  # fmt: skip
    return {"rc": rc, "out": out, **{k: read_csv_table(p) for k, p in out.items()}}


def test_nd_on_mdf_equals_the_resampled_si_csv(nd_runs, record):
    assert nd_runs["rc"] == (0, 0)
    (h1, a), (h2, b) = nd_runs["mdf"], nd_runs["resampled"]
    assert h1 == h2 == list(output_columns("nd"))
    assert a.shape == b.shape == (401, len(h1))
    assert np.all(np.isfinite(a))
    # Unit conversions (deg -> rad, km/h -> rad/s, ...) round at 1e-16 relative; the filter's
    # 1e6 prior amplifies that at the first samples, hence rtol 1e-8 rather than 1e-12.
    np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-8)
    window = a[:, 0] >= 0.5  # and near the truth
    for q in ("vx", "vy"):
        err = a[window, h1.index(q)] - record[q][window]
        assert np.sqrt(np.mean(err**2)) < 0.1, q


def _input_nd():
    """A registered ND estimator whose wheel speeds are inputs (interpolated by the grid)."""
    for name in ("nd_inputs", "nd_static", "nd"):
        if name in estimator_names() and "omega_f" in get_estimator(name).input_names:
            return name
    pytest.skip("no ND estimator with wheel-speed inputs is registered")


def test_input_interpolation_is_within_its_accuracy_of_the_full_rate_csv(mdf_log, si_csv):
    name = _input_nd()
    outs = [str(mdf_log["dir"] / f"{name}_{k}.csv") for k in ("mdf", "si")]
    assert main(["estimate", "--log", mdf_log["path"], "--channels", mdf_log["map"],
                 "--filter", name, "--out", outs[0]]) == 0  # fmt: skip
    assert main(["estimate", "--log", si_csv, "--filter", name, "--out", outs[1]]) == 0
    (h, a), (_, b) = read_csv_table(outs[0]), read_csv_table(outs[1])
    window = a[:, 0] >= 0.5
    # Measured (nd_inputs, t >= 0.5 s): vx 0.0029, vy 0.0011 m/s, r 1.4e-4 rad/s, forces
    # <= 154 N, lam 0.0043, each under 0.6 of the filter's own sigma except Fyf (50 N, whose
    # sigma is small); the bounds leave about 3x margin. Earlier, at the brake's onset, the
    # 50 Hz wheel speeds change fastest and the 1e6 prior amplifies the difference.
    bounds = {"vx": 0.01, "vy": 0.005, "r": 5e-4, "Fxf": 500.0, "Fyf": 500.0, "Fxr": 500.0,
              "Fyr": 500.0, "lam": 0.015}  # fmt: skip
    for q, bound in bounds.items():
        if q in h:
            j = h.index(q)
            assert np.max(np.abs(a[window, j] - b[window, j])) < bound, q


def test_record_says_what_was_used(nd_runs, mdf_log):
    rec = json.load(open(nd_runs["out"]["mdf"].replace(".csv", ".json")))
    assert rec["estimator"] == "nd" and rec["format"] == "MDF 4.10"
    assert rec["rate_hz"] == RATE and rec["rows"] == 401 and rec["gaps"] == []
    assert rec["signals"]["delta"] == {"channel": ["SteeringWheelAngle"], "unit": "deg",
                                       "factor": 0.0625}  # fmt: skip
    assert rec["vehicle"]["Rw"] == 0.33 and rec["tire"]["c2"] == 26.0
    assert rec["vehicle_file"] is None


def test_plots_are_written(nd_runs):
    root = os.path.splitext(nd_runs["out"]["mdf"])[0]
    for png in (root + ".png", root + "_signals.png"):
        assert open(png, "rb").read(4) == b"\x89PNG"


def test_list_channels(mdf_log, capsys):
    assert main(["estimate", "--list-channels", mdf_log["path"]]) == 0
    out = capsys.readouterr().out
    lines = {line.split()[0]: line.split() for line in out.splitlines()[2:]}
    assert "9 channels" in out.splitlines()[0]
    assert lines["YawRate"][1:] == ["deg/s", "200", "401"]
    assert lines["SteeringWheelAngle"][1:] == ["deg", "100", "201"]
    assert lines["WheelSpeedRL"][1:] == ["rpm", "50", "101"]
    assert "time" not in lines  # the master channels are not listed


def test_kinematic_outputs_in_three_formats(mdf_log, record):
    outs = [str(mdf_log["dir"] / f"kin{s}") for s in (".csv", ".parquet", ".mf4")]
    for out in outs:
        assert main(["estimate", "--log", mdf_log["path"], "--channels", mdf_log["map"],
                     "--filter", "kinematic", "--out", out]) == 0  # fmt: skip
    header, table = read_csv_table(outs[0])
    from vke_jax.io.readers import open_log

    for out in outs[1:]:
        log = open_log(out)
        cols = log.channels(header[1:])
        assert cols["vx"].unit == "m/s" and cols["Fxf_std"].unit == "N"
        np.testing.assert_array_equal(cols["vx"].t, table[:, 0])
        for j, name in enumerate(header[1:], start=1):
            np.testing.assert_array_equal(cols[name].values, table[:, j])
    # the kinematic estimate (eq 43) of the resampled columns, computed in memory
    from vke_jax.workflows.logs import estimate

    ref = estimate(resampled_columns(record, KINEMATIC_INPUTS), estimator="kinematic")
    np.testing.assert_allclose(table, ref.table, rtol=1e-12, atol=1e-12)


def test_rate_option_makes_a_coarser_grid(mdf_log, record):
    out = str(mdf_log["dir"] / "kin100.csv")
    assert main(["estimate", "--log", mdf_log["path"], "--channels", mdf_log["map"],
                 "--filter", "kinematic", "--rate", "100", "--out", out]) == 0  # fmt: skip
    _, table = read_csv_table(out)
    assert table.shape[0] == 201
    from vke_jax.workflows.logs import estimate

    ref = estimate(resampled_columns(record, KINEMATIC_INPUTS, grid_every=2), estimator="kinematic")
    np.testing.assert_allclose(table, ref.table, rtol=1e-12, atol=1e-12)


def test_smoothing_an_mdf_log_equals_smoothing_the_resampled_si_csv(
    mdf_log, resampled_csv, nd_runs
):
    outs = [str(mdf_log["dir"] / f"nd_rts_{k}.csv") for k in ("mdf", "resampled")]
    assert main(["estimate", "--log", mdf_log["path"], "--channels", mdf_log["map"],
                 "--smooth", "--keep-filtered", "--out", outs[0]]) == 0  # fmt: skip
    assert main(["estimate", "--log", resampled_csv, "--smooth", "--keep-filtered",
                 "--out", outs[1]]) == 0  # fmt: skip
    (h1, a), (h2, b) = read_csv_table(outs[0]), read_csv_table(outs[1])
    assert h1 == h2 == list(output_columns("nd", keep_filtered=True))
    np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-8)
    # the _filt columns are the filter's run on the same file, the others differ from it
    filt = nd_runs["mdf"][1]
    for j, name in enumerate(nd_runs["mdf"][0][1:-1], start=1):
        np.testing.assert_allclose(a[:, h1.index(name + "_filt")], filt[:, j], rtol=1e-8,
                                   atol=1e-8, err_msg=name)  # fmt: skip
    assert np.max(np.abs(a[:, h1.index("vy")] - filt[:, h1.index("vy")])) > 1e-4
    rec = json.load(open(outs[0].replace(".csv", ".json")))
    assert rec["smoothed"] is True
