"""`vke tune`: the contracted files and keys, loading params.json elsewhere, bad input."""

import json
import os

import numpy as np
import pytest

from vke_jax.cli import main
from vke_jax.io import load_filter_params


@pytest.fixture(scope="module")
def tuned_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune")
    code = main(["tune", "--filter", "ls", "--tune", "q,r", "--loss", "rmse", "--rate", "100",
                 "--train-seeds", "2", "--test-seeds", "2", "--steps", "3", "--lr", "0.2",
                 "--scales", "vy=0.05", "--out", str(out), "--no-progress"])  # fmt: skip
    assert code == 0
    return out


def test_writes_params_report_and_figure(tuned_dir):
    report = json.loads((tuned_dir / "report.json").read_text())
    for key in ("loss", "train", "test", "rmse_test_before", "rmse_test_after", "steps"):
        assert key in report
    assert set(report["train"]) == {"before", "after"} == set(report["test"])
    assert report["steps"] == 3 and report["loss"] == "rmse"
    assert report["scales"]["vy"] == 0.05 and report["scales"]["vx"] == 0.1
    assert report["train"]["after"] < report["train"]["before"]
    assert set(report["rmse_test_after"]) == {"vx", "vy", "r", "Fxf", "Fyf", "Fxr", "Fyr"}
    assert os.path.getsize(tuned_dir / "tuning.png") > 1000
    kind, model = load_filter_params(str(tuned_dir / "params.json"))
    assert kind == "ls"
    assert np.allclose(np.asarray(model.Q), np.asarray(report["tuned"]["Q"]))


@pytest.mark.slow
def test_reproduce_uses_tuned_params(tuned_dir, tmp_path):
    out = tmp_path / "rep"
    params = str(tuned_dir / "params.json")
    code = main(["reproduce", "--params", params, "--seeds", "1", "--offsets", "0.5",
                 "--rate", "100", "--no-figures", "--out", str(out)])  # fmt: skip
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert any(r["estimator"] == "ls" for r in summary["results"])


@pytest.mark.parametrize(
    "argv, message",
    [(["--lr", "0"], "--lr must be > 0"), (["--train-seeds", "0"], "training set is empty"),
     (["--filter", "ls", "--tune", "burckhardt"], "needs the ND filter")],
)  # fmt: skip
def test_bad_input_exits_2(tmp_path, capsys, argv, message):
    base = {"--filter": "ls", "--tune": "q", "--out": str(tmp_path)}
    for flag, value in zip(argv[::2], argv[1::2], strict=True):
        base[flag] = value
    args = ["tune"] + [x for kv in base.items() for x in kv]
    assert main(args) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    "scales, message",
    [("vz=1", "unknown --scales key 'vz'"), ("vx=0", "--scales vx must be > 0"),
     ("vx=fast", "--scales vx needs a number")],
)  # fmt: skip
def test_bad_scales_are_named(tmp_path, capsys, scales, message):
    with pytest.raises(SystemExit) as exit_info:
        main(["tune", "--filter", "ls", "--tune", "q", "--scales", scales, "--out", str(tmp_path)])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_bad_params_file(tmp_path):
    bad = tmp_path / "params.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_filter_params(str(bad))
    bad.write_text(json.dumps({"filter": "xx"}))
    with pytest.raises(ValueError, match="'filter' must be 'ls' or 'nd'"):
        load_filter_params(str(bad))
    with pytest.raises(ValueError, match="does not exist"):
        load_filter_params(str(tmp_path / "missing.json"))


def test_rmse_table_lists_every_label_and_quantity():
    from vke_jax.cli.tune import format_rmse_table

    rows = {"before": {"vx": 0.4384, "vy": 0.5633}, "after": {"vx": 0.4346, "vy": 0.5639}}
    lines = format_rmse_table(rows, names=("vx", "vy")).splitlines()
    assert lines[0].split() == ["held-out", "RMSE", "vx", "vy"]
    assert lines[1].split() == ["before", "0.4384", "0.5633"]
    assert lines[2].split() == ["after", "0.4346", "0.5639"]


def test_nll_settings_defaults_and_overrides():
    from vke_jax.cli.tune import nll_settings

    nd = nll_settings("nd", "nll", None, None, 1000.0)
    assert nd == {"dof": 5.0, "wheel_speed_smoothing_s": 0.036, "wheel_speed_smoothing": 37}
    raw = nll_settings("nd", "nll", np.inf, 0.0, 250.0)  # --nll-dof gaussian, raw speeds
    assert raw["dof"] is None and raw["wheel_speed_smoothing"] == 1
    ls = nll_settings("ls", "nll", None, None, 250.0)
    assert ls["dof"] is None and ls["wheel_speed_smoothing"] == 1
    assert nll_settings("ls", "rmse", None, None, 250.0)["dof"] is None
    with pytest.raises(ValueError, match="LS filter measures them"):
        nll_settings("ls", "nll", None, 0.036, 250.0)
    with pytest.raises(ValueError, match="apply to --loss nll only"):
        nll_settings("nd", "rmse", 5.0, None, 250.0)


@pytest.mark.parametrize(
    "flag, value, message",
    [("--nll-dof", "many", "--nll-dof needs a number or 'gaussian'"),
     ("--nll-dof", "-1", "--nll-dof must be > 0"),
     ("--smooth-wheel-speeds", "-0.1", "needs a time >= 0 s")],
)  # fmt: skip
def test_bad_nll_flags_are_named(tmp_path, capsys, flag, value, message):
    with pytest.raises(SystemExit) as exit_info:
        main(["tune", "--filter", "nd", "--tune", "burckhardt", "--loss", "nll", flag, value,
              "--out", str(tmp_path)])  # fmt: skip
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
