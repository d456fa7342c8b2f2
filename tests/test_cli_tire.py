"""`--tire FILE.tir` on the command line: the plant's tyres, and clear errors."""

import pathlib

import numpy as np
import pytest
from helpers import read_csv_table

from vke_jax.cli import main

TIR = str(pathlib.Path(__file__).parent / "data" / "mf61_all_coefficients.tir")


def test_simulate_with_per_axle_tires(tmp_path, capsys):
    args = ["simulate", "--rate", "100", "--duration", "0.3", "--no-compile-cache"]
    assert main([*args, "--out", str(tmp_path / "b.csv")]) == 0
    assert main([*args, "--tire-front", TIR, "--out", str(tmp_path / "f.csv")]) == 0
    header, burck = read_csv_table(tmp_path / "b.csv")
    _, front = read_csv_table(tmp_path / "f.csv")
    assert front.shape == burck.shape == (31, 19) and np.all(np.isfinite(front))
    assert np.all(np.isfinite(burck))
    i, j = header.index("Fyf"), header.index("Fyr")
    # Only the front axle's tyre changed; the rear's law is Burckhardt's at t = 0 (same state).
    assert abs(front[5, i] - burck[5, i]) > 10.0
    assert front[0, j] == burck[0, j]


def test_a_file_that_is_not_a_tir_is_refused_naming_it(tmp_path, capsys):
    bad = tmp_path / "run.csv"
    bad.write_text("t,vx\n0,25\n")
    assert main(["simulate", "--tire", str(bad), "--out", str(tmp_path / "x.csv")]) == 2
    assert "not a .tir property file" in capsys.readouterr().err


def test_nd_static_with_a_magic_formula_tire_is_refused_before_work(tmp_path, capsys):
    code = main(["montecarlo", "--runs", "1", "--estimators", "nd_static", "--tire", TIR,
                 "--no-progress", "--no-figures", "--out", str(tmp_path / "mc")])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err
    assert "'nd_static'" in err and "proportional to the normal load" in err


def test_tune_tire_errors_exit_2_before_work(tmp_path, capsys):
    base = ["tune", "--filter", "nd", "--out", str(tmp_path / "t")]
    assert main([*base, "--tune", "tire"]) == 2
    assert "--tune tire needs the Magic Formula tyre" in capsys.readouterr().err
    assert main([*base, "--tune", "q", "--tire", TIR]) == 2
    assert "tunes the tyre only (--tune tire)" in capsys.readouterr().err


def test_estimate_nd_static_with_a_magic_formula_tire_exits_2(tmp_path, capsys):
    log = tmp_path / "log.csv"
    log.write_text("t,delta,omega_f,omega_r,r,ax,ay\n0,0,75,75,0,0,0\n0.01,0,75,75,0,0,0\n")
    code = main(["estimate", "--log", str(log), "--filter", "nd_static", "--tire", TIR])
    assert code == 2
    assert "proportional to the normal load" in capsys.readouterr().err


def test_tune_init_takes_a_tir_coefficient_and_names_an_unknown_one(tmp_path, capsys):
    from vke_jax.cli.tune import _init

    assert _init("PKX1=17.35,PKY1=-12.26,q_lambda=0.1") == {"PKX1": 17.35, "PKY1": -12.26,
                                                            "q_lambda": 0.1}  # fmt: skip
    base = ["tune", "--filter", "nd", "--tune", "tire", "--tire", TIR, "--out", str(tmp_path)]
    with pytest.raises(SystemExit) as exit_info:  # an argparse error
        main([*base, "--init", "PXX9=1"])
    assert exit_info.value.code == 2
    assert "unknown --init key 'PXX9'" in capsys.readouterr().err
