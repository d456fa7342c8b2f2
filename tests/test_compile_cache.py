"""The CLI's persistent compilation cache, and compiled pipelines without host callbacks.

The Monte-Carlo pipeline (plant + sensors + estimators + metrics) used to hold host
callbacks (`eqx.error_if` on the initial speed, diffrax's `throw` and its saveat checks),
so JAX never wrote it to the persistent cache. Now a second `vke montecarlo` of the same
configuration, in a new process, loads it from disk; a failed plant solve is a result flag
that the host turns into the same error after the run.
"""

import json
import os
import subprocess
import sys
import warnings

import jax
import numpy as np
import pytest

from vke_jax.cli import build_parser
from vke_jax.compilation_cache import CACHE_ENV, NO_CACHE_ENV, cli_compilation_cache
from vke_jax.workflows.montecarlo import monte_carlo
from vke_jax.workflows.montecarlo import program as mc_program

# A tiny batch with the cheapest estimator: the plant is what used to be uncacheable.
TINY = ["--runs", "2", "--estimators", "kinematic", "--rate", "100", "--duration", "1",
        "--keep", "0", "--no-figures", "--no-progress"]  # fmt: skip
PIPELINE = "jit_monte_carlo_chunk"  # the compiled module's name (program.executable)

# Runs `vke` in a fresh process and reports the persistent-cache hits and misses by module.
SCRIPT = """
import json, logging, re, sys
seen = {"hit": [], "miss": []}
class Listen(logging.Handler):
    def emit(self, record):
        text = record.getMessage()
        for kind, pattern in (("hit", "Persistent compilation cache hit for '([^']+)'"),
                              ("miss", "PERSISTENT COMPILATION CACHE MISS for '([^']+)'")):
            m = re.match(pattern, text)
            if m:
                seen[kind].append(m.group(1))
log = logging.getLogger("jax._src.compiler")
log.setLevel(logging.DEBUG)
log.addHandler(Listen())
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
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "never"))
    monkeypatch.delenv(NO_CACHE_ENV, raising=False)
    assert cli_compilation_cache(disabled=True) is None  # --no-compile-cache
    monkeypatch.setenv(NO_CACHE_ENV, "1")
    assert cli_compilation_cache() is None
    assert jax.config.jax_compilation_cache_dir == before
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
