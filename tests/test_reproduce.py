"""The thesis reproduction (issue 3): the thesis' claims on 16 seeds at 1 kHz over the full
3 s run, determinism, reuse of the compiled program, and the summary's contract."""

import logging

import jax
import numpy as np
import pytest

from vke_jax.estimators import get_estimator, truth_of
from vke_jax.evaluation.metrics import rmse, window_mask
from vke_jax.filters.continuous import ContinuousOptions
from vke_jax.workflows.reproduction import (
    THESIS_ESTIMATORS,
    THESIS_OFFSETS,
    WINDOW,
    reproduce,
    step_statistics,
    summarize,
)

FORCES = ("Fxf", "Fyf", "Fxr", "Fyr")
SMALL = dict(seeds=2, offsets=(0.1, 1.0), rate=1000.0, duration=3.0)  # shared with the CLI test


@pytest.fixture(scope="module")
def rep16():
    return reproduce(seeds=16, offsets=THESIS_OFFSETS, rate=1000.0, duration=3.0)


@pytest.fixture(scope="module")
def rows16(rep16):
    return {(r["estimator"], r["e"]): r for r in summarize(rep16, WINDOW)}


@pytest.fixture(scope="module")
def small():
    return reproduce(**SMALL)


def test_default_nd_never_diverges(rep16, rows16):
    assert np.asarray(rep16.diverged["nd"]).shape == (4, 16)
    for e in THESIS_OFFSETS:
        assert rows16[("nd", e)]["diverged"] == 0, e
        assert rows16[("nd", e)]["runs"] == 16


@pytest.mark.parametrize("e", [e for e in THESIS_OFFSETS if e <= 0.5])
def test_nd_accuracy_at_small_offsets(rows16, e):
    rmse = rows16[("nd", e)]["rmse"]
    assert rmse["vx"] <= 0.25, rmse
    assert rmse["vy"] <= 0.15, rmse


@pytest.mark.parametrize("e", THESIS_OFFSETS)
def test_nd_beats_ls(rows16, e):
    nd, ls = rows16[("nd", e)]["rmse"], rows16[("ls", e)]["rmse"]
    for q in ("vy", *FORCES):
        assert nd[q] < ls[q], (q, nd[q], ls[q])
    if e >= 0.3:
        assert nd["vx"] < ls["vx"], (nd["vx"], ls["vx"])


def test_kinematic_is_wrong_once_the_wheels_slip(rows16):
    for e in THESIS_OFFSETS:
        assert rows16[("kinematic", e)]["rmse"]["vx"] > 3 * rows16[("nd", e)]["rmse"]["vx"]


def test_summary_contract(rep16):
    rows = summarize(rep16)
    assert [(r["estimator"], r["e"]) for r in rows] == [
        (name, e) for name in THESIS_ESTIMATORS for e in THESIS_OFFSETS
    ]
    for row in rows:
        assert set(row) == {"estimator", "e", "rmse", "rmse_std", "diverged", "runs"}
        assert set(row["rmse"]) == set(get_estimator(row["estimator"]).reported)
        assert set(row["rmse_std"]) == set(row["rmse"])
        assert isinstance(row["diverged"], int) and 0 <= row["diverged"] <= row["runs"] == 16
        if row["diverged"] < row["runs"]:
            assert all(v >= 0 and np.isfinite(v) for v in row["rmse"].values())
    assert set(rows[0]["rmse"]) == {"vx", "vy"}  # kinematic: velocities only


def test_shapes(rep16):
    T = rep16.traj.ts.shape[0]
    assert T == 3001
    for name in THESIS_ESTIMATORS:
        assert rep16.estimate[name].shape == (4, 16, T, 7)
        assert rep16.std[name].shape == (4, 16, T, 7)
        assert rep16.lam[name].shape == (4, 16, T)
        assert rep16.diverged[name].shape == (4, 16)


def test_deterministic_and_not_recompiled(small, caplog):
    with jax.log_compiles(), caplog.at_level(logging.WARNING):
        again = reproduce(**SMALL)
        jax.jit(lambda x: x + 1.0)(1.0)  # a fresh function: proves compiles are captured
    messages = [r.getMessage() for r in caplog.records if "Compiling" in r.getMessage()]
    assert any("<lambda>" in m for m in messages), messages
    assert not [m for m in messages if "_estimate_grid" in m], messages
    for field in ("estimate", "std", "lam", "diverged"):
        for name in THESIS_ESTIMATORS:
            a, b = np.asarray(getattr(small, field)[name]), np.asarray(getattr(again, field)[name])
            assert np.array_equal(a, b, equal_nan=True), (field, name)
    assert summarize(small) == summarize(again)


def test_seed_i_is_the_same_run_in_any_batch(small, rep16):
    """Seed i draws key(i) whatever the batch: the 2-seed run is a sub-batch of the 16-seed.

    Not bitwise: a different batch size vectorises differently, and the first updates from
    P0 = 1e6 I amplify round-off (to ~1e-4 relative in the early force estimates). The
    thesis' plain ND filter is left out: it diverges, and where is round-off sensitive."""
    truth = truth_of(small.traj)
    mask = window_mask(small.traj.ts, WINDOW)
    per_run = jax.vmap(jax.vmap(lambda est: rmse(est, truth, mask)))
    for name in ("kinematic", "ls", "nd"):
        sub = (np.array([0, 3])[:, None], np.arange(2)[None, :])  # e = 0.1, 1; seeds 0, 1
        big = np.asarray(rep16.estimate[name])[sub]
        assert np.array_equal(
            np.asarray(small.diverged[name]), np.asarray(rep16.diverged[name])[sub]
        )
        a, b = np.asarray(per_run(small.estimate[name])), np.asarray(per_run(big))
        np.testing.assert_allclose(a, b, rtol=1e-6)


def test_errors():
    with pytest.raises(ValueError, match="seeds must be >= 1, got 0"):
        reproduce(seeds=0)
    with pytest.raises(ValueError, match="offsets must not be empty"):
        reproduce(offsets=())
    with pytest.raises(ValueError, match="mode must be one of"):
        reproduce(mode="discrete")
    with pytest.raises(ValueError, match="continuous options were given but mode is"):
        reproduce(continuous=ContinuousOptions())
    with pytest.raises(ValueError, match="form must be one of"):
        ContinuousOptions(form="sqrt")
    with pytest.raises(ValueError, match="rtol must be > 0"):
        ContinuousOptions(rtol=0.0)


def test_step_statistics_need_continuous_mode(small):
    with pytest.raises(ValueError, match="only for a mode='continuous' reproduction"):
        step_statistics(small)


def test_default_nd_starts_from_the_thesis_prior_with_a_physical_suspension_prior():
    # The thesis' P0 = 1e6 on vx, vy, r, the wheel speeds and lambda; the suspension states
    # get the variance of a car driving normally (docs/model.md, "Honest uncertainty"), and
    # the bounds and the split start stay.
    from vke_jax import BurckhardtParams, ThesisManeuver, VehicleParams, simulate
    from vke_jax.estimators import DEFAULT_ND_OPTIONS, DEFAULT_ND_SUSPENSION_P0
    from vke_jax.filters.models.nonlinear_deterministic import nd_initial_state

    nd = get_estimator("nd")
    traj = simulate(VehicleParams(), BurckhardtParams(), ThesisManeuver(), rate=100.0,
                    duration=0.1)  # fmt: skip
    _, P0 = nd.offset_prior(0.5, traj)
    names = nd.model.state_names
    suspension = [names.index(n) for n in ("z_s", "z_s_dot", "theta", "theta_dot")]
    expected = np.full(len(names), 1e6)
    expected[suspension] = DEFAULT_ND_SUSPENSION_P0
    np.testing.assert_array_equal(np.asarray(P0), np.diag(expected))
    assert DEFAULT_ND_SUSPENSION_P0 == 1e-3 and DEFAULT_ND_OPTIONS.constrain
    _, P0 = get_estimator("nd_inputs").offset_prior(0.5, traj)  # the previous default's
    np.testing.assert_array_equal(np.asarray(P0), np.asarray(nd_initial_state(0.5)[1]))


def test_offsets_are_checked_before_any_work():
    with pytest.raises(ValueError, match="offsets contain NaN or inf"):
        reproduce(offsets=(0.1, float("nan")))
    with pytest.raises(ValueError, match="offsets contain NaN or inf"):
        reproduce(offsets=(float("inf"),))
    with pytest.raises(ValueError, match=r"offset e = 30 in run 1 puts the filters' initial"):
        reproduce(offsets=(0.5, 30.0))


def test_forward_runs_are_the_same_program_without_the_checkpoints():
    """`reproduce` and the tuning's held-out runs trace the estimators `for_forward_runs`:
    nothing differentiates them, so `jax.checkpoint` only cost tracing time. The lowered
    program must be the same, op for op (hence the same numbers and cache entry)."""
    from vke_jax.estimators import for_forward_runs
    from vke_jax.vehicle.maneuvers import ThesisManeuver
    from vke_jax.vehicle.params import BurckhardtParams, VehicleParams
    from vke_jax.vehicle.plant import simulate
    from vke_jax.vehicle.sensors import sample_sensors_per_seed
    from vke_jax.workflows import reproduction

    traj = simulate(VehicleParams(), BurckhardtParams(), ThesisManeuver(), rate=100.0,
                    duration=0.3)  # fmt: skip
    e = jax.numpy.asarray([0.5])
    z = sample_sensors_per_seed(traj, jax.vmap(jax.random.key)(jax.numpy.arange(2)))
    checkpointed = tuple(get_estimator(n).at_interval(0.01) for n in ("kinematic", "ls"))
    forward = tuple(for_forward_runs(est) for est in checkpointed)
    assert checkpointed[1].options.checkpoint and not forward[1].options.checkpoint
    assert forward[0] is checkpointed[0]  # no filter options: as it was

    def program(estimators):
        return reproduction._program.lower(traj, e, z, estimators, None).as_text()

    def jaxpr(est):
        z = jax.numpy.zeros((traj.ts.shape[0], 5))
        return str(jax.make_jaxpr(lambda z: est.run_record(traj, z, 0.5).estimate)(z))

    assert program(forward) == program(checkpointed)
    assert "remat" in jaxpr(checkpointed[1]) and "remat" not in jaxpr(forward[1])  # jax.checkpoint
