"""`vke simulate`: simulate a manoeuvre and write the true (and measured) signals as CSV."""

import argparse
import math
import os

import jax
import numpy as np

from ..io import ensure_writable_file, write_csv
from ..vehicle.maneuvers import MANEUVERS
from ..vehicle.params import BurckhardtParams, VehicleParams
from ..vehicle.plant import simulate
from ..vehicle.sensors import sample_sensors
from ._log_files import add_vehicle_argument, vehicle_options
from ._tire import add_tire_arguments, load_tire

NAME = "simulate"
STEP_BUDGET = 16384  # solver steps for a run of up to 3 s (`simulate`'s default max_steps)
# The longest run: its step budget (recorded step times: 8 bytes each) stays ~ 30 MB.
MAX_DURATION = 3.0 * 2**22 / STEP_BUDGET  # s (768)
TRUE_COLUMNS = (
    "t", "vx", "vy", "r", "omega_f", "omega_r", "z_s", "theta", "z_s_dot", "theta_dot",
    "Fxf", "Fyf", "Fxr", "Fyr", "Fzf", "Fzr", "delta", "Tb", "lam",
)  # fmt: skip
MEASURED_COLUMNS = ("r_meas", "omega_f_meas", "omega_r_meas", "ax_meas", "ay_meas")


def add_parser(subparsers) -> None:
    """Register `vke simulate`."""
    p = subparsers.add_parser(
        NAME,
        help="simulate a manoeuvre, write one CSV row per sample time",
        description=(
            "Simulate the 9-state vehicle and write t, states, forces, loads, inputs and "
            "lambda (SI units) per sample time; with --noisy also the sensor readings. At a "
            "jump time a row shows the manoeuvre's value at that instant (thesis: lambda = 1 "
            "at t = 0.6 s, inputs already released at t = 1.8 s)."
        ),
    )
    p.add_argument("--maneuver", choices=sorted(MANEUVERS), default="thesis")
    p.add_argument("--rate", type=float, default=1000.0, help="sample rate [Hz] (1000)")
    p.add_argument("--duration", type=float, default=3.0, help="run length [s] (3)")
    p.add_argument("--out", required=True, help="output CSV file")
    p.add_argument("--noisy", action="store_true", help="also write noisy sensor columns")
    p.add_argument("--seed", type=int, default=0, help="noise seed (with --noisy)")
    add_tire_arguments(p, per_axle=True)
    add_vehicle_argument(p)
    p.set_defaults(run=run)


def _first_line(err: Exception) -> str:
    # diffrax's advice names its own `max_steps` argument, which the CLI does not have.
    text = str(err).splitlines()[0] if str(err) else type(err).__name__
    return text.split(" Try increasing")[0]


def trajectory_table(traj) -> np.ndarray:
    """The `TRUE_COLUMNS` of a trajectory as a (T, 19) array."""
    return np.column_stack(
        [
            np.asarray(traj.ts),
            np.asarray(traj.states),
            np.asarray(traj.forces),
            np.asarray(traj.loads),
            np.asarray(traj.inputs),
            np.asarray(traj.lam),
        ]
    )


def run(args: argparse.Namespace) -> int:
    """Run `vke simulate`."""
    ensure_writable_file(args.out)
    maneuver = MANEUVERS[args.maneuver]()
    vehicle, tire, _, record = vehicle_options(args, tire_of=lambda v: load_tire(args, v))
    if not (np.isfinite(args.duration) and 0 < args.duration <= MAX_DURATION):
        raise ValueError(
            f"--duration must be a time in (0, {MAX_DURATION:g}] s, got {args.duration:g}; "
            "simulate a longer drive as several runs."
        )
    # The solver's step budget grows with the run (the default budget covers about 3 s).
    budget = max(STEP_BUDGET, math.ceil(args.duration / 3.0 * STEP_BUDGET))
    try:
        traj = simulate(
            VehicleParams() if vehicle is None else vehicle,
            BurckhardtParams() if tire is None else tire, maneuver,
            rate=args.rate, duration=args.duration, max_steps=budget,
        )  # fmt: skip
    except RuntimeError as err:
        raise ValueError(
            f"the simulation of --duration {args.duration:g} s did not finish within its "
            f"budget of {budget} solver steps (the solver said: {_first_line(err)}); simulate "
            "a shorter --duration, or several runs one after the other."
        ) from None
    table, columns = trajectory_table(traj), list(TRUE_COLUMNS)
    if args.noisy:
        z = sample_sensors(traj, key=jax.random.key(args.seed))
        table, columns = np.column_stack([table, np.asarray(z)]), columns + list(MEASURED_COLUMNS)
    write_csv(args.out, columns, table)
    print(f"wrote {table.shape[0]} rows x {table.shape[1]} columns to {args.out}")
    if record is not None:  # --vehicle: which parameters the plant ran with
        from ..io import write_json

        json_path = os.path.splitext(args.out)[0] + ".json"
        write_json(json_path, record)
        print(f"wrote {json_path} (the parameters used)")
    return 0
