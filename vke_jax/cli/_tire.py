"""`--tire FILE.tir` (and `--tire-front/--tire-rear`): a Magic Formula tyre on the command line."""

import argparse

import equinox as eqx
import jax
import jax.numpy as jnp

from ..vehicle.magic_formula import MagicFormulaParams
from ..vehicle.params import BurckhardtParams, VehicleParams
from ..vehicle.tire import check_tire

TIRE_HELP = (
    "a Magic Formula 6.1/6.2 tyre property file (.tir, SI units) for both axles, instead of "
    "the thesis' Burckhardt curve"
)


def add_tire_arguments(parser: argparse.ArgumentParser, *, per_axle: bool = False) -> None:
    """Add `--tire FILE.tir` (and, with per_axle, `--tire-front`, `--tire-rear`)."""
    parser.add_argument("--tire", metavar="FILE.tir", help=TIRE_HELP)
    if per_axle:
        parser.add_argument("--tire-front", metavar="FILE.tir",
                            help="the front axle's tyre (overrides --tire there)")  # fmt: skip
        parser.add_argument("--tire-rear", metavar="FILE.tir",
                            help="the rear axle's tyre (overrides --tire there)")  # fmt: skip


def load_tire(args: argparse.Namespace, vehicle: VehicleParams | None = None):
    """The tire law the arguments ask for, checked at the vehicle's wheel loads.

    Returns:
        None (no tyre option: Burckhardt as before), one `MagicFormulaParams` for both
        axles, or a (front, rear) pair where an axle without a file keeps Burckhardt's.
    """
    vehicle = VehicleParams() if vehicle is None else vehicle
    both = getattr(args, "tire", None)
    front = getattr(args, "tire_front", None) or both
    rear = getattr(args, "tire_rear", None) or both
    if front is None and rear is None:
        return None
    cache: dict[str, MagicFormulaParams] = {}

    def read(path):
        if path is None:
            return BurckhardtParams()
        if path not in cache:
            cache[path] = MagicFormulaParams.from_tir(path)
        return cache[path]

    tire = read(front) if front == rear else (read(front), read(rear))
    check_tire(tire, vehicle)
    return tire


def tire_label(args: argparse.Namespace) -> str:
    """A short description of the tyre options for progress lines."""
    parts = [f"{k.replace('_', '-')} {getattr(args, k)}" for k in ("tire", "tire_front",
             "tire_rear") if getattr(args, k, None)]  # fmt: skip
    return "--" + ", --".join(parts) if parts else "Burckhardt (thesis) tires"


def with_tire(estimators, tire) -> tuple:
    """The estimators with the tire of every design model that has one replaced by `tire`.

    Estimators without a tire model (kinematic, LS) are returned as they are. A model that
    cannot use the tire (nd_static with a Magic Formula tyre) raises its ValueError here,
    before any work, with the estimator's name.
    """
    out = []
    for est in estimators:
        model = getattr(est, "model", None)
        if model is None or not hasattr(model, "tire"):
            out.append(est)
            continue
        model = eqx.tree_at(lambda m: m.tire, model, tire)
        x = jnp.ones(len(model.state_names)) * 10.0
        u = jnp.ones(len(model.input_names)) * 30.0
        try:
            jax.eval_shape(model.dynamics, x, u)
        except ValueError as err:
            raise ValueError(f"--tire with estimator {est.name!r}: {err}") from None
        out.append(est.replace(model=model))
    return tuple(out)
