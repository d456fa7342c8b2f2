"""The opt-in persistent compilation cache writes compiled programs where it is told."""

import os
import subprocess
import sys

import pytest

from vke_jax.compilation_cache import CACHE_ENV, default_cache_dir, enable_compilation_cache


def _new_process(code: str) -> list[str]:
    """The lines `python -c code` prints (a fresh process: the cache is set up once there)."""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True)  # fmt: skip
    return out.stdout.strip().splitlines()


def test_a_new_process_writes_its_compiled_program_to_the_cache(tmp_path):
    cache = tmp_path / "xla"
    code = (
        "import jax, jax.numpy as jnp, vke_jax\n"
        f"print(vke_jax.enable_compilation_cache({str(cache)!r}, min_compile_time_s=0.0))\n"
        "print(vke_jax.exported_programs.directory())\n"
        "jax.jit(lambda x: jnp.sin(x) * 2.0)(jnp.ones(3)).block_until_ready()\n"
    )
    assert _new_process(code) == [str(cache), str(cache / "traced")]  # traced programs beside
    assert any(cache.iterdir()), "no cache entry written"


def test_default_directory_and_bad_threshold(monkeypatch, tmp_path):
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "here"))
    assert default_cache_dir() == str(tmp_path / "here")
    monkeypatch.delenv(CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == os.path.join(str(tmp_path), "vke_jax", "xla")
    with pytest.raises(ValueError, match="min_compile_time_s must be >= 0"):
        enable_compilation_cache(str(tmp_path / "x"), min_compile_time_s=-1.0)


def test_a_folder_without_room_for_traced_programs_still_keeps_the_compiled_ones(tmp_path):
    cache = tmp_path / "xla"
    cache.mkdir()
    (cache / "traced").write_text("a file where the folder would go")
    code = (
        "import warnings, vke_jax\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    warnings.simplefilter('always')\n"
        f"    print(vke_jax.enable_compilation_cache({str(cache)!r}))\n"
        "print(vke_jax.exported_programs.directory())\n"
        "print([str(w.message) for w in caught])\n"
    )
    folder, traced, messages = _new_process(code)
    assert folder == str(cache) and traced == "None"
    assert "traced programs not kept" in messages
