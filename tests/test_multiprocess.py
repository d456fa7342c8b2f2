"""Multi-process Monte Carlo: two processes on 127.0.0.1 (JAX's distributed runtime, gloo
collectives, one CPU device each) write what one process writes for the same batch.

The three `vke montecarlo` processes (one reference, two distributed) run at once, in a
module-scope fixture; each has a timeout, and a failing one stops the others.
"""

import csv
import json
import math
import os
import socket
import subprocess
import sys
import time

import jax
import pytest

from vke_jax.cli import main
from vke_jax.compilation_cache import CACHE_ENV, NO_CACHE_ENV
from vke_jax.workflows.montecarlo import distributed

# 3 runs in chunks of 2: two chunks, the last one padded; one run per device and chunk.
BATCH = ["montecarlo", "--runs", "3", "--chunk", "2", "--estimators", "kinematic", "--rate",
         "100", "--duration", "1", "--keep", "0", "--no-figures", "--no-progress"]  # fmt: skip
TIMEOUT_S = 420
# How each run went, not what it computed: these differ between the two set-ups.
TIMINGS = ("wall_s", "runs_per_s", "compile_s", "run_s", "devices")
LAUNCH = "import sys; from vke_jax.cli import main; sys.exit(main(sys.argv[1:]))"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """{"ref", "p0", "p1"}: (return code, output) of the three processes, and their root."""
    root = tmp_path_factory.mktemp("multiprocess")
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", NO_CACHE_ENV)}
    env |= {"JAX_PLATFORMS": "cpu"}
    coordinator = f"127.0.0.1:{_free_port()}"
    commands = {
        # The cache turned off both ways, each with a cache folder it must leave alone.
        "ref": (BATCH + ["--out", str(root / "ref"), "--no-compile-cache", "--devices", "1"],
                {CACHE_ENV: str(root / "cache_ref")}),
        **{f"p{i}": (BATCH + ["--out", str(root / f"p{i}"), "--coordinator", coordinator,
                              "--num-processes", "2", "--process-id", str(i)],
                     {CACHE_ENV: str(root / "cache_mp"), NO_CACHE_ENV: "1"})
           for i in range(2)},
    }  # fmt: skip
    procs = {
        name: subprocess.Popen([sys.executable, "-c", LAUNCH, *args], env=env | extra,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for name, (args, extra) in commands.items()
    }  # fmt: skip
    start = time.monotonic()
    try:
        while any(p.poll() is None for p in procs.values()):
            failed = any(p.poll() not in (None, 0) for p in procs.values())
            if failed or time.monotonic() - start > TIMEOUT_S:
                break
            time.sleep(0.5)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    out = {name: (p.wait(), p.stdout.read()) for name, p in procs.items()}
    for name, (rc, text) in out.items():
        assert rc == 0, (
            f"{name} exited with {rc} after {time.monotonic() - start:.0f} s:\n" + (text[-4000:])
        )
    return root, out


def _close(a: float, b: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return abs(a - b) <= 1e-12 * max(1.0, abs(a), abs(b))


def _same(a, b, path="") -> list[str]:
    """Where two JSON values differ beyond 1e-12 (numbers) or at all (anything else)."""
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return [f"{path}: keys {sorted(a)} != {sorted(b)}"]
        return [d for k in a for d in _same(a[k], b[k], f"{path}.{k}")]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True)) for d in _same(x, y, path)]
    num = (int, float)
    if isinstance(a, num) and isinstance(b, num) and not isinstance(a, bool):
        return [] if _close(float(a), float(b)) else [f"{path}: {a} != {b}"]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def _number(text: str) -> float | None:
    try:
        return float(text) if text else math.nan
    except ValueError:
        return None


def test_two_processes_write_what_one_writes(runs):
    root, _ = runs
    ref = json.loads((root / "ref" / "metrics.json").read_text())
    two = json.loads((root / "p0" / "metrics.json").read_text())
    assert (ref["devices"], two["devices"]) == (1, 2)
    strip = lambda m: {k: v for k, v in m.items() if k not in TIMINGS}  # noqa: E731
    assert _same(strip(ref), strip(two)) == []
    rows = [list(csv.reader(open(root / d / "runs.csv"))) for d in ("ref", "p0")]
    assert rows[0][0] == rows[1][0] and len(rows[0]) == len(rows[1]) == 1 + 3
    for r1, r2 in zip(rows[0][1:], rows[1][1:], strict=True):
        for name, x, y in zip(rows[0][0], r1, r2, strict=True):
            a, b = _number(x), _number(y)
            assert (x == y) if a is None else _close(a, b), (name, x, y)


def test_only_process_0_writes_and_the_cache_stays_off(runs):
    root, out = runs
    assert sorted(p.name for p in (root / "p0").iterdir()) == ["metrics.json", "runs.csv"]
    assert not (root / "p1").exists()
    assert "process 1 of 2" in out["p1"][1]
    # --no-compile-cache (reference) and VKE_JAX_NO_CACHE=1 (the pair) wrote no cache.
    assert not (root / "cache_ref").exists() and not (root / "cache_mp").exists()


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (("nohost", 2, 0), "coordinator must be HOST:PORT"),
        (("127.0.0.1:1234", 0, 0), "num_processes must be an int >= 1"),
        (("127.0.0.1:1234", 2, 2), r"process_id must be an int in \[0, 2\)"),
        (("auto", 2, None), "coordinator='auto' finds the process count"),
        ((None, 2, 1), "num_processes/process_id need a coordinator"),
    ],
)
def test_bad_distributed_arguments(args, match):
    with pytest.raises(ValueError, match=match):
        distributed.initialize(*args)


def test_joining_after_the_backend_started_says_so(capsys):
    jax.devices()  # this process's backend is running: too late to join
    if jax.distributed.is_initialized():
        pytest.skip("this process already runs distributed")
    with pytest.raises(ValueError, match="too late to join the distributed runtime"):
        distributed.initialize("127.0.0.1:1234", num_processes=2, process_id=1)
    assert distributed.initialize() is False  # nothing to join: one process
    assert main(["montecarlo", "--coordinator", "host-without-port", "--num-processes", "2",
                 "--process-id", "0", "--out", "unused"]) == 2  # fmt: skip
    assert "coordinator must be HOST:PORT" in capsys.readouterr().err
