"""`vke estimate` on a raw CAN log (.asc written by python-can) decoded with a DBC."""

import json

import numpy as np
import pytest

pytest.importorskip("cantools")
pytest.importorskip("can")
pytest.importorskip("pint")

from conftest import resampled_columns, write_can  # noqa: E402
from helpers import read_csv_table  # noqa: E402

from vke_jax.estimators import get_estimator  # noqa: E402

KINEMATIC_INPUTS = get_estimator("kinematic").input_names

from vke_jax.cli import main  # noqa: E402
from vke_jax.workflows.logs import estimate  # noqa: E402


def test_kinematic_on_can_equals_the_resampled_si_columns(can_log, record):
    out = str(can_log["dir"] / "kin.csv")
    assert main(["estimate", "--log", can_log["asc"], "--dbc", can_log["dbc"], "--channels",
                 can_log["map"], "--filter", "kinematic", "--out", out]) == 0  # fmt: skip
    header, table = read_csv_table(out)
    assert table.shape[0] == 201  # the 100 Hz grid of 2 s (the fastest frames)
    ref = estimate(resampled_columns(record, KINEMATIC_INPUTS, grid_every=2), estimator="kinematic")
    # ASC stores times to 1 us and the DBC scales values to 1e-6 deg, deg/s, km/h: the
    # estimates (eq 43, memoryless) agree to that quantisation.
    np.testing.assert_allclose(table[:, 0], ref.table[:, 0], rtol=0, atol=1e-9)
    for name in ("vx", "vy"):
        j = header.index(name)
        np.testing.assert_allclose(table[:, j], ref.table[:, j], rtol=0, atol=1e-5)
    rec = json.load(open(out.replace(".csv", ".json")))
    assert rec["format"] == "CAN log (.asc)" and rec["dbc"] == [can_log["dbc"]]


@pytest.mark.parametrize("suffix", [".blf", ".log", ".mf4"])
def test_other_can_formats_read_the_same_frames(suffix, can_log, record, tmp_path):
    other = write_can(tmp_path, record, suffix)
    outs = [str(tmp_path / "a.csv"), str(tmp_path / "b.csv")]
    for log, out in zip((can_log["asc"], other["asc"]), outs, strict=True):
        assert main(["estimate", "--log", log, "--dbc", can_log["dbc"], "--channels",
                     can_log["map"], "--filter", "kinematic", "--out", out]) == 0  # fmt: skip
    (_, a), (_, b) = read_csv_table(outs[0]), read_csv_table(outs[1])
    # .asc keeps times to 1 us and python-can's MDF4 bus logging in float32 (0.01 s reads
    # back as 0.00999999, 1.9 us off at 2 s): the grids agree to 2 us. Through the wheel
    # speeds interpolated at those times (about 0.6 rad/s per 50 Hz frame) that is up to
    # 6.5e-5 m/s in vx (measured, .mf4); .blf and .log agree with .asc to 1e-9.
    np.testing.assert_allclose(b[:, 0] - b[0, 0], a[:, 0] - a[0, 0], rtol=0, atol=2e-6)
    atol = 2e-4 if suffix == ".mf4" else 1e-9
    np.testing.assert_allclose(b[:, 1:3], a[:, 1:3], rtol=0, atol=atol)


def test_list_channels_of_a_can_log(can_log, capsys):
    assert main(["estimate", "--list-channels", can_log["asc"], "--dbc", can_log["dbc"]]) == 0
    lines = {ln.split()[0]: ln.split() for ln in capsys.readouterr().out.splitlines()[2:]}
    assert lines["Chassis.YawRate"][1:] == ["deg/s", "100", "201"]
    assert lines["WheelsRear.Left"][1:] == ["km/h", "50", "101"]
    assert "Unused.Nothing" not in lines  # no frame carries it


def _fails(args, capsys, *needles, out=None):
    assert main(["estimate", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vke estimate: error: ") and "Traceback" not in err
    for needle in needles:
        assert needle in err, (needle, err)
    if out is not None:
        assert not out.exists()
    return err


def test_can_bad_inputs(can_log, tmp_path, capsys):
    out = tmp_path / "out.csv"
    base = ["--log", can_log["asc"], "--dbc", can_log["dbc"], "--filter", "kinematic",
            "--out", str(out)]  # fmt: skip
    # a DBC signal that no frame carries
    cmap = tmp_path / "nothing.toml"
    cmap.write_text(can_log["dir"].joinpath("map.toml").read_text().replace(
        '"Chassis.YawRate"', '"Unused.Nothing"\nunit = "rad/s"'))  # fmt: skip
    _fails([*base, "--channels", str(cmap)], capsys, "DBC signal 'Unused.Nothing'",
           "frame 0x300", "carried by no frame", out=out)  # fmt: skip
    # a plain signal name two messages share
    cmap = tmp_path / "ambiguous.toml"
    cmap.write_text(can_log["dir"].joinpath("map.toml").read_text().replace(
        '["WheelsFront.Left", "WheelsFront.Right"]', '"Left"'))  # fmt: skip
    _fails([*base, "--channels", str(cmap)], capsys, "DBC signal 'Left' is in several",
           "'WheelsFront.Left'", out=out)  # fmt: skip
    # a signal no DBC has, with the closest names
    cmap = tmp_path / "typo.toml"
    cmap.write_text(can_log["dir"].joinpath("map.toml").read_text().replace(
        '"SteeringWheelAngle"', '"SteeringWheelAngel"'))  # fmt: skip
    _fails([*base, "--channels", str(cmap)], capsys, "channel 'SteeringWheelAngel' is not in",
           "'Chassis.SteeringWheelAngle'", out=out)  # fmt: skip
    # a raw CAN log without --dbc, a DBC that is not one, a frame id in two DBC files
    _fails(["--log", can_log["asc"], "--channels", can_log["map"], "--out", str(out)], capsys,
           "holds raw CAN frames: give --dbc", out=out)  # fmt: skip
    bad = tmp_path / "bad.dbc"
    bad.write_text("this is not a dbc")
    _fails([*base[:2], "--dbc", str(bad), *base[4:], "--channels", can_log["map"]], capsys,
           f"DBC file {str(bad)!r}", out=out)  # fmt: skip
    _fails([*base, "--dbc", can_log["dbc"], "--channels", can_log["map"]], capsys,
           "frame id 0x100 is defined in", out=out)  # fmt: skip
