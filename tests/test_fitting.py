"""Tuning through the filter: transforms, gradients vs finite differences, the LS demo, errors."""

import dataclasses
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import vke_jax as vk
from vke_jax.evaluation.metrics import friction_curve_error, rmse, window_mask
from vke_jax.vehicle.sensors import sample_sensors_per_seed
from vke_jax.workflows.tuning import (
    ROBUST_ND_NLL,
    Trainable,
    TuningBatch,
    apply_unconstrained,
    fit,
    fit_in_background,
    initial_unconstrained,
    make_loss,
    preset_trainables,
    scale_tire_to_unit_c1,
    smoothing_width,
    student_t_nll,
)
from vke_jax.workflows.tuning.transforms import _forward, _inverse


def _batch(traj, seeds, e=0.5):
    keys = jax.vmap(jax.random.key)(jnp.asarray(seeds))
    z = sample_sensors_per_seed(traj, keys)
    return TuningBatch(traj, z, jnp.full((len(seeds),), e))


@pytest.fixture(scope="module")
def short_traj():
    return vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), vk.ThesisManeuver(),
                       rate=200.0, duration=0.4)  # fmt: skip


@pytest.fixture(scope="module")
def thesis_traj_250():
    return vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), vk.ThesisManeuver(), rate=250.0)


@pytest.mark.parametrize("transform", ["exp", "softplus", "identity", "diag_exp", "cholesky"])
def test_transforms_round_trip(transform):
    if transform in ("diag_exp", "cholesky"):
        a = np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.1], [0.0, 0.1, 0.5]])
        value = a if transform == "cholesky" else np.diag(np.diag(a))
    else:
        value = np.array([0.2, 3.0])
    back = _forward(transform, _inverse(transform, value))
    np.testing.assert_allclose(back, value, rtol=1e-12, atol=1e-14)


def test_unknown_transform_and_missing_leaf():
    with pytest.raises(ValueError, match="unknown transform"):
        _forward("square", jnp.ones(2))
    model = vk.LinearStochasticModel()
    with pytest.raises(ValueError, match="does not exist"):
        initial_unconstrained(model, [Trainable("c2", lambda m: m.tire.c2, "exp")])
    with pytest.raises(ValueError, match="outside the range"):
        initial_unconstrained(model, [Trainable("neg", lambda m: m.Q - 1.0, "exp")])


def _central_difference(f, theta, name, index, h):
    """Richardson-extrapolated central difference, O(h^4). The filter losses have large
    third derivatives (a plain O(h^2) difference is not accurate to 1e-5) and, with the
    P0 = 1e6 start, round-off noise near 1e-10 (so h cannot be tiny): h = 1e-2 in the
    log-parameters with extrapolation is accurate to ~1e-8 for the noise parameters, while
    the Burckhardt c2 needs h ~ 1e-3."""

    def shifted(delta):
        th = dict(theta)
        th[name] = theta[name].at[index].add(delta)
        return f(th)

    def central(step):
        return (shifted(step) - shifted(-step)) / (2 * step)

    return (4 * central(h / 2) - central(h)) / 3


@pytest.mark.parametrize(
    "kind, filter_kind, targets",
    [("rmse", "ls", ("q",)), ("nll", "ls", ("r",)), ("nees", "ls", ("q",)),
     ("nll", "nd", ("burckhardt",))],
)  # fmt: skip
def test_gradients_agree_with_central_differences(short_traj, kind, filter_kind, targets):
    model = vk.LinearStochasticModel() if filter_kind == "ls" else vk.default_nd_model()
    trainables = preset_trainables(filter_kind, targets)
    batch = _batch(short_traj, [0, 1])
    loss = make_loss(kind, filter_kind, window=(0.1, 0.4))
    theta = initial_unconstrained(model, trainables)

    @jax.jit
    def f(th):
        return loss(apply_unconstrained(model, trainables, th), batch)

    grads = jax.grad(f)(theta)
    name = trainables[0].name
    g = np.asarray(grads[name]).ravel()
    for flat in np.argsort(-np.abs(g))[:2]:  # the two most sensitive entries
        index = np.unravel_index(flat, np.shape(theta[name]))
        if filter_kind == "ls":
            # Reverse mode (through the checkpointed scan) against forward mode: exact. (For
            # ND the forward-mode program costs ~50 s more compile in CI; the differences
            # below check it.)
            tangent = jax.tree.map(jnp.zeros_like, theta)
            tangent[name] = tangent[name].at[index].set(1.0)
            forward = float(jax.jvp(f, (theta,), (tangent,))[1])
            assert abs(g[flat] - forward) <= 1e-8 * abs(forward) + 1e-12
        # Against finite differences: the best of a few steps (see _central_difference).
        fd = [float(_central_difference(f, theta, name, index, h)) for h in (1e-2, 3e-3, 1e-3)]
        error = min(abs(g[flat] - d) for d in fd)
        assert error <= 1e-5 * abs(g[flat]) + 1e-9, (name, index, g[flat], fd)


def test_ls_q_tuning_cuts_held_out_force_error(thesis_traj_250):
    """Demonstration 1 at a small size: 2+2 seeds at 250 Hz, 30 Adam steps."""
    traj = thesis_traj_250
    train, test = _batch(traj, [0, 1]), _batch(traj, [100, 101])
    model = vk.LinearStochasticModel()
    result = fit(model, preset_trainables("ls", ["q"]), make_loss("rmse", "ls"), train,
                 learning_rate=0.3, steps=30, progress=False)  # fmt: skip
    assert result.ok and result.steps == 30
    assert result.history["loss"][-1] < 0.2 * result.history["loss"][0]

    mask = window_mask(traj.ts, (0.5, 3.0))

    @jax.jit
    def held_out(m):
        est = jax.vmap(lambda z, e: vk.run_ls(traj, z, e, model=m).estimate)(test.z, test.e)
        return jax.vmap(lambda x: rmse(x, vk.truth_of(traj), mask))(est).mean(axis=0)

    before, after = np.asarray(held_out(model)), np.asarray(held_out(result.params))
    force_before = np.sqrt(np.mean(before[3:] ** 2))
    force_after = np.sqrt(np.mean(after[3:] ** 2))
    assert force_after < force_before / 3, (force_before, force_after)
    assert np.all(after[:2] <= before[:2] * 1.02), (before[:2], after[:2])


def test_non_finite_loss_stops_and_keeps_last_good():
    params = {"a": jnp.array(1.0)}
    trainables = [Trainable("a", lambda p: p["a"], "identity")]

    def loss(p, batch):
        a = p["a"]
        return (a - 3.0) ** 2 + jnp.where(a > 1.5, jnp.nan, 0.0)

    result = fit(params, trainables, loss, None, learning_rate=0.3, steps=50, progress=False)
    assert not result.ok
    assert "not finite" in result.message
    assert float(result.params["a"]) <= 1.5
    assert np.isfinite(result.final_loss)


def test_fit_in_background_gives_the_fit_and_checks_arguments_at_once():
    params = {"a": jnp.array(1.0)}
    trainables = [Trainable("a", lambda p: p["a"], "identity")]

    def loss(p, batch):
        return (p["a"] - 3.0) ** 2

    job = fit_in_background(params, trainables, loss, None, learning_rate=0.3, steps=20)
    here = fit(params, trainables, loss, None, learning_rate=0.3, steps=20, progress=False)
    there = job.result(timeout=120)
    assert there.steps == here.steps == 20
    np.testing.assert_array_equal(there.history["loss"], here.history["loss"])
    assert float(there.params["a"]) == float(here.params["a"])
    # Bad arguments fail in the caller's thread, before any work starts.
    with pytest.raises(ValueError, match="learning rate must be > 0"):
        fit_in_background(params, trainables, loss, None, learning_rate=-1.0)
    with pytest.raises(ValueError, match="every trainable is frozen"):
        fit_in_background(params, trainables, loss, None, frozen=("a",))
    with pytest.raises(TypeError, match="stepz"):
        fit_in_background(params, trainables, loss, None, stepz=3)


def test_bad_arguments():
    params = {"a": jnp.array(1.0)}
    trainables = [Trainable("a", lambda p: p["a"], "identity")]

    def loss(p, batch):
        return p["a"] ** 2

    with pytest.raises(ValueError, match="learning rate must be > 0"):
        fit(params, trainables, loss, None, learning_rate=0.0, progress=False)
    with pytest.raises(ValueError, match="training set is empty"):
        fit(params, trainables, loss, SimpleNamespace(z=jnp.zeros((0, 3, 5))), progress=False)
    with pytest.raises(ValueError, match="needs the ND filter"):
        preset_trainables("ls", ["burckhardt"])
    with pytest.raises(ValueError, match="loss must be"):
        make_loss("mae", "ls")
    with pytest.raises(ValueError, match="dof is for the 'nll' loss"):
        make_loss("rmse", "nd", dof=5.0)
    with pytest.raises(ValueError, match="must be finite and > 0"):
        make_loss("nll", "nd", dof=0.0)
    with pytest.raises(ValueError, match="the LS filter measures them"):
        make_loss("nll", "ls", wheel_speed_smoothing=9)
    with pytest.raises(ValueError, match="odd positive"):
        make_loss("nll", "nd_inputs", wheel_speed_smoothing=8)
    with pytest.raises(ValueError, match="the ND filter measures them"):
        make_loss("nll", "nd", wheel_speed_smoothing=9)  # nd: wheel speeds are states


def test_student_t_nll_limits():
    # Three samples: an ordinary one (NIS 3), an outlier (NIS 100) and one with nothing
    # measured, each with log det S = -6 over m = 3 entries (none for the last).
    nis = jnp.array([3.0, 100.0, 0.0])
    m = jnp.array([3, 3, 0])
    logdet = jnp.array([-6.0, -6.0, 0.0])
    loglik = -0.5 * (nis + logdet + m.astype(float) * jnp.log(2 * jnp.pi))
    result = SimpleNamespace(loglik=loglik, nis=nis, num_measured=m)
    assert np.allclose(student_t_nll(result, 1e8), -loglik, atol=1e-6)
    robust = np.asarray(student_t_nll(result, 5.0))
    assert robust[2] == 0.0
    # The outlier costs far less than under the Gaussian (its NIS/2 = 50 becomes ~ 11).
    assert robust[1] - robust[0] < 0.3 * float(-loglik[1] + loglik[0])


def test_smoothing_width_is_odd_and_scales_with_rate():
    assert smoothing_width(0.036, 250.0) == 9 and smoothing_width(0.036, 1000.0) == 37
    assert smoothing_width(0.0, 1000.0) == 1
    with pytest.raises(ValueError, match="positive rate"):
        smoothing_width(0.036, 0.0)


def test_with_unit_c1_keeps_the_shape():
    tire = vk.BurckhardtParams(c1=0.8, c2=20.0, c3=0.3)
    unit = tire.with_unit_c1()
    assert float(unit.c1) == 1.0 and float(unit.c2) == 20.0 and np.isclose(float(unit.c3), 0.375)
    assert friction_curve_error(unit, tire) < 1e-12


def test_early_stopping():
    params = {"a": jnp.array(1.0)}
    trainables = [Trainable("a", lambda p: p["a"], "identity")]
    result = fit(params, trainables, lambda p, b: jnp.asarray(1.0) + 0.0 * p["a"], None,
                 steps=50, patience=3, progress=False)  # fmt: skip
    assert result.steps == 4 and "early" in result.message


def test_forward_mode_gradient_matches_reverse():
    params = {"a": jnp.array(2.0), "Q": jnp.diag(jnp.array([0.5, 2.0]))}
    trainables = (Trainable("a", lambda p: p["a"], "softplus"),
                  Trainable("Q", lambda p: p["Q"], "diag_exp"))  # fmt: skip

    def loss(p, batch):
        return jnp.sin(p["a"]) * jnp.sum(jnp.log(jnp.diagonal(p["Q"])) ** 2) + p["Q"][1, 1]

    runs = [fit(params, trainables, loss, None, learning_rate=0.1, steps=5, gradient=mode,
                progress=False) for mode in ("reverse", "forward")]  # fmt: skip
    np.testing.assert_allclose(runs[1].history["grad_norm"], runs[0].history["grad_norm"],
                               rtol=1e-12)  # fmt: skip
    np.testing.assert_allclose(runs[1].history["loss"], runs[0].history["loss"], rtol=1e-12)
    with pytest.raises(ValueError, match="gradient must be 'reverse' or 'forward'"):
        fit(params, trainables, loss, None, gradient="central", progress=False)


def test_frozen_trainables_stay_and_share_the_compiled_gradient():
    from vke_jax.workflows.tuning import fitting

    params = {"a": 2.0, "b": jnp.array(3.0)}  # a Python float leaf, as from eqx.tree_at
    trainables = (Trainable("a", lambda p: p["a"], "identity"),
                  Trainable("b", lambda p: p["b"], "identity"))  # fmt: skip

    def loss(p, batch):
        return (p["a"] - 1.0) ** 2 + (p["b"] - 1.0) ** 2

    only_b = fit(params, trainables, loss, None, learning_rate=0.1, steps=30, frozen=("a",),
                 progress=False)  # fmt: skip
    assert float(only_b.params["a"]) == 2.0 and float(only_b.params["b"]) < 2.5
    np.testing.assert_array_equal(only_b.history["a"], 2.0)
    traced = fitting._value_and_grad.jitted._cached._cache_size()
    only_a = fit(params, trainables, loss, None, learning_rate=0.1, steps=30, frozen=("b",),
                 progress=False)  # fmt: skip
    assert float(only_a.params["b"]) == 3.0 and float(only_a.params["a"]) < 1.5
    assert fitting._value_and_grad.jitted._cached._cache_size() == traced  # no new trace
    with pytest.raises(ValueError, match=r"frozen names \['c'\] are not trainables"):
        fit(params, trainables, loss, None, frozen=("c",), progress=False)
    with pytest.raises(ValueError, match="every trainable is frozen"):
        fit(params, trainables, loss, None, frozen=("a", "b"), progress=False)


def test_held_entries_stay_exactly_while_the_rest_is_tuned():
    params = {"Q": jnp.diag(jnp.array([4.0, 4.0, 4.0]))}
    trainables = (Trainable("Q", lambda p: p["Q"], "diag_exp"),)

    def loss(p, batch):
        return jnp.sum((jnp.diagonal(p["Q"]) - 1.0) ** 2)

    mask = np.array([False, True, False])
    result = fit(params, trainables, loss, None, learning_rate=0.1, steps=20, held={"Q": mask},
                 progress=False)  # fmt: skip
    diagonal = np.diagonal(np.asarray(result.params["Q"]))
    # Held to the log-transform's rounding.
    assert abs(diagonal[1] - 4.0) < 1e-14 and np.all(diagonal[[0, 2]] < 3.0)
    np.testing.assert_allclose(result.history["Q"][:, 1, 1], 4.0, rtol=1e-15)
    # Also with an optimiser whose update does not vanish with the gradient.
    decayed = fit(params, trainables, loss, None, optimizer=optax.adamw(0.1, weight_decay=0.5),
                  steps=20, held={"Q": mask}, progress=False)  # fmt: skip
    assert abs(np.asarray(decayed.params["Q"])[1, 1] - 4.0) < 1e-14
    with pytest.raises(ValueError, match="held entries of 'R', which is not a trainable"):
        fit(params, trainables, loss, None, held={"R": mask}, progress=False)
    with pytest.raises(ValueError, match=r"held mask of 'Q' has shape \(2,\)"):
        fit(params, trainables, loss, None, held={"Q": mask[:2]}, progress=False)


def test_entry_keys_start_and_hold_single_entries():
    from vke_jax.workflows.tuning import held_entries, initial_model

    model = initial_model("nd", ("q",), {"q": 1e-6, "q_vx": 3e-7, "q_tau_f": 2e4,
                                        "r_ax": 0.5})  # fmt: skip
    diagonal = np.diagonal(np.asarray(model.Q))
    assert diagonal[0] == 3e-7 and diagonal[10] == 2e4 and diagonal[1] == 1e-6
    assert float(model.R[3, 3]) == 0.5
    masks = held_entries("ls", ("q", "r"), ("q_Fxf_dd", "r_ax"))
    assert masks["Q"].nonzero()[0].tolist() == [7] and masks["R"].nonzero()[0].tolist() == [3]
    with pytest.raises(ValueError, match="--init q_tau_f: ls's design model has no such "
                       "entry; a q_<state> key is one of q_vx, q_vy"):  # fmt: skip
        initial_model("ls", ("q",), {"q_tau_f": 1.0})
    with pytest.raises(ValueError, match="--hold r_ax holds an entry of R, which is not tuned"):
        held_entries("nd", ("q",), ("r_ax",))
    with pytest.raises(ValueError, match="--hold holds every diagonal entry of R"):
        held_entries("nd", ("r",), tuple(f"r_{n}" for n in ("omega_f", "omega_r", "r", "ax",
                                                            "ay")))  # fmt: skip
    with pytest.raises(ValueError, match="--hold tau_f: name a diagonal entry as q_<state>"):
        held_entries("nd", ("q",), ("tau_f",))


def test_friction_curve_error_sees_only_the_shape():
    true = vk.BurckhardtParams()
    same_shape = vk.BurckhardtParams(c1=0.8, c2=26.0, c3=0.2)  # c1 and c3 scaled alike
    assert friction_curve_error(true, true) == 0.0
    assert friction_curve_error(same_shape, true) < 1e-12
    assert 0.05 < friction_curve_error(vk.BurckhardtParams(c1=1.0, c2=38.4, c3=0.032), true)


@pytest.mark.slow
def test_nd_burckhardt_shape_recovered_by_nll(thesis_traj_250):
    """Demonstration 2 at a small size: from c1=0.8, c2=20, c3=0.3 (scaled to c1 = 1, as
    `vke tune` does), the robust NLL alone (no truth) recovers the curve's shape. On
    `nd_inputs`, the ND filter with wheel-speed inputs, as in notebook 03: the robust NLL
    averages the measured wheel speeds, which the default `nd` carries as states."""
    import equinox as eqx

    from vke_jax.estimators import input_nd_model
    from vke_jax.workflows.tuning import held_out_rmse

    traj = thesis_traj_250
    train, test = _batch(traj, [0, 1]), _batch(traj, [1000, 1001])
    model = input_nd_model()
    wrong = eqx.tree_at(lambda m: m.tire, model, vk.BurckhardtParams(0.8, 20.0, 0.3))
    start = scale_tire_to_unit_c1(wrong)
    loss = make_loss("nll", "nd_inputs", dof=ROBUST_ND_NLL["dof"],
                     wheel_speed_smoothing=smoothing_width(0.036, 250.0))  # fmt: skip
    result = fit(start, preset_trainables("nd_inputs", ["burckhardt"]), loss, train,
                 learning_rate=0.1, steps=30, progress=False)  # fmt: skip
    assert result.ok
    tire = result.params.tire
    assert abs(float(tire.c2) - 26.0) < 0.1 * 26.0
    error = friction_curve_error(tire, vk.BurckhardtParams())  # s in [0, 0.3]
    assert error < 0.05 < friction_curve_error(wrong.tire, vk.BurckhardtParams()), error
    tuned = held_out_rmse("nd_inputs", result.params, test)
    true = held_out_rmse("nd_inputs", model, test)
    for q in ("vx", "vy"):
        assert tuned[q] < 1.2 * true[q], (q, tuned[q], true[q])


@pytest.mark.slow
def test_nd_lambda_noise_tuned_by_nll_follows_the_drop_faster(thesis_traj_250):
    """Demonstration 3 at a small size: NLL raises q_lambda; lambda reaches the new level
    after the 0.6 s drop sooner than with the thesis' Q = 0. On `nd_inputs`, as in notebook
    03 (the default `nd` follows a friction change by its jump test instead)."""
    from vke_jax.estimators import input_nd_model
    from vke_jax.evaluation.consistency import friction_recovery_time

    traj = thesis_traj_250
    train, test = _batch(traj, [0, 1]), _batch(traj, [1000, 1001])
    trainables = preset_trainables("nd_inputs", ["lambda-noise"])
    result = fit(input_nd_model(q_lambda=1e-4), trainables, make_loss("nll", "nd_inputs"),
                 train, learning_rate=0.3, steps=20, progress=False)  # fmt: skip
    assert float(result.params.Q[trainables[0].index]) > 10 * 1e-4
    est = vk.get_estimator("nd_inputs")

    def recovery(m):
        run = jax.vmap(lambda z, e: est.replace(model=m).run_record(traj, z, e).lam)
        lam = jax.jit(run)(test.z, test.e)
        return np.array([float(friction_recovery_time(traj.ts, x, traj.lam)) for x in lam])

    tuned, frozen = recovery(result.params), recovery(input_nd_model(q_lambda=0.0))
    assert np.all(np.isfinite(tuned)) and np.all(tuned < np.nan_to_num(frozen, nan=np.inf))


def test_presets_follow_the_model_not_the_name():
    from vke_jax.workflows.tuning import initial_model

    nd = preset_trainables("nd", ["lambda-noise"])
    static = preset_trainables(vk.get_estimator("nd_static"), ["burckhardt", "lambda-noise"])
    assert nd[0].index == (9, 9)  # lambda is state 9 of the wheel-speed-state model
    assert preset_trainables("nd_inputs", ["lambda-noise"])[0].index == (7, 7)
    assert [t.name for t in static] == ["c2", "c3", "q_lambda"] and static[2].index == (3, 3)
    model = initial_model("nd_static", ("lambda-noise",), {"q_lambda": 1e-4, "c2": 20.0})
    assert float(model.Q[3, 3]) == 1e-4 and float(model.tire.c2) == 20.0
    # "q" on a model with zero diagonal entries: raised to 1e-8 for the log-parametrisation.
    q_start = initial_model("nd_inputs", ("q",), {})
    assert float(jnp.min(jnp.diagonal(q_start.Q))) == 1e-8
    with pytest.raises(ValueError, match="needs the ND filter"):
        preset_trainables("ls", ["lambda-noise"])
    with pytest.raises(ValueError, match="no design model to tune"):
        preset_trainables("kinematic", ["q"])
    with pytest.raises(ValueError, match="no design model to tune"):
        make_loss("rmse", "kinematic")
    with pytest.raises(ValueError, match="unknown estimator.*xx"):
        make_loss("rmse", "xx")
    make_loss("nll", "nd_static", wheel_speed_smoothing=9)  # wheel speeds are its inputs


def test_loss_of_an_estimator_object_and_shared_held_out_program(short_traj):
    from vke_jax.workflows.tuning import batches, held_out_rmse

    ls = vk.get_estimator("ls")
    batch = _batch(short_traj, [0, 1])
    model = vk.LinearStochasticModel(Q=0.05)
    by_name = jax.jit(make_loss("rmse", "ls", window=(0.1, 0.4)))(model, batch)
    by_object = jax.jit(make_loss("rmse", ls, window=(0.1, 0.4)))(model, batch)
    assert float(by_name) == float(by_object)
    # The held-out program is keyed on the estimator: another model reuses it.
    first = held_out_rmse(ls, model, batch, window=(0.1, 0.4))
    size = batches._held_out.jitted._cached._cache_size()
    second = held_out_rmse("ls", vk.LinearStochasticModel(), batch, window=(0.1, 0.4))
    assert batches._held_out.jitted._cached._cache_size() == size
    assert first != second


def test_anees_and_consistency_losses_on_several_manoeuvres(short_traj):
    """The anees loss of one manoeuvre is log(ANEES / n)^2 with the ANEES of `vke
    montecarlo` (full covariance, the states with a truth, over the window); "consistency"
    adds the ANIS's log-ratio, each in units of its tolerance; on stacked batches either is
    the mean over the manoeuvres."""
    from vke_jax.evaluation import consistency
    from vke_jax.workflows.tuning import (
        ANEES_LOG_TOLERANCE,
        ANIS_LOG_TOLERANCE,
        stack_batches,
    )

    steer = vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), vk.StepSteer(), rate=200.0,
                        duration=0.4)  # fmt: skip
    single = [_batch(short_traj, [0, 1]), _batch(steer, [0, 1])]
    model = vk.LinearStochasticModel()
    window = (0.1, 0.4)
    anees_loss = jax.jit(make_loss("anees", "ls", window=window))
    consistency_loss = jax.jit(make_loss("consistency", "ls", window=window))
    ls = vk.get_estimator("ls")
    full = ls.replace(options=dataclasses.replace(ls.options, full_covariance=True))
    index = full.nees_states

    @jax.jit
    def nees_nis(traj, z, e):
        res = full.run_record(traj, z, e).result
        err = res.x[:, np.asarray(index)] - full.truth_states(traj)
        return consistency.nees(err, consistency.select_covariance(res.P, index)), res.nis

    by_hand = []
    for batch in single:
        mask = np.asarray(window_mask(batch.traj.ts, window))
        runs = [nees_nis(batch.traj, z, e) for z, e in zip(batch.z, batch.e, strict=True)]
        state = np.log(np.mean([np.asarray(n)[mask].mean() for n, _ in runs]) / len(index))
        signals = np.log(np.mean([np.asarray(m)[mask].mean() for _, m in runs]) / 5)
        both = (state / ANEES_LOG_TOLERANCE) ** 2 + (signals / ANIS_LOG_TOLERANCE) ** 2
        by_hand.append((state**2, both))
        assert np.isclose(float(anees_loss(model, batch)), state**2, rtol=1e-9)
    stacked = stack_batches(single)
    assert stacked.maneuvers == 2 and stacked.part(1).z.shape == single[1].z.shape
    expected = np.mean(by_hand, axis=0)
    assert np.isclose(float(anees_loss(model, stacked)), expected[0], rtol=1e-9)
    assert np.isclose(float(consistency_loss(model, stacked)), expected[1], rtol=1e-9)
    with pytest.raises(ValueError, match="differ in shape"):
        stack_batches([single[0], _batch(steer, [0, 1, 2])])
    with pytest.raises(ValueError, match="single"):
        stack_batches([stacked])
    with pytest.raises(ValueError, match="loss must be one of rmse, nll, nees, anees"):
        make_loss("nis", "ls")
