"""`--tune tire`: which Magic Formula coefficients are tuned, and the errors."""

import pathlib

import equinox as eqx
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


def test_default_tire_targets_are_the_stiffnesses(nd_mf):
    trainables = preset_trainables(nd_mf, ("tire",))
    assert DEFAULT_TIRE_KEYS == ("PKX1", "PKY1")
    assert [t.name for t in trainables] == ["PKX1", "PKY1"]
    # PKX1 > 0 is log-parametrised; PKY1 < 0 (ISO-W) is tuned as it is.
    assert [t.transform for t in trainables] == ["exp", "identity"]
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
