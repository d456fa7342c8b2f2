"""Log files built at test time from one simulated record: an SI CSV, an MDF4 with channels
at three rates and non-SI units, a DBC and a CAN `.asc` log of its encoded frames."""

import math

import jax
import numpy as np
import pytest

from vke_jax import BurckhardtParams, ThesisManeuver, VehicleParams, sample_sensors, simulate
from vke_jax.io import write_csv

RATE = 200.0  # Hz, the record's (and the fastest channel's) rate
DURATION = 2.0  # s: braking in a turn, the steer and brake release at 1.8 s included
RATIO = 16.0  # steering ratio: the MDF stores the steering-wheel angle
RW = float(VehicleParams().Rw)
G0 = 9.80665  # m/s^2 per standard gravity

MAP_TOML = """
[signals.delta]
channel = "SteeringWheelAngle"
unit = "deg"
factor = 0.0625
[signals.omega_f]
channel = ["WheelSpeedFL", "WheelSpeedFR"]
unit = "km/h"
[signals.omega_r]
channel = ["WheelSpeedRL", "WheelSpeedRR"]
unit = "rpm"
[signals.r]
channel = "YawRate"
unit = "deg/s"
[signals.ax]
channel = "LongAccel"
unit = "standard_gravity"
[signals.ay]
channel = "LatAccel"
[signals.Tb]
channel = "BrakeTorque"
unit = "kN*m"
"""


@pytest.fixture(scope="session")
def record():
    """The simulated record at 200 Hz: true inputs and wheel speeds, noisy r, ax, ay."""
    traj = simulate(VehicleParams(), BurckhardtParams(), ThesisManeuver(), rate=RATE,
                    duration=DURATION)  # fmt: skip
    z = np.asarray(sample_sensors(traj, key=jax.random.key(3)))
    states = np.asarray(traj.states)
    return {
        "t": np.asarray(traj.ts), "delta": np.asarray(traj.inputs[:, 0]),
        "Tb": np.asarray(traj.inputs[:, 1]),
        # The ND filter's wheel-speed inputs without noise: resampling a smooth input is
        # what the comparison measures, not the noise drawn between two sample rates.
        "omega_f": states[:, 3], "omega_r": states[:, 4],
        "r": z[:, 0], "ax": z[:, 3], "ay": z[:, 4],
        "vx": states[:, 0], "vy": states[:, 1],
    }  # fmt: skip


def every(n: int, length: int) -> np.ndarray:
    """A mask of rows 0, n, 2n, ... of `length` rows."""
    return np.arange(length) % n == 0


@pytest.fixture(scope="session")
def si_csv(record, tmp_path_factory):
    """The SI CSV with the MDF's information: inputs on every row, ax on every 2nd, ay on
    every 4th (the MDF's 100 and 50 Hz), r on every row."""
    T = record["t"].shape[0]
    cols = {c: record[c].copy() for c in ("t", "delta", "omega_f", "omega_r", "r", "ax", "ay",
                                           "Tb")}  # fmt: skip
    cols["ax"][~every(2, T)] = np.nan
    cols["ay"][~every(4, T)] = np.nan
    path = str(tmp_path_factory.mktemp("si") / "drive.csv")
    write_csv(path, list(cols), np.column_stack(list(cols.values())))
    return path


def write_mdf(path, record, *, yaw_unit="deg/s", overrides=None):
    """An MDF4 of the record: 200 Hz yaw rate, 100 Hz steering, ax and brake torque, 50 Hz
    wheel speeds and ay, in deg, deg/s, km/h, rpm, g, kN m (the car maker's units)."""
    from asammdf import MDF, Signal

    t = record["t"]
    sel = {200: slice(None), 100: slice(None, None, 2), 50: slice(None, None, 4)}
    channels = {
        "YawRate": (200, np.degrees(record["r"]), yaw_unit),
        "SteeringWheelAngle": (100, np.degrees(record["delta"]) * RATIO, "deg"),
        "LongAccel": (100, record["ax"] / G0, "g"),
        "BrakeTorque": (100, record["Tb"] / 1000.0, "kN m"),
        "WheelSpeedFL": (50, record["omega_f"] * RW * 3.6, "km/h"),
        "WheelSpeedFR": (50, record["omega_f"] * RW * 3.6, "km/h"),
        "WheelSpeedRL": (50, record["omega_r"] * 60 / (2 * math.pi), "rpm"),
        "WheelSpeedRR": (50, record["omega_r"] * 60 / (2 * math.pi), "rpm"),
        "LatAccel": (50, record["ay"], "m/s^2"),
    }
    channels.update(overrides or {})
    mdf = MDF(version="4.10")
    for rate in (200, 100, 50):
        group = [Signal(v[sel[rate]], t[sel[rate]], name=n, unit=u)
                 for n, (r, v, u) in channels.items() if r == rate]  # fmt: skip
        mdf.append(group, comment=f"{rate} Hz")
    mdf.save(path, overwrite=True)
    mdf.close()
    return str(path)


@pytest.fixture(scope="session")
def mdf_log(record, tmp_path_factory):
    root = tmp_path_factory.mktemp("mdf")
    (root / "map.toml").write_text(MAP_TOML)
    return {"path": write_mdf(root / "drive.mf4", record), "map": str(root / "map.toml"),
            "dir": root}  # fmt: skip


# The rows (of the 200 Hz record) at which the MDF and CAN logs store each signal.
STEPS = {"delta": 2, "Tb": 2, "omega_f": 4, "omega_r": 4, "r": 1, "ax": 2, "ay": 4}


def resampled_columns(record, inputs, grid_every: int = 1) -> dict:
    """The SI columns the MDF (or CAN log) holds, on the grid of every `grid_every`-th record
    row: the estimator's `inputs` interpolated from their stored rates the documented way
    (np.interp, independently of vke_jax.io.align), the measurements only at their samples.
    The exact equivalent of the aligned file."""
    t = record["t"]
    T = t.shape[0]
    grid = t[::grid_every]
    cols = {"t": grid}
    for name, step in STEPS.items():
        if name in inputs:
            cols[name] = np.interp(grid, t[::step], record[name][::step])
        else:
            v = record[name].copy()
            v[~every(max(step, grid_every), T)] = np.nan
            cols[name] = v[::grid_every]
    return cols


@pytest.fixture(scope="session")
def resampled_csv(record, tmp_path_factory):
    """`resampled_columns` of the 200 Hz grid for the "nd" estimator as an SI CSV."""
    from vke_jax.estimators import get_estimator

    cols = resampled_columns(record, get_estimator("nd").input_names)
    path = str(tmp_path_factory.mktemp("resampled") / "drive.csv")
    write_csv(path, list(cols), np.column_stack(list(cols.values())))
    return path


# 32-bit signals with fine scales: quantisation (5e-7 of a unit) stays far below the noise.
DBC = """VERSION ""

NS_ :

BS_:

BU_: ESP

BO_ 256 Chassis: 8 ESP
 SG_ SteeringWheelAngle : 0|32@1- (1e-06,0) [-2000|2000] "deg" ESP
 SG_ YawRate : 32|32@1- (1e-06,0) [-2000|2000] "deg/s" ESP

BO_ 257 Accel: 8 ESP
 SG_ LongAccel : 0|32@1- (1e-07,0) [-200|200] "m/s^2" ESP
 SG_ LatAccel : 32|32@1- (1e-07,0) [-200|200] "m/s^2" ESP

BO_ 512 WheelsFront: 8 ESP
 SG_ Left : 0|32@1+ (1e-06,0) [0|1000] "km/h" ESP
 SG_ Right : 32|32@1+ (1e-06,0) [0|1000] "km/h" ESP

BO_ 513 WheelsRear: 8 ESP
 SG_ Left : 0|32@1+ (1e-06,0) [0|1000] "km/h" ESP
 SG_ Right : 32|32@1+ (1e-06,0) [0|1000] "km/h" ESP

BO_ 768 Unused: 8 ESP
 SG_ Nothing : 0|8@1+ (1,0) [0|255] "" ESP
"""

CAN_MAP_TOML = """
[signals.delta]
channel = "SteeringWheelAngle"
unit = "deg"
factor = 0.0625
[signals.omega_f]
channel = ["WheelsFront.Left", "WheelsFront.Right"]
[signals.omega_r]
channel = ["WheelsRear.Left", "WheelsRear.Right"]
[signals.r]
channel = "Chassis.YawRate"
[signals.ax]
channel = "LongAccel"
[signals.ay]
channel = "LatAccel"
"""


def write_can(root, record, suffix=".asc"):
    """A DBC and a CAN log of the record's frames (Chassis and Accel at 100 Hz, the wheel
    speeds at 50 Hz) as python-can writes them: `.asc`, `.blf`, `.log` (candump), `.mf4`."""
    import can
    import cantools

    (root / "car.dbc").write_text(DBC)
    db = cantools.database.load_file(str(root / "car.dbc"))
    t = record["t"]
    frames = []
    for i in range(t.shape[0]):
        values = {}
        if i % 2 == 0:
            values["Chassis"] = {"SteeringWheelAngle": np.degrees(record["delta"][i]) * RATIO,
                                 "YawRate": np.degrees(record["r"][i])}  # fmt: skip
            values["Accel"] = {"LongAccel": record["ax"][i], "LatAccel": record["ay"][i]}
        if i % 4 == 0:
            for msg, w in (("WheelsFront", "omega_f"), ("WheelsRear", "omega_r")):
                v = float(record[w][i]) * RW * 3.6
                values[msg] = {"Left": v, "Right": v}
        for name, sig in values.items():
            m = db.get_message_by_name(name)
            frames.append(can.Message(timestamp=float(t[i]), arbitration_id=m.frame_id,
                                      is_extended_id=False, data=m.encode(sig)))  # fmt: skip
    path = str(root / f"drive{suffix}")
    with can.Logger(path) as writer:  # the writer python-can picks for the suffix
        for frame in frames:
            writer.on_message_received(frame)
    (root / "map.toml").write_text(CAN_MAP_TOML)
    return {"asc": path, "dbc": str(root / "car.dbc"), "map": str(root / "map.toml"),
            "dir": root}  # fmt: skip


@pytest.fixture(scope="session")
def can_log(record, tmp_path_factory):
    return write_can(tmp_path_factory.mktemp("can"), record)
