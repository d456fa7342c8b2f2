"""The ND filter with a Magic Formula tyre on a noise-free record follows the truth.

Checks the map of the thesis' slips to MF's kappa, alpha and the friction scale lambda as
LMUX = LMUY = lambda in the design model: with the plant's own tyre and sensors without
noise, the estimate must converge to the true vx, vy and lambda (a sign or scale slip in
the map shows as an offset or a wrong lambda).
"""

import pathlib

import equinox as eqx
import jax
import numpy as np
import pytest

from vke_jax.estimators import get_estimator, truth_of
from vke_jax.vehicle.magic_formula import MagicFormulaParams
from vke_jax.vehicle.maneuvers import ThesisManeuver
from vke_jax.vehicle.params import VehicleParams
from vke_jax.vehicle.plant import simulate
from vke_jax.vehicle.sensors import sample_sensors

TIR = pathlib.Path(__file__).parent.parent / "data" / "mf61_all_coefficients.tir"
RATE = 100.0
DURATION = 1.5  # through the friction drop at 0.6 s and the front wheel's lock-up
# Noise-free: a covariance far below the signals' resolution (R0 must be definite).
NO_NOISE = (1e-30,) * 5


@pytest.fixture(scope="module")
def noise_free_run():
    tyre = MagicFormulaParams.from_tir(TIR)
    traj = simulate(VehicleParams(), tyre, ThesisManeuver(), rate=RATE, duration=DURATION)
    z = sample_sensors(traj, key=jax.random.key(0), R0=NO_NOISE)
    nd = get_estimator("nd")
    est = nd.replace(model=eqx.tree_at(lambda m: m.tire, nd.model, tyre))
    return traj, est.run_record(traj, z, 0.5)


def test_nd_with_the_plant_tyre_follows_the_truth(noise_free_run):
    traj, run = noise_free_run
    ts = np.asarray(traj.ts)
    after = ts >= 0.5
    err = np.asarray(run.estimate) - np.asarray(truth_of(traj))
    assert not bool(np.asarray(run.diverged))
    # From an offset of 0.5 m/s: within 3 cm/s of the truth after 0.5 s.
    assert np.abs(err[after, 0]).max() < 0.03
    assert np.abs(err[after, 1]).max() < 0.03
    # lambda (LMUX = LMUY = lambda) settles at the wet road's 0.3/0.85 while braking.
    late = (ts >= 1.0) & (ts <= DURATION)
    lam_true = np.asarray(traj.lam)[late]
    assert np.allclose(lam_true, 0.3 / 0.85)
    assert np.abs(np.asarray(run.lam)[late] - lam_true).max() < 0.03
