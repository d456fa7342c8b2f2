"""`--tune tire`: which Magic Formula coefficients are tuned, and the errors."""

import pathlib

import equinox as eqx
import numpy as np
import pytest

from vke_jax.estimators import get_estimator
from vke_jax.vehicle.magic_formula import MagicFormulaParams
from vke_jax.workflows.tuning.presets import DEFAULT_TIRE_KEYS, preset_trainables

TIR = pathlib.Path(__file__).parent.parent / "data" / "mf61_all_coefficients.tir"


@pytest.fixture(scope="module")
def nd_mf():
    nd = get_estimator("nd")
    tyre = MagicFormulaParams.from_tir(TIR)
    return nd.replace(model=eqx.tree_at(lambda m: m.tire, nd.model, tyre))


def test_default_tire_targets_are_the_identifiable_ones(nd_mf):
    trainables = preset_trainables(nd_mf, ("tire",))
    assert DEFAULT_TIRE_KEYS == ("PDX1", "PKY1")  # docs/model.md, measured
    assert [t.name for t in trainables] == ["PDX1", "PKY1"]
    # PDX1 > 0 is log-parametrised; PKY1 < 0 (ISO-W) as -exp: relative steps for both.
    assert [t.transform for t in trainables] == ["exp", "neg_exp"]
    assert float(trainables[1].get(nd_mf.model)) == pytest.approx(-15.324)


def test_a_chosen_subset(nd_mf):
    keys = ("PDX1", "PKX1", "PDY1", "PKY1")
    names = [t.name for t in preset_trainables(nd_mf, ("tire", "q"), tire_keys=keys)]
    assert names == [*keys, "Q"]


def test_errors_name_the_problem(nd_mf):
    with pytest.raises(ValueError, match="needs a filter whose design model has a Magic Formula"):
        preset_trainables("nd", ("tire",))
    with pytest.raises(ValueError, match=r"unknown Magic Formula coefficients \['PXX9'\]"):
        preset_trainables(nd_mf, ("tire",), tire_keys=("PKX1", "PXX9"))
    with pytest.raises(ValueError, match="--tune burckhardt needs"):
        preset_trainables(nd_mf, ("burckhardt",))


def test_init_starts_the_filter_tyre_at_a_tir_coefficient(nd_mf):
    from vke_jax.workflows.tuning.presets import initial_model

    model = initial_model(nd_mf, ("tire",), {"PKX1": 17.35, "PKY1": -12.26})
    assert float(model.tire.PKX1) == 17.35 and float(model.tire.PKY1) == -12.26
    assert float(model.tire.PDX1) == pytest.approx(1.0422)  # the rest as in the file
    assert float(nd_mf.model.tire.PKX1) == pytest.approx(21.687)  # the estimator unchanged
    with pytest.raises(ValueError, match="needs a filter with a Magic Formula tyre"):
        initial_model("nd", ("q",), {"PKX1": 17.0})
    with pytest.raises(ValueError, match=r"unknown --init keys \['PXX9'\]"):
        initial_model(nd_mf, ("tire",), {"PXX9": 1.0})


def test_neg_exp_transform_round_trips_a_negative_coefficient(nd_mf):
    from vke_jax.workflows.tuning.transforms import apply_unconstrained, initial_unconstrained

    (pky1,) = preset_trainables(nd_mf, ("tire",), tire_keys=("PKY1",))
    assert pky1.transform == "neg_exp"
    theta = initial_unconstrained(nd_mf.model, (pky1,))
    assert float(theta["PKY1"]) == pytest.approx(np.log(15.324))
    back = apply_unconstrained(nd_mf.model, (pky1,), {"PKY1": theta["PKY1"] + np.log(1.2)})
    assert float(back.tire.PKY1) == pytest.approx(-15.324 * 1.2)
