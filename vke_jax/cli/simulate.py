"""`vke simulate`: simulate a manoeuvre and write the true (and measured) signals as CSV."""

import argparse

import jax
import numpy as np

from ..io import ensure_writable_file, write_csv
from ..vehicle.maneuvers import MANEUVERS
from ..vehicle.params import BurckhardtParams, VehicleParams
from ..vehicle.plant import simulate
from ..vehicle.sensors import sample_sensors

NAME = "simulate"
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
    p.set_defaults(run=run)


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
    traj = simulate(
        VehicleParams(), BurckhardtParams(), maneuver, rate=args.rate, duration=args.duration
    )
    table, columns = trajectory_table(traj), list(TRUE_COLUMNS)
    if args.noisy:
        z = sample_sensors(traj, key=jax.random.key(args.seed))
        table, columns = np.column_stack([table, np.asarray(z)]), columns + list(MEASURED_COLUMNS)
    write_csv(args.out, columns, table)
    print(f"wrote {table.shape[0]} rows x {table.shape[1]} columns to {args.out}")
    return 0
