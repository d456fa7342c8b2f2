"""`vke reproduce`: the summary.json / summary.md contract, figures, and argument errors.

The runs use 2 seeds x 2 offsets at the full 3 s and 1 kHz: the same sizes as the small run
of tests/test_reproduce.py, so the session compiles that program once."""

import json
import os

import pytest

from vke_jax.cli import main
from vke_jax.estimators import get_estimator

ARGS = ["reproduce", "--seeds", "2", "--offsets", "0.1,1"]
ESTIMATORS = ("kinematic", "ls", "nd", "nd_thesis")
ALL = {"vx", "vy", "r", "Fxf", "Fyf", "Fxr", "Fyr"}


@pytest.fixture(scope="module")
def no_figures(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    assert main([*ARGS, "--out", str(out), "--no-figures"]) == 0
    return out


def test_summary_json_contract(no_figures):
    with open(no_figures / "summary.json") as handle:
        summary = json.load(handle)
    assert set(summary) == {"mode", "window", "rate_hz", "seeds", "results", "results_full",
                            "consistency"}  # fmt: skip
    rows = summary["consistency"]
    assert [(r["estimator"], r["e"]) for r in rows] == [
        (name, e) for name in ESTIMATORS for e in (0.1, 1.0)
    ]
    for row in rows:
        est = get_estimator(row["estimator"])
        expected = set()  # the kinematic estimator: no covariance, no std
        if est.model is not None:  # NaN std (unobservable) is absent
            lam = {"lam"} if est.has_lambda else set()
            expected = (set(est.reported) - set(est.unobservable)) | lam
        if row["diverged"] < row["runs"]:
            assert set(row["quantities"]) == expected, row
        for stats in row["quantities"].values():
            assert set(stats) == {"cover3", "msz"} and 0 <= stats["cover3"] <= 1
    assert summary["mode"] == "continuous-discrete"
    assert summary["window"] == [0.5, 3.0]
    assert summary["rate_hz"] == 1000.0 and summary["seeds"] == 2
    for key in ("results", "results_full"):
        rows = summary[key]
        assert [(r["estimator"], r["e"]) for r in rows] == [
            (name, e) for name in ESTIMATORS for e in (0.1, 1.0)
        ]
        for row in rows:
            assert {"estimator", "e", "rmse", "rmse_std", "diverged"} <= set(row)
            expected = {"vx", "vy"} if row["estimator"] == "kinematic" else ALL
            assert set(row["rmse"]) == expected and set(row["rmse_std"]) == expected
            assert isinstance(row["diverged"], int) and 0 <= row["diverged"] <= 2
        for row in rows:
            if row["estimator"] != "nd_thesis":
                assert row["diverged"] == 0
                assert all(isinstance(v, float) and v >= 0 for v in row["rmse"].values())


def test_summary_md_has_the_claims(no_figures):
    text = (no_figures / "summary.md").read_text()
    assert text.startswith("# Thesis reproduction")
    assert "## The thesis' claims (MODEL.md section 8)" in text
    assert "*at e = 0.1, ND tracks vy, r and the forces better than LS" in text
    assert "*at e = 1, ND tracks everything better than LS*" in text
    assert "### Window [0.5, 3] s" in text and "### Whole run [0, 3] s" in text
    assert not [f for f in os.listdir(no_figures) if f.endswith(".png")]


@pytest.fixture(scope="module")
def continuous(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce_continuous")
    args = [*ARGS, "--out", str(out), "--no-figures", "--mode", "continuous",
            "--max-steps", "20000"]  # fmt: skip
    assert main(args) == 0
    with open(out / "summary.json") as handle:
        return json.load(handle), (out / "summary.md").read_text()


def test_continuous_mode_summary_json(continuous):
    summary, _ = continuous
    assert summary["mode"] == "continuous"
    assert {"results", "results_full", "results_continuous_discrete", "step_statistics",
            "thesis_table3", "solver"} <= set(summary)  # fmt: skip
    assert summary["solver"] == {"solver": "Dopri5", "rtol": 8e-4, "atol": 8e-4,
                                 "form": "information", "max_steps": 20000}  # fmt: skip
    pairs = [(name, e) for name in ESTIMATORS for e in (0.1, 1.0)]
    assert [(r["estimator"], r["e"]) for r in summary["results"]] == pairs
    assert [(r["estimator"], r["e"]) for r in summary["results_continuous_discrete"]] == pairs
    stats = summary["step_statistics"]
    assert [(r["estimator"], r["e"]) for r in stats] == pairs[2:]  # no kinematic solve
    results = {(r["estimator"], r["e"]): r for r in summary["results"]}
    for row in stats:
        assert row["runs"] == 2 and len(row["failures"]) == row["failed"]
        # A failed solve is counted as a divergence, never reported as a finite RMSE.
        assert results[(row["estimator"], row["e"])]["diverged"] >= row["failed"]
        if row["estimator"] != "nd_thesis":
            assert row["failed"] == 0 and row["t_end_min"] == 3.0
            assert 0 < row["min_step"] <= row["mean_step"] <= 1e-3
            assert row["accepted_mean"] >= 3000  # at least one step per sample
        for line in row["failures"]:
            assert line.startswith(f"{row['estimator']} e={row['e']:g} seed ")
            assert "maximum number of solver steps" in line
    assert summary["thesis_table3"]["nd"]["min_step"] == 1.91e-18
    # The default ND agrees between the modes to a few cm/s.
    other = {(r["estimator"], r["e"]): r for r in summary["results_continuous_discrete"]}
    for e in (0.1, 1.0):
        a, b = results[("nd", e)]["rmse"], other[("nd", e)]["rmse"]
        assert abs(a["vx"] - b["vx"]) < 0.03 and abs(a["vy"] - b["vy"]) < 0.03


def test_continuous_mode_summary_md(continuous):
    _, text = continuous
    assert "Filters integrated in continuous mode." in text
    assert "## Continuous vs continuous-discrete" in text
    assert "## Step statistics (cf. the thesis' Table 3)" in text
    side = text.split("## Continuous vs continuous-discrete")[1].split("## Step statistics")[0]
    row = side.split("| nd | 0.1 | ")[1].split("\n")[0]
    assert row.count(" / ") == 8  # seven quantities and the divergence counts
    assert "| 1.91e-18 | 3.2e-05 |" in text


def test_bad_continuous_tolerance_exit_code_2(tmp_path, capsys):
    assert main([*ARGS, "--out", str(tmp_path), "--mode", "continuous", "--rtol", "0"]) == 2
    assert "--rtol and --atol must be > 0" in capsys.readouterr().err


def test_figures(tmp_path, capsys):
    assert main([*ARGS, "--out", str(tmp_path)]) == 0
    pngs = sorted(f for f in os.listdir(tmp_path) if f.endswith(".png"))
    assert {"fig03_inputs.png", "fig04_true_states.png", "fig05_path.png",
            "fig06_kinematic.png"} <= set(pngs)  # fmt: skip
    for tag in ("e0p1", "e1"):
        assert f"fig_states_{tag}.png" in pngs and f"fig_forces_{tag}.png" in pngs
    assert all(os.path.getsize(tmp_path / f) > 1000 for f in pngs)
    assert (tmp_path / "summary.json").exists() and (tmp_path / "summary.md").exists()
    assert "and figures" in capsys.readouterr().out


def test_bad_seeds_exit_code_2(tmp_path, capsys):
    assert main(["reproduce", "--seeds", "0", "--out", str(tmp_path)]) == 2
    assert "vke reproduce: error: --seeds must be >= 1, got 0." in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        main(["reproduce", "--seeds", "two", "--out", str(tmp_path)])
    assert info.value.code == 2
    assert not (tmp_path / "summary.json").exists()


def test_bad_offsets_and_rate(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["reproduce", "--offsets", "0.1,x", "--out", str(tmp_path)])
    assert info.value.code == 2
    assert "offsets must be numbers like 0.1,0.3" in capsys.readouterr().err
    assert main(["reproduce", "--rate", "0", "--out", str(tmp_path)]) == 2
    assert "--rate must be > 0 Hz" in capsys.readouterr().err
