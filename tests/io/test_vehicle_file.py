"""`--vehicle CAR.toml`: fields checked by the classes, the record of what was used."""

import csv
import json

import numpy as np
import pytest

from vke_jax.cli import main
from vke_jax.io.vehicle_file import load_vehicle, parse_vehicle


def test_load_a_vehicle(tmp_path):
    path = tmp_path / "car.toml"
    path.write_text('m = 1520\nRw = 0.315\npitch_model = "textbook"\n[tire]\nc1 = 1.28\n')
    vf = load_vehicle(str(path))
    assert vf.vehicle.m == 1520.0 and vf.vehicle.Rw == 0.315 and vf.vehicle.Lf == 1.0
    assert vf.vehicle.pitch_model == "textbook" and vf.has_tire and vf.tire.c1 == 1.28
    rec = vf.record()
    assert rec["file"] == str(path) and rec["vehicle"]["Iz"] == 1627.0 and rec["tire"]["c2"] == 26
    assert not parse_vehicle({}).has_tire


@pytest.mark.parametrize(
    "data, match",
    [
        ({"Mass": 1.0}, r"unknown field 'Mass'; VehicleParams has \['m', 'mb'"),
        ({"Ksff": 1.0}, r"unknown field 'Ksff' \(did you mean \['Ksf'"),
        ({"m": "heavy"}, "VehicleParams.m must be a number"),
        ({"Kb": 1.5}, "1 - VehicleParams.Kb must be >= 0"),
        ({"pitch_model": "other"}, "pitch_model must be 'thesis' or 'textbook'"),
        ({"tire": 3}, "tire must be a table"),
        ({"tire": {"c4": 1.0}}, r"\[tire\]: unknown field 'c4'"),
    ],
)
def test_bad_vehicles(data, match):
    with pytest.raises(ValueError, match=match):
        parse_vehicle(data)


def test_vehicle_on_a_streamed_csv(tmp_path):
    """The kinematic estimate (eq 43) scales with Rw; the record names the file and Rw."""
    t = 0.01 * np.arange(20)
    log = tmp_path / "log.csv"
    with open(log, "w", newline="") as handle:
        w = csv.writer(handle)
        w.writerow(["t", "delta", "omega_f", "omega_r", "r"])
        w.writerows([[str(float(x)), "0.0", "60.0", "60.0", "0.0"] for x in t])
    car = tmp_path / "car.toml"
    car.write_text("Rw = 0.3\n")
    outs = [str(tmp_path / "a.csv"), str(tmp_path / "b.csv")]
    assert main(["estimate", "--log", str(log), "--filter", "kinematic", "--out", outs[0]]) == 0
    assert main(["estimate", "--log", str(log), "--filter", "kinematic", "--out", outs[1],
                 "--vehicle", str(car)]) == 0  # fmt: skip
    vx = [np.array([float(r[1]) for r in list(csv.reader(open(p)))[1:]]) for p in outs]
    np.testing.assert_allclose(vx[0], 60.0 * 0.33)
    np.testing.assert_allclose(vx[1], 60.0 * 0.3)
    rec = json.load(open(str(tmp_path / "b.json")))
    assert rec["vehicle_file"] == str(car) and rec["vehicle"]["Rw"] == 0.3
    assert rec["estimator"] == "kinematic" and rec["tire"] is None
    assert not (tmp_path / "a.json").exists()  # without --vehicle: the CSV path as before
