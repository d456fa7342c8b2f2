"""The extended RTS smoother (`filters.smoother`).

On a linear model whose A is nilpotent (A^3 = 0) the filter's discretisation is exact for the
mean and Phi (RK4 and I + A h + (A h)^2/2 both equal exp(A h)), so filterpy's Kalman filter
and `rts_smoother`, fed the filter's own Phi and Qd per interval, are the exact reference.
"""

import dataclasses
import os
import tempfile

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from helpers import tree_allclose
from jax.test_util import check_grads

import vke_jax as vk
from vke_jax.estimators import record_signals
from vke_jax.filters.continuous import ContinuousOptions
from vke_jax.filters.ekf import (
    AbstractDesignModel,
    FilterOptions,
    _run_steps,
    init_state,
    predict,
    predict_with_transition,
    run_filter,
)
from vke_jax.filters.smoother import FilterMoments, smooth_moments
from vke_jax.filters.smoother import smooth as _smooth

TOL = 1e-9
# One compiled program per record shape (eager scans would compile at every call).
smooth = eqx.filter_jit(_smooth)


class Nilpotent(AbstractDesignModel):
    """x_dot = A x + B u + L w with A^3 = 0, z = C x + D u + v; u measured with noise."""

    A: jax.Array
    B: jax.Array
    C: jax.Array
    D: jax.Array
    L: jax.Array
    Q: jax.Array
    R: jax.Array
    Sigma_u: jax.Array | None
    lo: tuple | None = None
    limit: float = np.inf
    discretisation: str = eqx.field(static=True, default="taylor")

    @property
    def state_names(self):
        return ("a", "b", "c")

    @property
    def measurement_names(self):
        return ("za", "zb")

    def dynamics(self, x, u):
        return self.A @ x + self.B @ u

    def measurement(self, x, u):
        return self.C @ x + self.D @ u

    def process_noise(self):
        return self.Q

    def measurement_noise(self):
        return self.R

    def input_noise(self):
        return self.Sigma_u

    def noise_input(self, x, u):
        return self.L

    @property
    def noise_discretisation(self):
        return self.discretisation

    def is_plausible(self, x):
        return jnp.all(jnp.abs(x) < self.limit)

    def state_bounds(self):
        if self.lo is None:
            return None
        return np.asarray(self.lo, float), np.full(3, np.inf)


def nilpotent(**changes):
    values = dict(
        A=[[0.0, 1.0, 0.5], [0.0, 0.0, 2.0], [0.0, 0.0, 0.0]],
        B=[[0.0], [0.5], [1.0]],
        C=[[1.0, 0.0, 0.0], [0.0, 1.0, 0.3]],
        D=[[0.0], [0.2]],
        L=[[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]],
        Q=[[0.3, 0.0], [0.0, 0.1]],
        R=[[0.05, 0.01], [0.01, 0.2]],
        Sigma_u=[[0.4]],
    )
    values.update(changes)
    static = {k: values.pop(k) for k in ("lo", "limit", "discretisation") if k in values}
    arrays = {k: None if v is None else jnp.asarray(v, float) for k, v in values.items()}
    return Nilpotent(**arrays, **static)


X0 = np.array([0.5, -0.2, 0.1])
P0 = np.diag([2.0, 1.0, 0.5]) + 0.1


def records(T=50, *, seed=0, missing_rows=0.2):
    """Non-uniform times, zero input (filterpy's RTS has no input term), missing rows."""
    rng = np.random.default_rng(seed)
    ts = np.concatenate([[0.0], np.cumsum(rng.uniform(0.01, 0.08, T - 1))])
    us = np.zeros((T, 1))
    zs = rng.normal(0.0, 1.0, (T, 2)) + np.sin(ts)[:, None]
    zs[rng.uniform(size=T) < missing_rows] = np.nan
    return ts, us, zs


def filterpy_reference(model, ts, us, zs, substeps):
    """filterpy's Kalman filter and RTS smoother with the core's Phi and Qd per interval."""
    n = len(X0)

    @jax.jit
    @jax.vmap
    def transition(u, dt):
        x = jnp.asarray(X0)  # A, G do not depend on x here
        _, _, Phi = predict_with_transition(model, x, jnp.eye(n), u, dt, substeps=substeps)
        _, Qd = predict(model, x, jnp.zeros((n, n)), u, dt, substeps=substeps)
        return Phi, Qd

    Phi, Qd = transition(jnp.asarray(us[:-1]), jnp.asarray(np.diff(ts)))
    Fs = [np.eye(n), *np.asarray(Phi)]
    Qs = [np.zeros((n, n)), *np.asarray(Qd)]
    C, D, R, S_u = (np.asarray(getattr(model, k)) for k in ("C", "D", "R", "Sigma_u"))
    kf = KalmanFilter(dim_x=n, dim_z=2)
    kf.x, kf.P = X0.copy(), P0.copy()
    kf.H, kf.R = C, R + D @ S_u @ D.T
    z_list = [None if np.isnan(z).any() else z for z in zs]
    means, covs, _, _ = kf.batch_filter(z_list, Fs=Fs, Qs=Qs)
    # The method, whose Fs[k] (like batch_filter's) leads to sample k; the module-level
    # rts_smoother indexes them by the sample they leave.
    xs, Ps, _, _ = kf.rts_smoother(means, covs, Fs, Qs)
    return means, covs, xs, Ps, Fs, Qs


@pytest.mark.parametrize(("substeps", "discretisation"), [(1, "taylor"), (3, "taylor"),
                                                           (2, "midpoint")])  # fmt: skip
def test_linear_model_equals_filterpy_rts_smoother(substeps, discretisation):
    # "midpoint" (the default nd's Qd): the smoother uses the filter's own Qd, whichever.
    model = nilpotent(discretisation=discretisation)
    ts, us, zs = records()
    options = FilterOptions(substeps=substeps, full_covariance=True)
    out = smooth(model, X0, P0, ts, us, zs, options=options)
    means, covs, xs, Ps, Fs, Qs = filterpy_reference(model, ts, us, zs, substeps)
    # The reference is right: its F, Q per step reproduce the core's predicted covariances.
    assert tree_allclose(np.asarray(out.filtered.x), means, TOL, TOL)
    assert tree_allclose(np.asarray(out.filtered.P), covs, TOL, TOL)
    assert tree_allclose(np.asarray(out.smoothed.x), xs, TOL, TOL)
    assert tree_allclose(np.asarray(out.smoothed.P), Ps, TOL, TOL)
    assert not np.allclose(xs, means, atol=1e-3)  # smoothing changed something
    # The filtered result is run_filter's.
    assert tree_allclose(out.filtered, run_filter(model, X0, P0, ts, us, zs, options=options))


def test_smoothed_covariance_is_consistent_on_a_correct_linear_model():
    """Records drawn from the very discrete model the filter runs (its Phi, Qd, R): the
    smoothed errors are as large as the smoothed covariance says (mean NEES ~ n = 3, 3-sigma
    coverage ~ 99.7%), like the filter's, with smaller errors. 400 records of 40 samples."""
    model = nilpotent(Sigma_u=None, discretisation="midpoint")  # a positive semi-definite Qd
    ts, us, _ = records(T=40, missing_rows=0.0, seed=5)
    n, N = len(X0), 400

    @jax.jit
    def discrete(u, dt):
        x = jnp.asarray(X0)
        _, _, Phi = predict_with_transition(model, x, jnp.eye(n), u, dt)
        return Phi, predict(model, x, jnp.zeros((n, n)), u, dt)[1]

    Phi, Qd = jax.vmap(discrete)(jnp.asarray(us[:-1]), jnp.asarray(np.diff(ts)))
    rng = np.random.default_rng(7)
    truth = np.empty((N, 40, n))
    truth[:, 0] = rng.multivariate_normal(X0, P0, N)
    for k in range(39):
        noise = rng.multivariate_normal(np.zeros(n), np.asarray(Qd[k]), N)
        truth[:, k + 1] = truth[:, k] @ np.asarray(Phi[k]).T + noise
    C, R = np.asarray(model.C), np.asarray(model.R)
    zs = truth @ C.T + rng.multivariate_normal(np.zeros(2), R, (N, 40))
    zs[:, [6, 7, 20]] = np.nan  # gaps
    options = FilterOptions(full_covariance=True)
    out = jax.vmap(lambda z: smooth(model, X0, P0, ts, us, z, options=options))(zs)
    for result, label in ((out.smoothed, "smoothed"), (out.filtered, "filtered")):
        err = np.asarray(result.x) - truth
        P = np.asarray(result.P)
        nees = np.einsum("rti,rtij,rtj->rt", err, np.linalg.inv(P), err)
        assert abs(nees.mean() - n) < 0.3, (label, nees.mean())
        z2 = err**2 / np.asarray(result.P_diag)
        assert np.all((z2 <= 9.0).mean(axis=(0, 1)) > 0.99), label
    rmse = {r: np.sqrt(np.mean((np.asarray(getattr(out, r).x) - truth) ** 2, axis=(0, 1)))
            for r in ("smoothed", "filtered")}  # fmt: skip
    assert np.all(rmse["smoothed"] < rmse["filtered"])


def test_chunked_equals_one_pass_and_outputs_follow_the_covariance():
    model = nilpotent()
    ts, us, zs = records(T=37)
    options = FilterOptions(full_covariance=True)
    one = smooth(model, X0, P0, ts, us, zs, options=options)
    for L in (7, 36):
        assert tree_allclose(smooth(model, X0, P0, ts, us, zs, options=options, chunk_size=L),
                             one)  # fmt: skip
    sm = one.smoothed
    assert tree_allclose(sm.outputs, sm.x)  # default outputs: the state
    assert tree_allclose(sm.outputs_std, jnp.sqrt(sm.P_diag))
    assert bool(jnp.all(sm.P_diag <= one.filtered.P_diag + 1e-12))


def test_outputs_after_the_backward_scan_equal_those_in_it():
    """`smooth_moments(outputs_in_scan=False)` (the log path's: the outputs batched over
    time after the scan) gives the scan's numbers, bounds and a divergence included."""
    ts, us, zs = records(T=30, missing_rows=0.2, seed=4)
    zs = zs - 1.5
    zs[22, 0] = 1e4  # diverges there
    model = nilpotent(lo=(0.0, -np.inf, -np.inf), limit=50.0)
    options = FilterOptions(constrain=True, full_covariance=True)
    state = init_state(X0, P0, ts[0], us[0], never=len(ts))
    args = (jnp.asarray(ts), jnp.asarray(us), jnp.asarray(zs))
    final, filtered, prediction = _run_steps(model, state, *args, options, None, transition=True)
    assert int(final.diverged_index) == 22
    moments = FilterMoments(filtered.x, filtered.P, *prediction)

    @jax.jit
    def both(moments):
        return [smooth_moments(model, moments, us, options=options, outputs_in_scan=inside,
                               diverged_index=final.diverged_index)
                for inside in (True, False)]  # fmt: skip

    in_scan, after = both(moments)
    assert tree_allclose(after, in_scan)
    ref = smooth(model, X0, P0, ts, us, zs, options=options).smoothed
    assert tree_allclose(in_scan[1][0], ref.x) and tree_allclose(in_scan[1][4], ref.outputs_std)


def test_missing_samples_equal_removed_samples():
    """Gaps (every entry missing) vs. the record without those rows. Exact because with
    A^3 = 0, A G = 0 (noise on a and c... only where it does not propagate) and a constant
    input, one prediction over two intervals equals two predictions."""
    model = nilpotent(L=[[1.0], [0.0], [0.0]], Q=[[0.3]], Sigma_u=None)
    ts, _, zs = records(T=40, missing_rows=0.0, seed=3)
    us = np.full((40, 1), 0.7)
    zs[5, 1] = np.nan  # a partly missing sample stays in both records
    gaps = np.zeros(40, bool)
    gaps[[3, 4, 11, 20, 21, 22, 39]] = True
    with_gaps = zs.copy()
    with_gaps[gaps] = np.nan
    a = smooth(model, X0, P0, ts, us, with_gaps).smoothed
    b = smooth(model, X0, P0, ts[~gaps], us[~gaps], zs[~gaps]).smoothed
    assert tree_allclose(a.x[~gaps], b.x, 1e-10, 1e-12)
    assert tree_allclose(a.P_diag[~gaps], b.P_diag, 1e-10, 1e-12)


def test_bounds_hold_for_the_smoothed_moments():
    ts, us, zs = records(T=40, missing_rows=0.0, seed=1)
    zs = zs - 2.5  # pushes a below its bound
    lo = (0.0, -np.inf, -np.inf)
    free = smooth(nilpotent(), X0, P0, ts, us, zs).smoothed
    assert float(jnp.min(free.x[:, 0])) < -0.5
    bounded = nilpotent(lo=lo)
    out = smooth(bounded, X0, P0, ts, us, zs, options=FilterOptions(constrain=True))
    assert bool(jnp.all(out.smoothed.x[:, 0] > 0.0))
    assert bool(jnp.all(out.filtered.x[:, 0] > 0.0))
    # A bound far away changes nothing.
    far = smooth(nilpotent(lo=(-1e3, -np.inf, -np.inf)), X0, P0, ts, us, zs,
                 options=FilterOptions(constrain=True)).smoothed  # fmt: skip
    assert tree_allclose(far.x, free.x) and tree_allclose(far.P_diag, free.P_diag)


def test_a_diverged_run_is_smoothed_up_to_the_divergence():
    ts, us, zs = records(T=30, missing_rows=0.0)
    model = nilpotent(limit=50.0)
    bad = zs.copy()
    bad[20, 0] = 1e4  # an absurd sample: the estimate leaves the plausible range there
    out = smooth(model, X0, P0, ts, us, bad)
    sm, filt = out.smoothed, out.filtered
    assert bool(sm.diverged) and int(sm.diverged_index) == 20 == int(filt.diverged_index)
    assert tree_allclose(sm.x[20:], filt.x[20:])  # the filter's held estimate
    head = smooth(model, X0, P0, ts[:20], us[:20], zs[:20]).smoothed
    assert tree_allclose(sm.x[:20], head.x) and tree_allclose(sm.P_diag[:20], head.P_diag)


def test_vmap_over_records_equals_a_loop():
    model = nilpotent()
    data = [records(T=20, seed=s) for s in range(3)]
    zs = np.stack([d[2] for d in data])
    ts, us = data[0][0], data[0][1]
    batch = jax.vmap(lambda z: smooth(model, X0, P0, ts, us, z).smoothed.x)(zs)
    for i in range(3):
        assert tree_allclose(batch[i], smooth(model, X0, P0, ts, us, zs[i]).smoothed.x)


def test_gradient_through_the_smoother_matches_finite_differences():
    ts, us, zs = records(T=25, missing_rows=0.2)
    model = nilpotent()

    def loss(q_scale, r_scale, x0):
        m = eqx.tree_at(lambda m: (m.Q, m.R), model, (model.Q * q_scale, model.R * r_scale))
        out = _smooth(m, x0, P0, ts, us, zs, options=FilterOptions(substeps=2))
        sm = out.smoothed
        return jnp.sum(sm.x**2) + jnp.sum(sm.outputs_std) + jnp.sum(out.filtered.x[:, 0])

    check_grads(jax.jit(loss), (1.2, 0.8, jnp.asarray(X0)), order=1, modes=["rev"],
                atol=1e-6, rtol=1e-6)  # fmt: skip


# ------------------------------------------------------------------ the ND design model


@pytest.fixture(scope="module")
def nd_record():
    traj = vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), vk.ThesisManeuver(),
                       rate=500.0, duration=0.06)  # fmt: skip
    z = vk.sample_sensors(traj, key=jax.random.key(1))
    return traj, z


@pytest.mark.slow  # compiling the gradient of the ND filter + smoother takes minutes
def test_gradient_through_the_nd_smoother_matches_finite_differences(nd_record):
    traj, z = nd_record
    est = vk.get_estimator("nd_rts")
    x0, P0 = est.offset_prior(0.3, traj)
    signals = record_signals(traj, z)
    options = est.options

    @jax.jit
    def loss(scale):
        model = eqx.tree_at(lambda m: m.R, est.model, est.model.R * scale)
        us, zs = est.filter.select_signals(signals)
        out = smooth(model, x0, P0, traj.ts, us, zs, options=options).smoothed
        return jnp.sum(out.outputs[:, 1] ** 2) + jnp.sum(out.outputs_std[:, 0])

    s = 1.3
    grad = float(jax.grad(loss)(s))
    # h = 1e-3: smaller steps drown in the rounding of the P0 = 1e6 start.
    h = 1e-3
    fd = float((loss(s + h) - loss(s - h)) / (2 * h))
    assert np.isfinite(grad) and abs(grad - fd) <= 1e-5 * abs(fd), (grad, fd)


def test_nd_smoother_options_and_estimator_errors(nd_record):
    traj, z = nd_record
    est = vk.get_estimator("nd_rts")
    with pytest.raises(ValueError, match="continuous-discrete"):
        est.run_record(traj, z, 0.1, continuous=ContinuousOptions())
    with pytest.raises(ValueError, match="chunk_size"):
        smooth(est.model, *est.offset_prior(0.1, traj), traj.ts,
               *est.select_signals(record_signals(traj, z)), chunk_size=0)  # fmt: skip
    changed = est.replace(name="x_rts", options=dataclasses.replace(est.options, substeps=2))
    assert changed.name == "x_rts" and changed.filter.options.substeps == 2
    assert changed.filter.name == "nd"


# ------------------------------------------------------------------ logs (vke estimate --smooth)


def _equals_the_one_pass_smoother(out, name, log):
    """Assert that the smoothed estimate columns of `out` (a `LogEstimate` of `log` by the
    estimator `name`) equal the one-pass smoother's; return its run."""
    # The log runner gives the filter the sub-steps of the log's sample interval.
    est = vk.get_estimator(name).at_interval(float(np.median(np.diff(log["t"]))))
    us, zs = est.select_signals(log)
    ref = est.as_run(smooth(est.model, out.x0, out.P0, log["t"], us, zs,
                            options=est.options).smoothed)  # fmt: skip
    for i, column in enumerate(vk.ESTIMATE_NAMES):
        assert tree_allclose(out.column(column), ref.estimate[:, i], 1e-8, 1e-10), column
        assert tree_allclose(out.column(f"{column}_std"), ref.std[:, i], 1e-8, 1e-10), column
    return ref


def test_log_smoothing_in_chunks_equals_the_smoother(nd_record, tmp_path):
    traj, z = nd_record
    signals = {k: np.array(v) for k, v in record_signals(traj, z).items()}
    log = {"t": np.asarray(traj.ts), **signals}
    log["ay"][7:9] = np.nan  # a gap
    out = vk.estimate(log, estimator="nd", chunk_size=11, smooth=True, keep_filtered=True)
    plain = vk.estimate(log, estimator="nd", chunk_size=11)
    ref = _equals_the_one_pass_smoother(out, "nd", log)
    for name in vk.ESTIMATE_NAMES:
        assert tree_allclose(out.column(f"{name}_filt"), plain.column(name)), name
    assert tree_allclose(out.column("lam"), ref.lam, 1e-8, 1e-10)
    assert tree_allclose(out.column("lam_std_filt"), plain.column("lam_std"))
    assert out.columns[: len(plain.columns)] == plain.columns
    # The CSV path writes the same table.
    path = tmp_path / "log.csv"
    _write(path, log)
    # The same chunk length: the compiled programs are reused.
    info = vk.estimate_csv(str(path), str(tmp_path / "est.csv"), estimator="nd_rts",
                           chunk_size=11)  # fmt: skip
    written = np.genfromtxt(tmp_path / "est.csv", delimiter=",", names=True)
    assert info.columns == plain.columns
    assert tree_allclose(written["vy"], out.column("vy"), 1e-8, 1e-10)
    with pytest.raises(ValueError, match="needs smooth=True"):
        vk.estimate(log, estimator="nd", keep_filtered=True)
    with pytest.raises(ValueError, match="no filter to smooth"):
        vk.estimate(log, estimator="kinematic", smooth=True)


def test_log_smoothing_across_blocks_and_pieces(monkeypatch, tmp_path):
    """A log longer than the runner's pieces (`logs.PIECE` rows) in blocks that are not a
    multiple of them: the smoothed columns equal the one-block run's and the one-pass
    smoother's, the filtered columns and fit_ok are the filter's own (the same numbers), and
    the temporary store of moments is gone afterwards, also after an error."""
    from vke_jax.workflows import logs

    traj = vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), vk.ThesisManeuver(),
                       rate=500.0, duration=4.4)  # fmt: skip
    z = vk.sample_sensors(traj, key=jax.random.key(2))
    log = {"t": np.asarray(traj.ts), **{k: np.array(v) for k, v in record_signals(traj, z).items()}}
    T = len(log["t"])
    assert T > logs.PIECE
    log["ax"][100:103] = np.nan
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where the store goes
    blocks = vk.estimate(log, estimator="ls", chunk_size=1500, smooth=True, keep_filtered=True)
    whole = vk.estimate(log, estimator="ls", smooth=True)
    plain = vk.estimate(log, estimator="ls", chunk_size=1500)
    assert os.listdir(tmp_path) == []
    k = len(plain.columns)
    assert np.array_equal(blocks.table[:, :k], whole.table, equal_nan=True)
    assert np.array_equal(blocks.table[:, k:], plain.table[:, [plain.columns.index(c[:-5])
                          for c in blocks.columns[k:]]], equal_nan=True)  # fmt: skip
    assert np.array_equal(blocks.column("fit_ok"), plain.column("fit_ok"))
    _equals_the_one_pass_smoother(blocks, "ls", log)

    def fail(*args, **kwargs):
        raise RuntimeError("backward pass")

    monkeypatch.setattr(logs, "smooth_log", fail)
    with pytest.raises(RuntimeError, match="backward pass"):
        vk.estimate(log, estimator="ls", chunk_size=1500, smooth=True)
    assert os.listdir(tmp_path) == []

    # `estimate_csv` keeps the store beside its output (not in a /tmp that may be in RAM).
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    _write(tmp_path / "log.csv", log)
    seen = []

    def look(*args, **kwargs):
        seen.append([p.name for p in out_dir.iterdir() if p.name.startswith("vke_smooth_")])
        raise RuntimeError("backward pass")

    monkeypatch.setattr(logs, "smooth_log", look)
    with pytest.raises(RuntimeError, match="backward pass"):
        vk.estimate_csv(str(tmp_path / "log.csv"), str(out_dir / "est.csv"), estimator="ls",
                        smooth=True)  # fmt: skip
    assert len(seen) == 1 and len(seen[0]) == 1
    assert os.listdir(out_dir) == [] and sorted(os.listdir(tmp_path)) == ["log.csv", "out"]


def _write(path, cols):
    names = list(cols)
    np.savetxt(path, np.column_stack([cols[n] for n in names]), delimiter=",",
               header=",".join(names), comments="")  # fmt: skip


# ------------------------------------------------------------------ reproduction


def test_smoothed_estimators_beat_their_filters_in_a_small_reproduction():
    from vke_jax.workflows.reproduction import reproduce, summarize

    # The thesis record (3 s at 1 kHz), 2 seeds. A record ending at 2 s, just after the brake
    # release, leaves the smoothed vx no better (0.0050 against 0.0048 m/s): its last
    # samples are the filter's, and the release is where its errors are.
    rep = reproduce(estimators=("nd", "nd_rts"), seeds=2, offsets=(0.3,), rate=1000.0,
                    duration=3.0)  # fmt: skip
    rows = {r["estimator"]: r for r in summarize(rep, (0.5, 3.0))}
    assert rows["nd"]["diverged"] == rows["nd_rts"]["diverged"] == 0
    for q in ("vx", "vy", "Fxf", "Fyf", "Fxr", "Fyr"):
        assert rows["nd_rts"]["rmse"][q] < rows["nd"]["rmse"][q], q
