"""`vke simulate`: the CSV contract (columns, rows, times) and errors."""

import numpy as np
import pytest
from helpers import read_csv_table

from vke_jax.cli import main

TRUE_COLUMNS = [
    "t", "vx", "vy", "r", "omega_f", "omega_r", "z_s", "theta", "z_s_dot", "theta_dot",
    "Fxf", "Fyf", "Fxr", "Fyr", "Fzf", "Fzr", "delta", "Tb", "lam",
]  # fmt: skip
MEASURED_COLUMNS = ["r_meas", "omega_f_meas", "omega_r_meas", "ax_meas", "ay_meas"]


def test_writes_the_contracted_columns(tmp_path, capsys):
    out = tmp_path / "run.csv"
    assert main(["simulate", "--out", str(out), "--rate", "100"]) == 0
    header, data = read_csv_table(out)
    assert header == TRUE_COLUMNS
    assert data.shape == (301, 19)
    assert data[0, 0] == 0.0 and data[-1, 0] == 3.0
    np.testing.assert_allclose(np.diff(data[:, 0]), 0.01, rtol=1e-12)
    assert np.all(np.isfinite(data))
    assert data[0, 1] == 25.0 and 19.0 < data[-1, 1] < 20.0
    # Rows at the jump times show the thesis' conventions (lam = 1 at 0.6 s, released at 1.8 s).
    row = {t: data[int(round(t * 100))] for t in (0.6, 1.8)}
    assert row[0.6][TRUE_COLUMNS.index("lam")] == 1.0
    assert row[1.8][TRUE_COLUMNS.index("Tb")] == 0.0
    assert "wrote 301 rows x 19 columns" in capsys.readouterr().out


def test_noisy_adds_the_measured_columns(tmp_path):
    out = tmp_path / "noisy.csv"
    assert main(["simulate", "--out", str(out), "--rate", "100", "--noisy", "--seed", "3"]) == 0
    header, data = read_csv_table(out)
    assert header == TRUE_COLUMNS + MEASURED_COLUMNS
    assert data.shape == (301, 24) and np.all(np.isfinite(data))
    measured = data[:, 19:]
    truth = data[:, [TRUE_COLUMNS.index(c) for c in ("r", "omega_f", "omega_r")]]
    assert np.all(measured[:, :3] != truth)
    assert (measured[:, 1] - truth[:, 1]).std() == pytest.approx(np.sqrt(0.1), rel=0.25)


def test_default_rate_is_1000_hz(tmp_path):
    out = tmp_path / "default.csv"
    assert main(["simulate", "--out", str(out)]) == 0
    header, data = read_csv_table(out)
    assert header == TRUE_COLUMNS
    assert data.shape == (3001, 19) and np.all(np.isfinite(data))
    assert data[0, 0] == 0.0 and data[-1, 0] == 3.0


@pytest.mark.parametrize("rate", ["0", "-100"])
def test_bad_rate_exits_2_with_a_message(tmp_path, capsys, rate):
    out = tmp_path / "never.csv"
    assert main(["simulate", "--out", str(out), "--rate", rate]) == 2
    err = capsys.readouterr().err
    assert "vke simulate: error:" in err and "sample rate must be a positive number" in err
    assert not out.exists()
