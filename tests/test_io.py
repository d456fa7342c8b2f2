"""Output files are written atomically: a failure mid-write leaves the old file (or none);
the CSV reader's and the estimate writer's fast paths read and write what the cell-by-cell
rules do."""

import io
import math
import os
import stat

import numpy as np
import pytest

from vke_jax.io import atomic_open, format_cell, write_csv, write_json, write_rows
from vke_jax.io.logs import csv_blocks, parse_cell
from vke_jax.workflows.logs import _write_table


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


def test_csv_blocks_read_every_cell_as_parse_cell_does(tmp_path):
    cells = [["0.0", "1.5", " 2e3 "], ["0.1", "", "NaN"], ["", "", ""], ["0.2", "na", "inf"],
             ["0.3", "-0.0", "4.9e-324"], ["0.4", "0.1", "1_0"]]  # fmt: skip
    path = tmp_path / "log.csv"
    path.write_text("t,a,b\n" + "".join(",".join(row) + "\n" for row in cells))
    rows = [r for r in cells if any(c.strip() for c in r)]  # the blank line is skipped
    for chunk in (1, 2, 100):  # blocks with and without a missing cell, and one block
        blocks = list(csv_blocks(str(path), ("t", "a", "b"), chunk))
        for j, name in enumerate(("t", "a", "b")):
            got = np.concatenate([b[name] for b in blocks])
            want = np.array([parse_cell(r[j], name, "") for r in rows])
            assert np.array_equal(got.view(np.int64), want.view(np.int64)), (chunk, name)
    path.write_text("t,a\n0.0,1\n0.1,\n0.2,3 m/s\n")
    with pytest.raises(ValueError, match=r"line 4: column 'a' holds '3 m/s', not a number"):
        list(csv_blocks(str(path), ("t", "a"), 100))


def test_the_estimate_writer_writes_what_write_rows_writes():
    rng = np.random.default_rng(0)
    table = rng.normal(size=(6, 5)) * 10.0 ** rng.integers(-20, 20, size=(6, 5))
    table[:, 2] = np.nan  # a column the estimator does not give
    cases = {"finite but one column": table.copy()}
    table[3, 0], table[4, 4] = np.inf, np.nan
    cases["a row with another empty cell"] = table
    cases["no finite cell"] = np.full((2, 3), np.nan)
    for label, data in cases.items():
        fast, plain = io.StringIO(newline=""), io.StringIO(newline="")
        _write_table(fast, data)
        write_rows(plain, data.tolist())
        assert fast.getvalue() == plain.getvalue(), label
    assert format_cell(-0.0) == "-0.0" and format_cell(math.inf) == ""
