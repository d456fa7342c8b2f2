"""The notebooks run top to bottom in a fresh kernel (fast mode, VKE_NOTEBOOK_FAST=1).

The kernel is this interpreter (`sys.executable`), through a kernelspec written to a
temporary JUPYTER_PATH entry, so the test uses the venv it runs in whatever kernels the
machine has registered.
"""

import json
import os
import pathlib
import sys
import time

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOKS = sorted((pathlib.Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))
# Every notebook runs in CI (issue 6). 03 compiles gradients through the LS and ND filters,
# the longest of the four (~2.5 min in fast mode on a loaded 2-core machine).
SLOW: set[str] = set()
PARAMS = [pytest.param(p, marks=[pytest.mark.slow] if p.stem in SLOW else [], id=p.stem)
          for p in NOTEBOOKS]  # fmt: skip
KERNEL = "vke-test-python3"
LIMIT_S = 120.0  # the target per notebook; the assert allows 2x for a loaded machine


@pytest.fixture(scope="module")
def kernel_env(tmp_path_factory):
    root = tmp_path_factory.mktemp("jupyter")
    spec = root / "kernels" / KERNEL
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "vke_jax test kernel", "language": "python",
    }))  # fmt: skip
    keys = ("JUPYTER_PATH", "VKE_NOTEBOOK_FAST", "MPLBACKEND", "VKE_JAX_CACHE_DIR")
    saved = {k: os.environ.get(k) for k in keys}
    os.environ["JUPYTER_PATH"] = str(root) + os.pathsep + os.environ.get("JUPYTER_PATH", "")
    os.environ["VKE_NOTEBOOK_FAST"] = "1"
    os.environ["MPLBACKEND"] = "Agg"
    os.environ["VKE_JAX_CACHE_DIR"] = str(root / "xla_cache")  # not the user's ~/.cache
    yield
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def test_there_are_notebooks():
    # 05: a real log, MDF4 with a channel map (issue 17); 06: Magic Formula tyres (issue 20).
    assert {"01_", "02_", "03_", "04_", "05_", "06_"} <= {p.name[:3] for p in NOTEBOOKS}


@pytest.mark.parametrize("path", PARAMS)
def test_notebook_runs(path, kernel_env, tmp_path, monkeypatch):
    monkeypatch.setenv("VKE_NOTEBOOK_OUT", str(tmp_path / "out"))
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name=KERNEL, resources={"metadata": {"path": str(tmp_path)}}
    )
    start = time.perf_counter()
    client.execute()
    elapsed = time.perf_counter() - start
    nbformat.write(nb, str(tmp_path / path.name))  # the executed notebook, for inspection
    print(f"{path.name}: {elapsed:.1f} s")
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    assert elapsed < 2 * LIMIT_S, f"{path.name} took {elapsed:.0f} s in fast mode"
