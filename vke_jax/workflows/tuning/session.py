"""The `vke tune` workflow as a function: simulate, tune, compare on held-out seeds, report."""

import time
from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import equinox as eqx
import numpy as np

from ...estimators import AbstractEstimator
from ...evaluation.metrics import friction_curve_error
from ...exported_programs import persistent_program
from ...vehicle.magic_formula import MagicFormulaParams
from ...vehicle.maneuvers import MANEUVERS
from ...vehicle.params import BurckhardtParams
from .batches import TuningBatch, held_out_rmse, stack_batches, tuning_batches
from .fitting import FitResult, fit
from .losses import DEFAULT_SCALES, make_loss, tunable_estimator
from .presets import (
    DEFAULT_TIRE_KEYS,
    has_tire,
    held_entries,
    initial_model,
    nll_settings,
    preset_trainables,
    scale_tire_to_unit_c1,
)
from .transforms import Trainable, float_leaves_as_arrays


class TuningOutcome(NamedTuple):
    """What `run_tuning` produced.

    Attributes:
        estimator: the tuned estimator as it was given (its own design model untouched).
        trainables: the tuned leaves. result: the `FitResult` (result.params is the tuned
            design model).
        report: the report (the `report.json` of `vke tune`; see `tuning_report`).
    """

    estimator: AbstractEstimator
    trainables: tuple[Trainable, ...]
    result: FitResult
    report: dict


def _loss_value(loss, model, batch):
    return loss(model, batch)


# The loss before and after tuning. Arrays traced, other leaves (an int setting of a model)
# static; the callers make Python floats arrays first, so that they are traced too and every
# model shares one program. Kept traced on disk like `fit`'s (`persistent_program`).
_loss_program = persistent_program(_loss_value)


def tire_coefficients(tire) -> dict[str, float]:
    """{"c1", "c2", "c3"} of a Burckhardt tire as Python floats [-]."""
    return {k: float(getattr(tire, k)) for k in ("c1", "c2", "c3")}


def _tire_text(tire) -> str:
    return "(" + ", ".join(f"{v:.4g}" for v in tire_coefficients(tire).values()) + ")"


def tuning_report(
    estimator: AbstractEstimator, targets: Sequence[str], loss: str, *, trainables,
    result: FitResult, given, start_model, losses: Mapping[str, Mapping[str, float]],
    test: TuningBatch, scales: Mapping[str, float] | None, nll: dict, gradient: str,
    started: float, maneuvers: Sequence[str] = ("thesis",),
) -> dict:  # fmt: skip
    """The report of a tuning run (the keys and order of `vke tune`'s report.json).

    Args:
        estimator: the tuned estimator. targets, loss, gradient: as given to `run_tuning`.
        trainables, result: the tuned leaves and the fit.
        given: the starting design model before any rescaling; start_model: the one the
            fit started from (c1 = 1 for a Burckhardt fit).
        losses: {"train", "test"} -> {"before", "after"} loss values.
        test: the held-out batch (stacked for several manoeuvres). scales: the rmse scales
        given (defaults added here). nll: `nll_settings`. started: `time.perf_counter()` at
        the start of the run. maneuvers: the names of the manoeuvres tuned on, in the order
        of the stacked batches.

    Returns:
        {"loss", "filter", "tune", "train", "test", "rmse_test_before", "rmse_test_after",
        "steps", "scales", "nll", "gradient", "message", "wall_s", "tuned", "maneuvers"}
        (the held-out RMSE of the first manoeuvre), with several manoeuvres also
        "rmse_test_by_maneuver" ({name: {"before", "after"}}), and for a
        model with a tire "identifiable" (c2, c3/c1 and the normalised-curve error against
        the plant's tire), after a Burckhardt fit also "start_tire",
        "rmse_test_start_unit_c1" and "rmse_test_true_tire". RMSE in m/s, rad/s, N.
    """
    params = result.params
    by_maneuver = {
        name: {"before": held_out_rmse(estimator, given, test.part(i)),
               "after": held_out_rmse(estimator, params, test.part(i))}
        for i, name in enumerate(maneuvers)
    }  # fmt: skip
    first = by_maneuver[maneuvers[0]]
    test = test.part(0)
    report = {
        "loss": loss,
        "filter": estimator.name,
        "tune": list(targets),
        "train": dict(losses["train"]),
        "test": dict(losses["test"]),
        "rmse_test_before": first["before"],
        "rmse_test_after": first["after"],
        "steps": result.steps,
        "scales": {**DEFAULT_SCALES, **(scales or {})} if loss == "rmse" else None,
        "nll": nll if loss == "nll" else None,
        "gradient": gradient,
        "message": result.message,
        "wall_s": time.perf_counter() - started,
        "tuned": {t.name: np.asarray(t.get(params)) for t in trainables},
        "maneuvers": list(maneuvers),
    }
    if len(maneuvers) > 1:
        report["rmse_test_by_maneuver"] = by_maneuver
    if has_tire(params) and isinstance(params.tire, BurckhardtParams):
        if "burckhardt" in targets:
            report["start_tire"] = {
                "given": tire_coefficients(given.tire),
                "scaled_to_unit_c1": tire_coefficients(start_model.tire),
            }
            report["rmse_test_start_unit_c1"] = held_out_rmse(estimator, start_model, test)
            # The bar of issue 5's demonstration 2: the same filter with the plant's tire.
            true_tire = eqx.tree_at(lambda m: m.tire, given, BurckhardtParams())
            report["rmse_test_true_tire"] = held_out_rmse(estimator, true_tire, test)
        report["identifiable"] = {
            "c2": float(params.tire.c2),
            "c3_over_c1": float(params.tire.c3 / params.tire.c1),
            "curve_error": friction_curve_error(params.tire, BurckhardtParams()),
        }
    return report


def run_tuning(
    estimator: str | AbstractEstimator,
    targets: Sequence[str],
    *,
    loss: str = "rmse",
    init: Mapping[str, float] | None = None,
    scales: Mapping[str, float] | None = None,
    nll_dof: float | None = None,
    smoothing_s: float | None = None,
    gradient: str = "reverse",
    train_seeds: int = 4,
    test_seeds: int = 4,
    steps: int = 60,
    learning_rate: float = 0.1,
    e: float = 0.5,
    rate: float = 1000.0,
    duration: float = 3.0,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    tire=None,
    tire_keys: Sequence[str] = DEFAULT_TIRE_KEYS,
    plant_tire=None,
    vehicle=None,
    maneuvers: Sequence[str] = ("thesis",),
    hold: Sequence[str] = (),
) -> TuningOutcome:
    """Tune an estimator's design model on the simulated thesis manoeuvre (`vke tune`), or
    on several manoeuvres at once.

    Simulates the manoeuvre(s), draws training (seeds 0..) and held-out (1000..) sensor
    records, starts from `initial_model` (a Burckhardt fit rescaled to c1 = 1), fits the
    `preset_trainables` of `targets` with Adam on `make_loss(loss, ...)` and reports the
    losses and held-out RMSE before and after.

    Args:
        estimator: a registered name or an estimator with a design model.
        targets: entries of `TUNE_TARGETS`. loss: "rmse", "nll" or "nees".
        init: starting values (`initial_model`). scales: rmse scales per quantity [SI].
        nll_dof, smoothing_s: NLL options (`nll_settings`; None: the defaults).
        gradient: "reverse" or "forward". train_seeds, test_seeds: batch sizes, >= 1.
        steps: Adam steps, >= 1. learning_rate: > 0.
        e: initial offset of the filters [m/s, m/s, rad/s]. rate: sensor rate [Hz].
        duration: run length [s]. progress: show a progress bar.
        log: called with a line of text at each stage (e.g. `print`); None: silent.
        tire: a tire law (e.g. a `MagicFormulaParams`) for the simulated plant and the
            estimator's design model (which must have a tire); None: as they are.
        tire_keys: the Magic Formula coefficients the "tire" target tunes.
        plant_tire: the simulated plant's tire law when it differs from `tire` (e.g. the
            true tyre, with `tire` a perturbed start); None: `tire`.
        vehicle: the simulated plant's car (`VehicleParams`; None: the thesis' car); give
            the estimator's design model the same car (`vke tune --vehicle` does).
        maneuvers: names of `MANEUVERS` to tune on, each with the same seeds and offset; the
            loss is the mean of theirs (`stack_batches`).
        hold: diagonal entries of Q or R held at their start while the rest of the "q" or
            "r" target is tuned, as "q_<state>" / "r_<measurement>" keys (`held_entries`).

    Returns:
        A `TuningOutcome`; its report has "held" (the `hold` keys) when some are held;
        with the "tire" target and a Magic Formula plant tyre its report also has
        "tire_coefficients": {key: {"start", "tuned", "plant"}} (a recovery run's result
        against the plant's values).

    Raises:
        ValueError: bad arguments, found before any simulation.
    """
    if test_seeds < 1:
        raise ValueError("test_seeds must be >= 1: the report always gives held-out figures.")
    maneuvers = tuple(maneuvers)
    unknown = [m for m in maneuvers if m not in MANEUVERS]
    if unknown or not maneuvers or len(set(maneuvers)) < len(maneuvers):
        raise ValueError(f"maneuvers must be distinct names from {', '.join(MANEUVERS)}, got "
                         f"{list(maneuvers)}.")  # fmt: skip
    say = log if log is not None else (lambda _text: None)
    est = tunable_estimator(estimator)
    if tire is not None:
        if not has_tire(est.model):
            raise ValueError(f"a tire was given but {est.name}'s design model has none.")
        est = est.replace(model=eqx.tree_at(lambda m: m.tire, est.model, tire))
    trainables = tuple(preset_trainables(est, targets, tire_keys=tire_keys))
    held = held_entries(est, targets, hold)
    nll = nll_settings(est, loss, nll_dof, smoothing_s, rate)
    given = initial_model(est, targets, init or {})
    model0 = given
    if "burckhardt" in targets:
        # c1 and lambda trade off: fix the scale at c1 = 1 and let lambda carry the level.
        model0 = scale_tire_to_unit_c1(given)
        say(f"start tire (c1, c2, c3) = {_tire_text(given.tire)} scaled to c1 = 1: "
            f"{_tire_text(model0.tire)}")  # fmt: skip
    started = time.perf_counter()
    say(f"simulating {', '.join(maneuvers)}; {train_seeds} training and {test_seeds} "
        "held-out seeds")  # fmt: skip
    plant_tire = tire if plant_tire is None else plant_tire
    parts = [tuning_batches(train_seeds, test_seeds, e, rate, duration, tire=plant_tire,
                            vehicle=vehicle, maneuver=MANEUVERS[m]())
             for m in maneuvers]  # fmt: skip
    train, test = parts[0][1], parts[0][2]
    if len(parts) > 1:
        train = stack_batches([p[1] for p in parts])
        test = stack_batches([p[2] for p in parts])
    est = est.at_interval(1.0 / float(rate))  # the sub-steps of the records' rate
    loss_fn = make_loss(loss, est, scales=scales, dof=nll["dof"],
                        wheel_speed_smoothing=nll["wheel_speed_smoothing"])  # fmt: skip

    def loss_jit(model, batch):
        return _loss_program(loss_fn, float_leaves_as_arrays(model), batch)

    before = {"train": float(loss_jit(model0, train)), "test": float(loss_jit(model0, test))}
    say(f"tuning {', '.join(t.name for t in trainables)} by the {loss} loss "
        f"({gradient}-mode gradient)")  # fmt: skip
    result = fit(model0, trainables, loss_fn, train, learning_rate=learning_rate, steps=steps,
                 gradient=gradient, progress=progress, held=held)  # fmt: skip
    after = {"train": result.final_loss, "test": float(loss_jit(result.params, test))}
    losses = {k: {"before": before[k], "after": after[k]} for k in ("train", "test")}
    report = tuning_report(est, targets, loss, trainables=trainables, result=result,
                           given=given, start_model=model0, losses=losses, test=test,
                           scales=scales, nll=nll, gradient=gradient, started=started,
                           maneuvers=maneuvers)  # fmt: skip
    if hold:
        report["held"] = list(hold)
    if "tire" in targets and isinstance(plant_tire, MagicFormulaParams):
        # A recovery run (`--init PKX1=...`) is judged against the plant's tyre.
        report["tire_coefficients"] = {
            t.name: {"start": float(t.get(given)), "tuned": float(t.get(result.params)),
                     "plant": float(np.asarray(getattr(plant_tire, t.name)))}
            for t in trainables
        }  # fmt: skip
        for key, v in report["tire_coefficients"].items():
            off = f" ({100 * (v['tuned'] / v['plant'] - 1):+.1f}%)" if v["plant"] else ""
            say(f"{key}: start {v['start']:.5g}, tuned {v['tuned']:.5g}, plant "
                f"{v['plant']:.5g}{off}")  # fmt: skip
    return TuningOutcome(est, trainables, result, report)
