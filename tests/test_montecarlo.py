"""Monte-Carlo batches: determinism, chunking, sharding over 2 CPU devices, input checks, CLI.

Compilation dominates: the ND tests share one executable (chunks of 8 runs, trajectories
kept), the chunking tests use the cheap kinematic estimator, and the 2-device run starts in
a subprocess at the beginning of the module so that it compiles while the others run.
"""

import json
import os
import subprocess
import sys
import textwrap
import time

import jax
import numpy as np
import pytest

from vke_jax.cli import main
from vke_jax.vehicle.params import VehicleParams
from vke_jax.workflows.montecarlo import Dispersion, monte_carlo

CHUNK = 8
ND = dict(estimators=("nd",), chunk_size=CHUNK, keep=2, progress=False)
# 32 offsets uniform in [0, 1]; the base batch is runs 8..13 of it (the second chunk).
E32 = np.asarray(jax.random.uniform(jax.random.key(7), (32,)), float)
BASE = slice(8, 14)
PER_RUN_KEYS = ("rmse", "nees_mean", "nis_mean", "diverged", "converge_time", "lam_rmse")
# Equal up to round-off amplified by the ND filter's start from P0 = 1e6: one device runs a
# chunk of 4 or 8 bit-identically, but the executable built for 2 CPU devices moves the last
# bits of some operations, and the first updates (condition number ~1e11) amplify that to
# ~1e-6 relative.
RTOL_SHARDED = 1e-5

_SHARDED_SCRIPT = """
import jax
jax.config.update("jax_num_cpu_devices", 2)
import numpy as np
import vke_jax
from vke_jax.workflows.montecarlo import monte_carlo

assert len(jax.devices()) == 2, jax.devices()
e, seeds = np.load({inp!r})["e"], np.load({inp!r})["seeds"]
r = monte_carlo(e, seeds, estimators=("nd",), chunk_size={chunk}, keep=2, progress=False,
                devices=2)
assert r.devices == 2
run, step = r.per_run["nd"], r.per_step["nd"]
np.savez({out!r}, **{{k: getattr(run, k) for k in {keys!r}}}, anees=step.anees,
         anis=step.anis, err_mean=step.err_mean, kept=r.kept.runs["nd"].estimate)
"""


def _as_dict(run):
    """{metric: array} of a `RunMetrics` (or of the dict the sharded run saved)."""
    return run._asdict() if hasattr(run, "_asdict") else dict(run)


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    """Start the 2-CPU-device run now (a subprocess); the test waits for it."""
    folder = tmp_path_factory.mktemp("sharded")
    inp, out = str(folder / "in.npz"), str(folder / "out.npz")
    np.savez(inp, e=E32[BASE], seeds=np.arange(32)[BASE])
    script = _SHARDED_SCRIPT.format(inp=inp, out=out, chunk=CHUNK, keys=PER_RUN_KEYS)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    command = [sys.executable, "-c", textwrap.dedent(script)]
    proc = subprocess.Popen(
        command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    yield proc, out
    if proc.poll() is None:
        proc.kill()


@pytest.fixture(scope="module")
def base(sharded):
    return monte_carlo(E32[BASE], np.arange(32)[BASE], **ND)


@pytest.fixture(scope="module")
def batch32(base):
    start = time.perf_counter()
    result = monte_carlo(E32, **ND)
    return result, time.perf_counter() - start


def _assert_runs_close(a, b, rtol):
    a, b = _as_dict(a), _as_dict(b)
    for k in PER_RUN_KEYS:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        if x.dtype == bool:
            np.testing.assert_array_equal(x, y, err_msg=k)
        else:
            np.testing.assert_allclose(x, y, rtol=rtol, atol=1e-12, equal_nan=True, err_msg=k)


def test_same_seeds_same_numbers_and_no_recompile(base):
    again = monte_carlo(E32[BASE], np.arange(32)[BASE], **ND)
    assert again.compile_s == 0.0  # the executable is reused
    _assert_runs_close(again.per_run["nd"], base.per_run["nd"], rtol=0.0)
    np.testing.assert_array_equal(again.per_step["nd"].anees, base.per_step["nd"].anees)
    other = monte_carlo(E32[BASE], np.arange(32)[BASE] + 100, **ND)
    assert not np.allclose(other.per_run["nd"].rmse, base.per_run["nd"].rmse)


def test_result_shapes_and_summary(base):
    runs, T = 6, base.ts.shape[0]
    run, step = base.per_run["nd"], base.per_step["nd"]
    assert run.rmse.shape == (runs, 7) and run.converge_time.shape == (runs, 7)
    assert step.anees.shape == (T,) and step.err_mean.shape == (T, 7)
    assert base.kept.runs["nd"].estimate.shape == (2, T, 7)
    assert base.kept.truth.shape == (2, T, 7)
    summary = base.summary()["nd"]
    assert summary["diverged"] == 0 and summary["nonfinite"] == 0
    lo, hi = summary["nees_bounds"]
    # dof: the 12 ND states with a truth (all of them: the wheel torques' is -Kb Tb, ...)
    assert summary["nees_dof"] == 12 and 0 < lo < 12 < hi
    assert np.isfinite(summary["anees"]) and np.isfinite(summary["anis"])


def test_nd_32_runs_uniform_offsets(batch32, base):
    """32 default ND runs, e ~ U[0, 1], thesis manoeuvre: none diverges, nothing NaN."""
    result, elapsed = batch32
    run = result.per_run["nd"]
    print(f"32 ND runs: {elapsed:.1f} s ({result.compile_s:.1f} s compile)")
    assert not run.diverged.any()
    assert not run.nonfinite.any()
    assert np.all(np.isfinite(run.rmse))
    # Runs 8..13 sit in the second of four chunks here and alone in a padded chunk in `base`.
    _assert_runs_close({k: v[BASE] for k, v in _as_dict(run).items()}, base.per_run["nd"],
                       rtol=0.0)  # fmt: skip


def test_nd_256_runs_uniform_offsets():
    """256 default ND runs, e ~ U[0, 1] (issue 4's regular-suite check): zero diverged, zero NaN."""
    e = np.asarray(jax.random.uniform(jax.random.key(8), (256,)), float)
    start = time.perf_counter()
    result = monte_carlo(e, **ND)
    print(f"256 ND runs: {time.perf_counter() - start:.1f} s")
    run = result.per_run["nd"]
    assert not run.diverged.any() and not run.nonfinite.any()
    assert np.all(np.isfinite(run.rmse))


def test_chunked_equals_unchunked():
    """Per-run metrics and per-sample sums do not depend on the chunking (with padding)."""
    e = np.linspace(0.0, 0.5, 7)
    kw = dict(estimators=("kinematic",), dispersion=Dispersion(vehicle={"m": 0.05}, vx0=0.05),
              key=jax.random.key(3), progress=False, duration=1.0)  # fmt: skip
    whole = monte_carlo(e, chunk_size=7, **kw)
    chunked = monte_carlo(e, chunk_size=3, **kw)
    assert chunked.chunk_size == 3
    a, b = _as_dict(whole.per_run["kinematic"]), _as_dict(chunked.per_run["kinematic"])
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-12, equal_nan=True, err_msg=k)
    for k in ("err_mean", "err_std"):
        np.testing.assert_allclose(getattr(whole.per_step["kinematic"], k),
                                   getattr(chunked.per_step["kinematic"], k),
                                   rtol=1e-9, atol=1e-12, equal_nan=True)  # fmt: skip
    # The dispersion is data: the runs differ from one another, reproducibly from the key.
    assert np.unique(whole.vx0).size == 7
    assert np.unique(a["rmse"][:, 0]).size == 7


def test_batched_maneuver():
    """One manoeuvre per run (a batch axis on its leaves); reuses the per-run executable."""
    import equinox as eqx

    from vke_jax.vehicle.maneuvers import ThesisManeuver

    torque = np.linspace(600.0, 1400.0, 7)
    maneuver = jax.tree.map(lambda a: np.full(7, a, float), ThesisManeuver())
    maneuver = eqx.tree_at(lambda m: m.torque, maneuver, torque)
    kw = dict(estimators=("kinematic",), progress=False, duration=1.0, chunk_size=7)
    result = monte_carlo(np.zeros(7), maneuver=maneuver, batched_maneuver=True, **kw)
    vx_err = result.per_run["kinematic"].rmse[:, 0]
    assert np.all(np.diff(vx_err) > 0)  # harder braking, more slip, a worse kinematic vx
    with pytest.raises(ValueError, match=r"leading batch axis of 7 runs; maneuver\.torque"):
        bad = eqx.tree_at(lambda m: m.torque, maneuver, 1000.0)
        monte_carlo(np.zeros(7), maneuver=bad, batched_maneuver=True, **kw)


def test_sharded_equals_unsharded(sharded, base):
    proc, out = sharded
    log, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, log
    two = np.load(out)
    _assert_runs_close(two, base.per_run["nd"], rtol=RTOL_SHARDED)
    step = base.per_step["nd"]
    np.testing.assert_allclose(two["anees"], step.anees, rtol=RTOL_SHARDED)
    np.testing.assert_allclose(two["anis"], step.anis, rtol=RTOL_SHARDED)
    np.testing.assert_allclose(two["kept"], base.kept.runs["nd"].estimate,
                               rtol=RTOL_SHARDED, atol=1e-6)  # fmt: skip


KIN = dict(progress=False, duration=0.5, chunk_size=4)


def test_estimator_objects_and_names_share_an_executable():
    """A registry name and its estimator object are the same program (one compile); a
    renamed copy keys its results by its own name; a different design constant (the
    kinematic estimator's vehicle) is a different executable with other numbers."""
    import dataclasses

    from vke_jax.estimators import get_estimator

    e = np.linspace(0.0, 0.5, 4)
    by_name = monte_carlo(e, estimators=("kinematic",), **KIN)
    kin = get_estimator("kinematic")
    by_object = monte_carlo(e, estimators=(kin,), **KIN)
    assert by_object.compile_s == 0.0
    np.testing.assert_array_equal(by_object.per_run["kinematic"].rmse,
                                  by_name.per_run["kinematic"].rmse)  # fmt: skip
    renamed = monte_carlo(e, estimators=(kin.replace(name="kin2"),), **KIN)
    assert renamed.names == ("kin2",) and list(renamed.summary()) == ["kin2"]
    np.testing.assert_array_equal(renamed.per_run["kin2"].rmse, by_name.per_run["kinematic"].rmse)
    vehicle = VehicleParams()
    wider = kin.replace(vehicle=dataclasses.replace(vehicle, Rw=vehicle.Rw * 1.02))
    other = monte_carlo(e, estimators=(wider,), **KIN)
    assert other.compile_s > 0.0  # the constants differ: not the cached executable
    assert not np.allclose(other.per_run["kinematic"].rmse[:, 0],
                           by_name.per_run["kinematic"].rmse[:, 0])  # fmt: skip


def test_compile_cache_is_bounded(monkeypatch):
    """The executable cache keeps at most CACHE_SIZE entries, least recently used out."""
    import collections

    from vke_jax.workflows.montecarlo import program

    monkeypatch.setattr(program, "_EXECUTABLES", collections.OrderedDict())
    monkeypatch.setattr(program, "CACHE_SIZE", 1)
    e = np.linspace(0.0, 0.5, 4)
    first = monte_carlo(e, estimators=("kinematic",), **KIN)
    assert len(program._EXECUTABLES) == 1 and first.compile_s > 0.0
    monte_carlo(e, estimators=("kinematic",), window=(0.1, 0.5), **KIN)  # another program
    assert len(program._EXECUTABLES) == 1
    again = monte_carlo(e + 0.1, estimators=("kinematic",), **KIN)  # evicted: compiles again
    assert again.compile_s > 0.0 and len(program._EXECUTABLES) == 1


def test_program_estimators_options_and_leaves():
    """Filter estimators run without full covariances (their NEES comes from inside the run)
    and without checkpointing; float leaves of the design models become float64 arrays (the
    ND-static model's too)."""
    from vke_jax.estimators import get_estimator
    from vke_jax.workflows.montecarlo.program import program_estimators

    nd, nd_static, kin = program_estimators(
        tuple(get_estimator(n) for n in ("nd", "nd_static", "kinematic"))
    )
    assert not nd.options.full_covariance and not nd.options.checkpoint
    assert nd.options.splits == get_estimator("nd").options.splits
    leaves = jax.tree.leaves(nd.model)
    assert all(isinstance(a, np.ndarray) and a.dtype == np.float64 for a in leaves)
    leaves = jax.tree.leaves(nd_static.model)
    assert all(isinstance(a, np.ndarray) and a.dtype == np.float64 for a in leaves)
    assert kin is get_estimator("kinematic")


def test_stats_over_runs():
    from vke_jax.evaluation.metrics import stats_over_runs

    values = np.array([1.0, 2.0, 3.0, 100.0])
    stats = stats_over_runs(values, np.array([True, True, True, False]))
    assert stats["mean"] == 2.0 and stats["p95"] == pytest.approx(2.9)
    assert stats["std"] == pytest.approx(np.std([1.0, 2.0, 3.0]))
    assert stats_over_runs(values, np.zeros(4, bool)) == {"mean": None, "std": None, "p95": None}
    assert stats_over_runs(values)["mean"] == 26.5


def test_figures_are_returned(base):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.figure import Figure

    from vke_jax.plots.montecarlo import montecarlo_figures

    figures = montecarlo_figures(base)
    assert list(figures) == ["envelopes.png", "consistency.png", "rmse_hist.png", "coverage.png"]
    assert all(isinstance(f, Figure) for f in figures.values())
    for fig in figures.values():
        plt.close(fig)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(offsets=[]), "the batch is empty"),
        (dict(offsets=[0.1], estimators=("nd", "ukf")), r"unknown estimator\(s\) \['ukf'\]"),
        (dict(offsets=[0.1], devices=64), "64 devices were requested but JAX sees only"),
        (dict(offsets=[0.1, 24.5]), r"offset e = 24.5 in run 1 puts the filters' initial speed"),
        (dict(offsets=[0.1], vx0=0.5), r"run 0 starts at vx0 = 0.5 m/s <= MIN_SPEED"),
        (dict(offsets=np.zeros(50), dispersion=Dispersion(vx0=2.0), key=jax.random.key(0)),
         r"starts at vx0 = .* <= MIN_SPEED"),
        (dict(offsets=np.zeros(50), dispersion=Dispersion(vehicle={"m": 3.0}),
              key=jax.random.key(0)), r"Dispersion.vehicle\['m'\] = 3.0 draws m = "),
        (dict(offsets=[0.1], dispersion=Dispersion(vehicle={"mass": 0.1}),
              key=jax.random.key(0)), "'mass', which is not a field of VehicleParams"),
        (dict(offsets=[0.1], dispersion=Dispersion(tire={"c1": 0.1})), "needs a PRNG key"),
        (dict(offsets=[0.1], chunk_size=0), "chunk_size must be an int >= 1"),
        (dict(offsets=[0.1, 0.2], seeds=[1]), r"seeds must have shape \(2,\)"),
    ],
)  # fmt: skip
def test_bad_input_raises_before_compiling(kwargs, match):
    kwargs = dict(kwargs)
    offsets = kwargs.pop("offsets")
    with pytest.raises(ValueError, match=match):
        monte_carlo(offsets, progress=False, **kwargs)


def test_cli_writes_metrics(base, tmp_path, capsys):
    out = tmp_path / "mc"
    argv = ["montecarlo", "--runs", "6", "--offset-range", "0:1", "--estimators", "nd",
            "--chunk", str(CHUNK), "--keep", "2", "--out", str(out), "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for k in ("runs", "wall_s", "runs_per_s", "compile_s", "devices", "per_estimator"):
        assert k in metrics, k
    assert metrics["runs"] == 6 and metrics["devices"] == 1
    nd = metrics["per_estimator"]["nd"]
    for k in ("rmse_mean", "rmse_p95", "diverged", "anees", "anis", "nees_bounds"):
        assert k in nd, k
    assert set(nd["rmse_mean"]) >= {"vx", "vy", "r"} and len(nd["nees_bounds"]) == 2
    assert set(nd["consistency"]) >= {"vx", "vy", "r", "lam"}
    assert all(set(v) == {"cover3", "msz"} for v in nd["consistency"].values())
    lines = (out / "runs.csv").read_text().splitlines()
    assert lines[0].startswith("run,e,seed,") and lines[0].endswith(",diverged")
    assert "rmse_vx" in lines[0] and len(lines) == 1 + 6
    for name in ("envelopes.png", "consistency.png", "rmse_hist.png", "coverage.png"):
        assert (out / name).stat().st_size > 0


def test_cli_errors(tmp_path, capsys):
    jax.devices()  # the backend is up: the device count is fixed for this process
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["montecarlo", "--runs", "2", "--out", str(blocker / "sub")]) == 2
    assert "cannot create output directory" in capsys.readouterr().err
    assert main(["montecarlo", "--runs", "2", "--devices", "64", "--out", str(tmp_path)]) == 2
    assert "JAX is already initialised with 1 device" in capsys.readouterr().err
    assert main(["montecarlo", "--runs", "0", "--out", str(tmp_path)]) == 2
    assert main(["montecarlo", "--estimators", "nd,ekf", "--out", str(tmp_path)]) == 2
    assert "unknown ['ekf']" in capsys.readouterr().err


def test_default_device_count_is_one_per_usable_core():
    from vke_jax.cli import build_parser
    from vke_jax.cli.montecarlo import default_devices, set_cpu_devices, usable_cores

    parse = build_parser().parse_args
    cores = usable_cores()
    assert default_devices(parse(["montecarlo", "--runs", "1000"])) == cores
    assert default_devices(parse(["montecarlo", "--runs", "1"])) == 1  # no idle devices
    coordinated = parse(["montecarlo", "--coordinator", "h:1", "--num-processes", "2",
                         "--process-id", "0"])  # fmt: skip
    assert default_devices(coordinated) == 1  # per process, unless --devices says
    jax.devices()  # started: a default takes the devices there are, --devices K insists
    have = len(jax.devices())
    assert set_cpu_devices(have + 3, strict=False) == have
    with pytest.raises(ValueError, match="already initialised"):
        set_cpu_devices(have + 3)


@pytest.mark.slow
def test_all_estimators_small_batch():
    """kinematic, LS and ND together: every metric finite where defined, LS NEES with dof 9."""
    result = monte_carlo([0.1, 0.5], estimators=("kinematic", "ls", "nd"), keep=1,
                         progress=False)  # fmt: skip
    summary = result.summary()
    assert summary["ls"]["nees_dof"] == 9 and summary["nd"]["nees_dof"] == 12
    assert summary["ls"]["nis_dof"] == 5 and summary["nd"]["nis_dof"] == 5
    assert summary["kinematic"]["anees"] is None
    assert set(summary["kinematic"]["rmse_mean"]) == {"vx", "vy"}
    for name in ("ls", "nd"):
        run = result.per_run[name]
        assert np.all(np.isfinite(run.rmse)) and np.all(np.isfinite(run.nees_mean))
    assert np.all(np.isnan(result.per_run["kinematic"].rmse[:, 2:]))
