"""The CLI's persistent compilation cache, and compiled pipelines without host callbacks.

The Monte-Carlo pipeline (plant + sensors + estimators + metrics) used to hold host
callbacks (`eqx.error_if` on the initial speed, diffrax's `throw` and its saveat checks),
so JAX never wrote it to the persistent cache. Now a second `vke montecarlo` of the same
configuration, in a new process, loads it from disk; a failed plant solve is a result flag
that the host turns into the same error after the run. The log runner compiles one filter
program for logs of every length, and the continuous-time filter calls no host function.
"""

import json
import os
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import ScalarModel, programs_compiled, small_log

from vke_jax import exported_programs
from vke_jax.cli import build_parser
from vke_jax.compilation_cache import CACHE_ENV, NO_CACHE_ENV, cli_compilation_cache
from vke_jax.filters.continuous import ContinuousSolveError, check_solves, run_continuous_filter
from vke_jax.workflows import logs
from vke_jax.workflows.montecarlo import monte_carlo
from vke_jax.workflows.montecarlo import program as mc_program

# A tiny batch with the cheapest estimator: the plant is what used to be uncacheable.
TINY = ["--runs", "2", "--estimators", "kinematic", "--rate", "100", "--duration", "1",
        "--keep", "0", "--no-figures", "--no-progress"]  # fmt: skip
PIPELINE = "jit_monte_carlo_chunk"  # the compiled module's name (program.executable)

# Runs `vke` in a fresh process and reports the persistent-cache hits and misses by module.
SCRIPT = """
import json, sys
from vke_jax.compilation_cache import watch_cache_events
seen = watch_cache_events()
from vke_jax.cli import main
rc = main(sys.argv[1:])
print("CACHE " + json.dumps({"rc": rc, **seen}))
"""


def _vke(args, env_set):
    env = {k: v for k, v in os.environ.items() if k not in (CACHE_ENV, NO_CACHE_ENV)}
    out = subprocess.run([sys.executable, "-c", SCRIPT, *args], env=env | env_set,
                         capture_output=True, text=True, timeout=240)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    line = [t for t in out.stdout.splitlines() if t.startswith("CACHE ")][-1]
    return json.loads(line[len("CACHE ") :])


def test_a_second_run_loads_the_pipeline_from_the_cache(tmp_path):
    cache = tmp_path / "xla"
    env = {CACHE_ENV: str(cache)}
    first = _vke(["montecarlo", *TINY, "--out", str(tmp_path / "a")], env)
    assert PIPELINE in first["miss"] and PIPELINE not in first["hit"]
    assert any(cache.iterdir()), "the cold run wrote no cache entry"
    second = _vke(["montecarlo", *TINY, "--out", str(tmp_path / "b")], env)
    assert PIPELINE in second["hit"], second
    assert PIPELINE not in second["miss"], second
    # The loaded executable computes the same numbers.
    runs = [(tmp_path / d / "runs.csv").read_text() for d in ("a", "b")]
    assert runs[0] == runs[1]


def test_the_cli_cache_can_be_turned_off(monkeypatch, tmp_path):
    before = jax.config.jax_compilation_cache_dir
    traced_before = exported_programs.directory()
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "never"))
    monkeypatch.delenv(NO_CACHE_ENV, raising=False)
    assert cli_compilation_cache(disabled=True) is None  # --no-compile-cache
    monkeypatch.setenv(NO_CACHE_ENV, "1")
    assert cli_compilation_cache() is None
    assert jax.config.jax_compilation_cache_dir == before
    assert exported_programs.directory() == traced_before  # nor the traced programs
    assert not (tmp_path / "never").exists()
    for command in (["montecarlo"], ["simulate", "--out", str(tmp_path)]):
        assert build_parser().parse_args([*command, "--no-compile-cache"]).no_compile_cache
        assert not build_parser().parse_args(command).no_compile_cache


def test_an_unusable_cache_folder_leaves_the_cache_off_with_a_warning(monkeypatch, tmp_path):
    (tmp_path / "file").write_text("not a folder")
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "file" / "xla"))
    monkeypatch.delenv(NO_CACHE_ENV, raising=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert cli_compilation_cache() is None
    assert any("persistent compilation cache off" in str(w.message) for w in caught)


def test_a_failed_plant_solve_is_a_flag_raised_on_the_host():
    with pytest.raises(RuntimeError, match=r"plant's solve failed .* run 0: .*max_steps"):
        monte_carlo(np.array([0.1, 0.2]), estimators=("kinematic",), rate=100.0,
                    duration=1.0, window=(0.2, 1.0), max_steps=5, progress=False)  # fmt: skip
    # The program compiled before the check: it calls no host function.
    compiled = next(reversed(mc_program._EXECUTABLES.values()))
    assert "callback" not in compiled.as_text()


def test_logs_of_any_length_run_one_compiled_filter_program():
    # Every log runs in pieces of `PIECE` samples (the last one padded), so a second log of
    # another length, longer than a piece, reuses the program (and, in a new process, the
    # persistent cache's entry of it).
    with programs_compiled("_run_chunk") as compiled:
        short = logs.estimate(small_log(30), estimator="ls")
    with programs_compiled("_run_chunk") as again:
        whole = logs.estimate(small_log(logs.PIECE + 300), estimator="ls")
        blocks = logs.estimate(small_log(logs.PIECE + 300), estimator="ls", chunk_size=700)
    assert len(compiled) <= 1 and again == [], (compiled, again)
    assert short.table.shape[0] == 30 and np.isfinite(short.column("vx")).all()
    # Pieces and blocks carry the filter state exactly: the numbers do not depend on them.
    assert np.array_equal(whole.table, blocks.table, equal_nan=True)


class _Decay(ScalarModel):
    def dynamics(self, x, u):
        return -x


def test_the_continuous_filter_program_calls_no_host_function():
    model = _Decay()
    ts = jnp.linspace(0.0, 0.2, 21)
    zs = jnp.exp(-ts)[:, None]

    def run(ts):
        return run_continuous_filter(model, jnp.ones(1), jnp.eye(1), ts, jnp.zeros((21, 0)), zs)

    assert "callback" not in jax.jit(run).lower(ts).as_text()
    result, stats = jax.jit(run)(ts)
    check_solves(stats)
    assert not bool(result.diverged)
    # Times out of order inside a compiled program: a result flag with its reason, no NaNs.
    result, stats = jax.jit(run)(ts.at[5].set(ts[3]))
    assert not bool(stats.success) and bool(result.diverged)
    assert np.isfinite(np.asarray(result.x)).all()
    with pytest.raises(ContinuousSolveError, match="sample times ts are not strictly increasing"):
        check_solves(stats)
