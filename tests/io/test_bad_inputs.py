"""Every bad input of issue 17: a clear message naming the channel, signal or file, exit
code 2, and nothing written (the output and its record do not exist afterwards)."""

import sys

import pytest

pytest.importorskip("asammdf")
pytest.importorskip("pint")

from conftest import MAP_TOML, write_mdf  # noqa: E402

from vke_jax.cli import main  # noqa: E402


def _fails(args, capsys, *needles, out=None):
    assert main(["estimate", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vke estimate: error: ") and "Traceback" not in err
    assert err.count("\n") == 1, err  # one line
    for needle in needles:
        assert needle in err, (needle, err)
    if out is not None:
        assert not out.exists() and not out.with_suffix(".json").exists()
    return err


@pytest.fixture
def run(mdf_log, tmp_path, capsys):
    """Run `vke estimate --filter kinematic` on the MDF log with a map edited by `edit`."""
    out = tmp_path / "out.csv"

    def go(*needles, edit=None, log=None, extra=()):
        cmap = tmp_path / "map.toml"
        text = MAP_TOML if edit is None else edit(MAP_TOML)
        cmap.write_text(text)
        args = ["--log", log or mdf_log["path"], "--channels", str(cmap), "--filter",
                "kinematic", "--out", str(out), *extra]  # fmt: skip
        return _fails(args, capsys, *needles, out=out)

    return go


def test_channel_not_in_the_file_names_the_closest(run):
    err = run("channel 'YawRat' is not in MDF 4.10 file", "closest names: ['YawRate']",
              edit=lambda m: m.replace('"YawRate"', '"YawRat"'))  # fmt: skip
    assert "--list-channels" in err


def test_unit_pint_does_not_know(run):
    run("signal 'r' (channel 'YawRate'", "pint does not know the unit 'degx/s'",
        edit=lambda m: m.replace('"deg/s"', '"degx/s"'))  # fmt: skip


def test_unit_of_the_wrong_dimension(run):
    edit = lambda m: m.replace('"standard_gravity"', '"km/h"')  # noqa: E731
    run("signal 'ax' (channel 'LongAccel'", "the unit 'km/h' is [length] / [time]",
        "ax needs an acceleration", edit=edit, extra=["--filter", "nd"])  # fmt: skip


def test_unit_that_contradicts_the_file(run):
    run("signal 'r' (channel 'YawRate'", "the map says unit = 'rad/s' but the file stores "
        "'deg/s'", edit=lambda m: m.replace('"deg/s"', '"rad/s"'))  # fmt: skip


def test_map_missing_a_needed_signal(run):
    edit = lambda m: m.replace('[signals.r]\nchannel = "YawRate"\nunit = "deg/s"\n', "")  # noqa: E731
    run("does not map ['r'], which the 'kinematic' estimator needs", "add [signals.r]",
        edit=edit)  # fmt: skip


def test_map_with_unknown_signal_or_key(run):
    run("[signals.yaw]: unknown signal", edit=lambda m: m.replace("signals.r]", "signals.yaw]"))
    run("[signals.r]: unknown key(s) ['units']",
        edit=lambda m: m.replace('unit = "deg/s"', 'units = "deg/s"'))  # fmt: skip


def test_values_that_still_look_like_another_unit(run, mdf_log, record):
    # The file stores no unit for the yaw rate (values in deg/s) and the map says rad/s.
    path = write_mdf(mdf_log["dir"] / "no_unit.mf4", record, yaw_unit="")
    run("signal 'r' (channel 'YawRate'", "after conversion to SI, r = ", "deg/s?",
        edit=lambda m: m.replace('"deg/s"', '"rad/s"'), log=path)  # fmt: skip


def test_a_channel_without_a_unit_needs_one_in_the_map(run, mdf_log, record):
    path = write_mdf(mdf_log["dir"] / "no_unit2.mf4", record, yaw_unit="")
    run("signal 'r' (channel 'YawRate'", "stores no unit; give unit",
        edit=lambda m: m.replace('unit = "deg/s"\n', ""), log=path)  # fmt: skip


def test_time_base_that_goes_backwards(run, mdf_log, record):
    t = record["t"].copy()
    t[10], t[11] = t[11], t[10]
    rec = dict(record, t=t)
    path = write_mdf(mdf_log["dir"] / "backwards.mf4", rec)
    run("channel 'YawRate'", "the time base goes backwards at sample 11", log=path)


def test_a_file_that_is_not_mdf_can_or_csv(run, tmp_path):
    junk = tmp_path / "drive.mf4"
    junk.write_text("not an MDF file")
    run(f"log file {str(junk)!r} is not a readable MDF file", log=str(junk))
    xlsx = tmp_path / "drive.xlsx"
    xlsx.write_text("x")
    run("is not MDF (.mf4, .mdf, .dat), a CAN log", log=str(xlsx))


def test_mdf_without_a_map(mdf_log, tmp_path, capsys):
    out = tmp_path / "o.csv"
    _fails(["--log", mdf_log["path"], "--out", str(out)], capsys,
           "names its channels its own way: give --channels MAP.toml", out=out)  # fmt: skip


def test_bad_output_suffix_and_rate(run):
    run("the suffix must be one of ['.csv', '.parquet', '.mf4']", extra=["--out", "x.xlsx"])
    run("--rate must be a positive number of Hz", extra=["--rate", "-5"])


def test_bad_vehicle_file(run, tmp_path):
    car = tmp_path / "car.toml"
    car.write_text("mass = 1500.0\n")
    run(f"vehicle file {str(car)!r}: unknown field 'mass'", extra=["--vehicle", str(car)])
    car.write_text("m = -3.0\n")
    run("VehicleParams.m must be > 0, got -3.0", extra=["--vehicle", str(car)])
    car.write_text("[tire]\nc1 = 0.0\n")
    run(", [tire]: BurckhardtParams.c1 must be > 0", extra=["--vehicle", str(car)])


def test_missing_extra_is_one_line(run, monkeypatch):
    monkeypatch.setitem(sys.modules, "asammdf", None)  # import asammdf now raises ImportError
    run("reading MDF files needs the optional package 'asammdf'", 'pip install -e ".[logs]"')


def test_an_existing_output_is_left_as_it_was(mdf_log, tmp_path, capsys):
    out = tmp_path / "old.csv"
    out.write_text("old")
    cmap = tmp_path / "map.toml"
    cmap.write_text(MAP_TOML.replace('"LatAccel"', '"LatAcc"'))
    assert main(["estimate", "--log", mdf_log["path"], "--channels", str(cmap), "--out",
                 str(out)]) == 2  # fmt: skip
    assert "channel 'LatAcc' is not in" in capsys.readouterr().err
    assert out.read_text() == "old" and not out.with_suffix(".json").exists()
