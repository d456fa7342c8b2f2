"""Output files are written atomically: a failure mid-write leaves the old file (or none)."""

import os
import stat

import numpy as np
import pytest

from vke_jax.io import atomic_open, write_csv, write_json


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "out.csv"
    write_csv(str(path), ["a", "b"], np.array([[1.0, np.nan]]))
    before = path.read_text()
    assert before == "a,b\n1.0,\n"
    with pytest.raises(RuntimeError, match="interrupted"):
        with atomic_open(str(path), newline="") as handle:
            handle.write("a,b\n2.0,")
            raise RuntimeError("interrupted")
    assert path.read_text() == before
    assert os.listdir(tmp_path) == ["out.csv"]


def test_a_new_file_gets_the_usual_permissions(tmp_path):
    umask = os.umask(0o022)
    try:
        write_json(str(tmp_path / "new.json"), {"x": 1.0})
    finally:
        os.umask(umask)
    assert stat.S_IMODE(os.stat(tmp_path / "new.json").st_mode) == 0o644
