"""Estimators as objects (issue 14): the registry, and an estimator defined here, outside the
package, run through every workflow (Monte Carlo, the reproduction, log estimation, one
tuning step) with no edit to the package.

Short records at 200 Hz keep the compiled programs small."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vke_jax as vk
from vke_jax.cli import main
from vke_jax.estimators import DEFAULT_ND_OPTIONS, FilterEstimator, default_nd_model
from vke_jax.workflows.logs import estimate
from vke_jax.workflows.montecarlo import monte_carlo
from vke_jax.workflows.reproduction import reproduce, summarize
from vke_jax.workflows.tuning import TuningBatch, fit, make_loss, preset_trainables

RATE, DURATION = 200.0, 2.0
CLI_DURATION = 3.0  # `vke reproduce` runs the thesis manoeuvre's 3 s

# The user's estimator: the ND filter with a slower lambda random walk, under its own name.
SLOW_LAMBDA = FilterEstimator(
    name="nd_slow_lambda", label="ND EKF, q_lambda = 1e-4", color="tab:red",
    model=default_nd_model(q_lambda=1e-4), options=DEFAULT_ND_OPTIONS,
)  # fmt: skip


@pytest.fixture(scope="module")
def registered():
    vk.register_estimator(SLOW_LAMBDA, replace=True)
    return SLOW_LAMBDA


@pytest.fixture(scope="module")
def record():
    traj = vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), vk.ThesisManeuver(),
                       rate=RATE, duration=DURATION)  # fmt: skip
    return traj, vk.sample_sensors(traj, key=jax.random.key(0))


def test_registry_names_and_errors(registered):
    names = vk.estimator_names()
    assert names[:6] == ("kinematic", "ls", "nd", "nd_thesis", "nd_inputs", "nd_static")
    assert "nd_slow_lambda" in names
    assert vk.get_estimator("nd_slow_lambda") is SLOW_LAMBDA
    assert vk.get_estimator(SLOW_LAMBDA) is SLOW_LAMBDA
    with pytest.raises(ValueError, match=r"unknown estimator\(s\) \['ukf'\]"):
        vk.get_estimator("ukf")
    with pytest.raises(ValueError, match="is registered already"):
        vk.register_estimator(SLOW_LAMBDA.replace(label="another"))
    with pytest.raises(ValueError, match="non-empty word without commas"):
        vk.register_estimator(SLOW_LAMBDA.replace(name="a,b"))


def test_what_an_estimator_knows():
    nd, ls, kin = (vk.get_estimator(n) for n in ("nd", "ls", "kinematic"))
    assert nd.signal_names == ("delta", "omega_f", "omega_r", "r", "ax", "ay")
    assert ls.signal_names == ("delta", "Tb", "r", "omega_f", "omega_r", "ax", "ay")
    assert kin.signal_names == ("delta", "omega_f", "omega_r", "r") and kin.model is None
    assert ls.nees_states == (0, 1, 2, 3, 4, 5, 8, 11, 14) and ls.nis_dof == 5
    assert nd.nees_states == tuple(range(12)) and nd.nis_dof == 5 and nd.has_lambda
    inputs = vk.get_estimator("nd_inputs")
    assert inputs.signal_names == nd.signal_names and inputs.nis_dof == 3
    assert inputs.nees_states == tuple(range(8))
    assert kin.reported == ("vx", "vy") and not ls.has_lambda
    assert vk.get_estimator("nd_static").nees_states == (0, 1, 2, 3)


def test_at_interval_gives_the_stiff_wheels_sub_steps_of_at_most_1_ms():
    nd, ls = vk.get_estimator("nd"), vk.get_estimator("ls")
    assert nd.model.max_step == 1e-3 and ls.model.max_step is None
    assert nd.at_interval(1e-3) is nd and nd.options.substeps == 1
    assert nd.at_interval(1.0 / RATE).options.substeps == 5
    assert nd.at_interval(0.01).options.substeps == 10
    assert nd.at_interval(0.0101).options.substeps == 11
    assert nd.at_interval(float("nan")) is nd and ls.at_interval(0.01) is ls
    smoothed = vk.get_estimator("nd_rts").at_interval(0.01)
    assert smoothed.filter.options.substeps == 10 and smoothed.name == "nd_rts"
    assert vk.get_estimator("kinematic").at_interval(0.01).name == "kinematic"


def test_the_thesis_priors_by_state_name(record):
    traj, _ = record
    nd, ls = vk.get_estimator("nd_inputs"), vk.get_estimator("ls")
    for est, reference in ((nd, vk.nd_initial_state(0.3, vx0=traj.states[0, 0])),
                           (ls, vk.ls_initial_state(0.3, vx0=traj.states[0, 0],
                                                    omega_f0=traj.states[0, 3],
                                                    omega_r0=traj.states[0, 4]))):  # fmt: skip
        x0, P0 = est.offset_prior(0.3, traj)
        np.testing.assert_array_equal(np.asarray(x0), np.asarray(reference[0]))
        np.testing.assert_array_equal(np.asarray(P0), np.asarray(reference[1]))


def test_user_estimator_in_monte_carlo(registered):
    result = monte_carlo([0.3, 0.5], estimators=("nd", registered), rate=RATE,
                         duration=DURATION, progress=False)  # fmt: skip
    summary = result.summary()
    assert list(summary) == ["nd", "nd_slow_lambda"]
    mine = summary["nd_slow_lambda"]
    assert mine["diverged"] == 0 and mine["nees_dof"] == 12 and mine["nis_dof"] == 5
    assert all(np.isfinite(v) for v in mine["rmse_mean"].values())
    assert mine["rmse_mean"] != summary["nd"]["rmse_mean"]  # another filter, other numbers


def test_user_estimator_in_the_reproduction(registered):
    # The size of `test_cli_runs_registered_estimators` (the CLI's 3 s): one compiled
    # program of the user's estimator serves both.
    rep = reproduce(estimators=("kinematic", registered), seeds=1, offsets=(0.5,), rate=RATE,
                    duration=CLI_DURATION)  # fmt: skip
    rows = summarize(rep)
    assert [r["estimator"] for r in rows] == ["kinematic", "nd_slow_lambda"]
    assert rows[1]["diverged"] == 0 and set(rows[1]["rmse"]) == set(vk.ESTIMATE_NAMES)
    assert rep.lam["nd_slow_lambda"].shape == (1, 1, int(RATE * CLI_DURATION) + 1)


def test_user_estimator_on_a_log(registered, record):
    traj, z = record
    log = {"t": np.asarray(traj.ts), "delta": np.asarray(traj.inputs[:, 0]),
           **{n: np.asarray(z[:, i]) for i, n in enumerate(vk.SENSOR_NAMES)}}  # fmt: skip
    out = estimate(log, estimator=registered, chunk_size=150)
    assert out.diverged_row is None
    assert out.columns[-3:] == ("lam", "lam_std", "fit_ok")
    assert np.all(np.isfinite(out.column("vx"))) and np.all(out.column("lam_std") > 0)
    by_name = estimate(log, filter="nd_slow_lambda", chunk_size=150)
    np.testing.assert_array_equal(by_name.table, out.table)


def test_one_tuning_step_of_the_user_estimator(registered, record):
    traj, z = record
    batch = TuningBatch(traj, z[None], jnp.full((1,), 0.5))
    trainables = preset_trainables(registered, ["lambda-noise"])
    loss = make_loss("rmse", registered, quantities=("vx", "vy"))
    # Forward mode (one tangent): the same `fit` of the user's estimator, in a program that
    # compiles in a fraction of the reverse one's time. The ND reverse-mode gradient is
    # checked against central differences in test_fitting.
    result = fit(registered.model, trainables, loss, batch, steps=1, progress=False,
                 gradient="forward")  # fmt: skip
    assert result.ok and result.steps == 1 and np.isfinite(result.final_loss)
    lam = trainables[0].index  # lambda's diagonal entry of Q
    assert float(result.params.Q[lam]) != float(registered.model.Q[lam])  # it moved


def test_tree_at_on_a_registered_estimator_is_an_estimator(record):
    traj, z = record
    nd = vk.get_estimator("nd")
    stiff = eqx.tree_at(lambda est: est.model.tire.c2, nd, 40.0)
    a = jax.jit(lambda: nd.run_record(traj, z, 0.5))()
    b = jax.jit(lambda: stiff.run_record(traj, z, 0.5))()
    assert not bool(b.diverged) and stiff.name == "nd"
    assert not np.allclose(np.asarray(a.estimate), np.asarray(b.estimate))


def test_cli_runs_registered_estimators(tmp_path, registered):
    args = ["reproduce", "--estimators", "nd_static,nd_slow_lambda", "--seeds", "1",
            "--offsets", "0.5", "--rate", str(RATE), "--no-figures",
            "--out", str(tmp_path)]  # fmt: skip
    assert main(args) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [r["estimator"] for r in summary["results"]] == ["nd_static", "nd_slow_lambda"]
    assert main(["reproduce", "--estimators", "nd,ukf", "--out", str(tmp_path)]) == 2


def test_import_does_not_start_the_backend():
    """Importing the package (registry included) and building the CLI's parser leave JAX's
    backend unstarted, so that `vke montecarlo --devices K` can still set the CPU device count."""
    import subprocess
    import sys

    code = ("import vke_jax, vke_jax.cli; vke_jax.cli.build_parser(); "
            "from jax._src import xla_bridge; "
            "print(xla_bridge.backends_are_initialized())")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out


def test_a_record_of_the_wrong_width_is_refused(record):
    # The package's own check (ValueError), or jaxtyping's on the (T, 5) annotation when the
    # runtime type checking of the test suite gets there first (a TypeError).
    traj, z = record
    message = r"sensor record z must have shape \(T, 5\)|Expected type: .*T 5"
    with pytest.raises((ValueError, TypeError), match=message):
        vk.get_estimator("nd").run_record(traj, z[:, :4], 0.5)
    with pytest.raises((ValueError, TypeError), match=message):
        jax.jit(lambda zz: vk.run_nd(traj, zz, 0.5))(z[:, :4])
    from vke_jax.filters.models._record import sensor_record

    with pytest.raises(ValueError, match=r"sensor record z must have shape \(T, 5\)"):
        sensor_record(traj.inputs[:, 0], None, z[:, :4])


def test_a_package_estimator_first_built_inside_a_trace_works_in_the_next_trace():
    # A first call of a package factory under jit must not cache that trace's tracers.
    from vke_jax.estimators._base import estimator_factory

    factory = estimator_factory(lambda: vk.LinearStochasticModel(Q=0.2))
    first = jax.jit(lambda x: x + factory().Q.sum())(1.0)
    second = jax.jit(lambda x: x * factory().Q.sum())(2.0)
    assert float(first) == pytest.approx(1.0 + 0.2 * 17) and float(second) == pytest.approx(6.8)
    assert not isinstance(factory().Q, jax.core.Tracer)
