"""`vke_jax.workflows.logs`: log validation (one broken file per rule) and the arrays API."""

import csv

import equinox as eqx
import numpy as np
import pytest

from vke_jax.estimators import LOG_PRIOR_VAR, get_estimator
from vke_jax.io import write_csv
from vke_jax.workflows.logs import (
    MIN_ROWS,
    LogRun,
    estimate,
    estimate_csv,
    output_columns,
    required_columns,
)

COLUMNS = ["t", "delta", "omega_f", "omega_r", "r", "ax", "ay", "Tb"]


def _good(rows=20):
    t = 0.01 * np.arange(rows)
    return {"t": t, "delta": np.full(rows, 0.02), "omega_f": np.full(rows, 75.0),
            "omega_r": np.full(rows, 75.5), "r": np.full(rows, 0.05), "ax": np.full(rows, -1.0),
            "ay": np.full(rows, 1.2), "Tb": np.full(rows, 100.0)}  # fmt: skip


def _write(path, cols, *, replace=None):
    """Write `cols` as CSV; `replace` = {(data row, column): text} puts raw text in cells."""
    names = list(cols)
    rows = [[repr(float(v)) for v in r] for r in np.column_stack([cols[n] for n in names])]
    for (i, name), text in (replace or {}).items():
        rows[i][names.index(name)] = text
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(names)
        writer.writerows(rows)
    return str(path)


def _fails(tmp_path, cols, match, *, replace=None, filter="nd"):
    path = _write(tmp_path / "log.csv", cols, replace=replace)
    with pytest.raises(ValueError, match=match):
        estimate_csv(path, str(tmp_path / "out.csv"), filter=filter)


def test_missing_column_is_named(tmp_path):
    cols = _good()
    del cols["ay"]
    _fails(tmp_path, cols, r"missing column\(s\) \['ay'\]")


def test_ls_needs_the_brake_torque(tmp_path):
    cols = _good()
    del cols["Tb"]
    _fails(tmp_path, cols, r"missing column\(s\) \['Tb'\]", filter="ls")


def test_duplicate_column(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("t,delta,omega_f,omega_r,r,ax,ay,ax\n" + "0,0,75,75,0,0,0,0\n" * 20)
    with pytest.raises(ValueError, match="column 'ax' appears twice"):
        estimate_csv(str(path), str(tmp_path / "out.csv"))


def test_non_numeric_cell_gives_the_line(tmp_path):
    _fails(tmp_path, _good(), r"line 6: column 'ax' holds '1\.2 m/s2', not a number",
           replace={(4, "ax"): "1.2 m/s2"})  # fmt: skip


def test_non_increasing_time_gives_the_line(tmp_path):
    cols = _good()
    cols["t"][7] = cols["t"][6]
    _fails(tmp_path, cols, r"line 9: time t = 0\.06 is not after .* strictly increasing")


def test_empty_time_cell(tmp_path):
    _fails(tmp_path, _good(), "line 4: the time t is empty", replace={(2, "t"): ""})


def test_steer_angle_in_degrees(tmp_path):
    cols = _good()
    cols["delta"][3] = 2.9
    _fails(tmp_path, cols, r"line 5: delta = 2\.9 is beyond .* looks like degrees")


def test_wheel_speed_in_rpm(tmp_path):
    cols = _good()
    cols["omega_r"][:] = 720.0
    _fails(tmp_path, cols, r"line 2: omega_r = 720\.0 rad/s .* looks like rpm")


def test_yaw_rate_in_degrees_per_second(tmp_path):
    cols = _good()
    cols["r"][10] = 12.0
    _fails(tmp_path, cols, r"line 12: yaw rate r = 12\.0 .* looks like deg/s")


def test_too_few_rows(tmp_path):
    _fails(tmp_path, _good(MIN_ROWS - 1), f"has {MIN_ROWS - 1} data rows; .* at least {MIN_ROWS}")


def test_empty_file_and_missing_file(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("")
    with pytest.raises(ValueError, match="is empty"):
        estimate_csv(str(path), str(tmp_path / "out.csv"))
    with pytest.raises(ValueError, match="does not exist"):
        estimate_csv(str(tmp_path / "nope.csv"), str(tmp_path / "out.csv"))


def test_short_row(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("t,delta,omega_f,omega_r,r,ax,ay\n" + "0,0,75,75,0,0,0\n" * 5 + "1,0,75\n")
    with pytest.raises(ValueError, match="line 7 .* has 3 cells"):
        estimate_csv(str(path), str(tmp_path / "out.csv"))


def test_input_missing_in_the_first_row(tmp_path):
    _fails(tmp_path, _good(), r"line 2: the input 'delta' is empty in the first row",
           replace={(0, "delta"): ""})  # fmt: skip


def test_standstill_start(tmp_path):
    cols = _good()
    cols["omega_f"][:] = cols["omega_r"][:] = 0.0
    _fails(tmp_path, cols, "vx0 = 0.0 m/s .* must be > 0")


def test_arrays_api_errors_name_the_row():
    cols = _good()
    cols["t"] = cols["t"].astype(object)
    cols["t"][3] = "x"
    with pytest.raises(ValueError, match="row 3: column 't' holds 'x'"):
        estimate(cols)
    with pytest.raises(ValueError, match="filter must be one of"):
        estimate(_good(), filter="ukf")
    with pytest.raises(ValueError, match="mapping of column name"):
        estimate(np.zeros((20, 7)))


def test_unit_check_can_be_switched_off():
    cols = _good()
    cols["r"][:] = 6.0
    with pytest.raises(ValueError, match="deg/s"):
        estimate(cols, filter="kinematic")
    est = estimate(cols, filter="kinematic", check_units=False)
    assert np.all(np.isfinite(est.column("vx")))


def test_missing_inputs_are_held_and_missing_measurements_kept(tmp_path):
    cols = _good()
    cols["delta"] = 0.01 * np.arange(20)
    cols["omega_f"][5:8] = np.nan
    cols["delta"][9] = np.nan
    cols["r"][4] = np.nan
    est = estimate(cols, filter="kinematic")
    held = dict(cols, omega_f=np.full(20, 75.0), delta=cols["delta"].copy())
    held["delta"][9] = held["delta"][8]
    ref = estimate(dict(held, r=np.where(np.isnan(cols["r"]), 0.05, cols["r"])),
                   filter="kinematic")  # fmt: skip
    np.testing.assert_array_equal(est.column("vx"), ref.column("vx"))
    vy = est.column("vy")
    assert np.isnan(vy[4]) and np.isfinite(np.delete(vy, 4)).all()
    np.testing.assert_array_equal(np.delete(vy, 4), np.delete(ref.column("vy"), 4))
    # The CSV path fills the same way (empty cells).
    path = _write(tmp_path / "log.csv", cols)
    info = estimate_csv(path, str(tmp_path / "out.csv"), filter="kinematic")
    assert isinstance(info, LogRun)
    assert info.rows == 20
    np.testing.assert_array_equal(info.kept, est.table)


def test_estimator_object_name_and_filter_alias():
    kinematic = get_estimator("kinematic")
    by_object = estimate(_good(), estimator=kinematic)
    by_name = estimate(_good(), estimator="kinematic")
    by_alias = estimate(_good(), filter="kinematic")
    np.testing.assert_array_equal(by_object.table, by_name.table)
    np.testing.assert_array_equal(by_alias.table, by_name.table)
    assert by_name.estimator == "kinematic" and by_name.x0 is None
    assert required_columns(kinematic) == ("t", "delta", "omega_f", "omega_r", "r")
    with pytest.raises(ValueError, match=r"filter must be one of \['kinematic', 'ls', 'nd'"):
        required_columns("ukf")


def test_divergence_is_nan_from_the_first_diverged_row_across_chunks(tmp_path):
    # Absurd lateral accelerations from row 30 on: the ND filter's state leaves its physical
    # range at the first such update (row 30), in the second of three 25-row chunks (the
    # last one padded); the rows from there are NaN.
    cols = _good(60)
    cols["ay"][30:] = 1e4
    ref = estimate(cols)
    d = 30
    assert ref.diverged_row == d
    assert np.isnan(ref.table[d:, 1:-1]).all() and np.isfinite(ref.table[:d]).all()
    assert (ref.column("fit_ok")[d:] == 0).all()  # diverged rows do not fit
    assert ref.diverged_time == cols["t"][d] and "after a step of dt" in ref.diverged_reason
    np.testing.assert_array_equal(ref.table[:, 0], cols["t"])
    path = _write(tmp_path / "log.csv", cols)
    out = tmp_path / "out.csv"
    info = estimate_csv(path, str(out), chunk_size=25)
    assert info.diverged_row == d and info.rows == 60
    np.testing.assert_array_equal(info.kept, ref.table)
    lines = out.read_text().splitlines()
    assert lines[0].split(",") == list(output_columns("nd"))
    assert lines[d + 1].split(",")[1:] == [""] * 16 + ["0.0"] and "" not in lines[d].split(",")


def test_columns_and_initial_state():
    assert required_columns("nd") == ("t", "delta", "omega_f", "omega_r", "r", "ax", "ay")
    assert required_columns("ls")[-1] == "ay" and "Tb" in required_columns("ls")
    assert output_columns("nd")[-3:] == ("lam", "lam_std", "fit_ok")
    assert len(output_columns("ls")) == 16 and output_columns("ls")[-1] == "fit_ok"
    nd = eqx.tree_at(lambda e: e.model.vehicle.Rw, get_estimator("nd"), 0.3)
    x0, P0 = nd.log_prior({"omega_f": 70.0, "omega_r": 80.0, "r": 0.1})
    # nd: the wheel speeds are states (7, 8), started at the first row's; the wheel torques
    # (10, 11) at 0 with their own prior variance.
    np.testing.assert_allclose(x0, [22.5, 0, 0.1, 0, 0, 0, 0, 70.0, 80.0, 1.0, 0.0, 0.0])
    assert P0.shape == (12, 12) and P0[0, 0] == 1.0 and P0[7, 7] == 1.0
    assert P0[10, 10] == P0[11, 11] == LOG_PRIOR_VAR["torque"]
    inputs = eqx.tree_at(lambda e: e.model.vehicle.Rw, get_estimator("nd_inputs"), 0.3)
    x0, P0 = inputs.log_prior({"omega_f": 70.0, "omega_r": 80.0, "r": 0.1})
    np.testing.assert_allclose(x0, [22.5, 0, 0.1, 0, 0, 0, 0, 1.0])
    assert P0.shape == (8, 8) and P0[0, 0] == 1.0
    ls = get_estimator("ls")
    x0, P0 = ls.log_prior({"omega_f": 70.0, "omega_r": 80.0, "r": 0.1}, vx0=20.0)
    assert x0.shape == (17,) and x0[0] == 20.0 and x0[3] == 70.0


def test_write_csv_roundtrip_of_empty_cells(tmp_path):
    # The log writer the tests use leaves NaN cells empty, which the reader takes as missing.
    cols = _good()
    cols["ax"][2] = np.nan
    write_csv(str(tmp_path / "log.csv"), COLUMNS, np.column_stack([cols[c] for c in COLUMNS]))
    assert ",," in (tmp_path / "log.csv").read_text().splitlines()[3]
