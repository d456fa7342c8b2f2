"""`--vehicle` on `vke simulate`, `vke montecarlo` and `vke reproduce`."""

import csv
import json
import pathlib

import numpy as np

from vke_jax.cli import main


def test_simulate_with_a_vehicle_file(tmp_path, record):
    car = tmp_path / "car.toml"
    car.write_text("m = 1600.0\nmb = 1470.0\nIz = 2000.0\n[tire]\nc1 = 0.8\n")
    out = tmp_path / "sim.csv"
    # rate and duration of the `record` fixture: the same compiled simulation
    assert main(["simulate", "--out", str(out), "--rate", "200", "--duration", "2",
                 "--vehicle", str(car)]) == 0  # fmt: skip
    rows = list(csv.reader(open(out)))
    vx = np.array([float(r[rows[0].index("vx")]) for r in rows[1:]])
    assert vx.shape == record["vx"].shape
    assert np.max(np.abs(vx - record["vx"])) > 0.05  # another car, another tire: it differs
    rec = json.load(open(tmp_path / "sim.json"))
    assert rec["file"] == str(car) and rec["vehicle"]["m"] == 1600.0
    assert rec["tire"]["c1"] == 0.8 and rec["vehicle"]["Rw"] == 0.33


def test_bad_vehicle_files_stop_before_any_work(tmp_path, capsys):
    car = tmp_path / "car.toml"
    car.write_text("Rw = 0\n")
    out = tmp_path / "sim.csv"
    assert main(["simulate", "--out", str(out), "--vehicle", str(car)]) == 2
    assert "VehicleParams.Rw must be > 0, got 0.0" in capsys.readouterr().err
    assert not out.exists()
    assert main(["montecarlo", "--runs", "2", "--out", str(tmp_path / "mc"), "--vehicle",
                 str(car)]) == 2  # fmt: skip
    assert "VehicleParams.Rw must be > 0" in capsys.readouterr().err
    assert not (tmp_path / "mc" / "metrics.json").exists()
    car.write_text("[tire]\nc1 = 1.1\n")
    tir = pathlib.Path(__file__).parent.parent / "data" / "mf61_all_coefficients.tir"
    if tir.exists():  # a Magic Formula tyre file of the --tire option's tests
        assert main(["simulate", "--out", str(out), "--vehicle", str(car), "--tire",
                     str(tir)]) == 2  # fmt: skip
        assert "give the tire once: --tire or the [tire] table" in capsys.readouterr().err
        assert not out.exists()


def test_montecarlo_records_the_vehicle(tmp_path):
    car = tmp_path / "car.toml"
    car.write_text("m = 1400.0\nRw = 0.31\n[tire]\nc1 = 1.1\n")
    out = tmp_path / "mc"
    assert main(["montecarlo", "--runs", "2", "--rate", "100", "--duration", "0.5",
                 "--estimators", "kinematic", "--no-figures", "--no-progress", "--out",
                 str(out), "--vehicle", str(car)]) == 0  # fmt: skip
    metrics = json.load(open(out / "metrics.json"))
    assert metrics["vehicle"]["file"] == str(car)
    assert metrics["vehicle"]["vehicle"]["m"] == 1400.0 and metrics["vehicle"]["tire"]["c1"] == 1.1


def test_reproduce_runs_and_records_the_vehicle(tmp_path, capsys):
    car = tmp_path / "car.toml"
    car.write_text("m = 1400.0\nRw = 0.31\n")
    out = tmp_path / "rep"
    assert main(["reproduce", "--estimators", "kinematic", "--seeds", "1", "--offsets", "0.5",
                 "--rate", "100", "--no-figures", "--out", str(out), "--vehicle",
                 str(car)]) == 0  # fmt: skip
    summary = json.load(open(out / "summary.json"))
    assert summary["vehicle"]["file"] == str(car)
    assert summary["vehicle"]["vehicle"]["m"] == 1400.0
    assert "the car of" in capsys.readouterr().out
