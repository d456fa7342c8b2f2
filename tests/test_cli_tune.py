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
    car = out.parent / "thesis_car.toml"  # the thesis' car, written out: --vehicle
    car.write_text("m = 1301.0\nRw = 0.33\n")
    code = main(["tune", "--filter", "ls", "--tune", "q,r", "--loss", "rmse", "--rate", "100",
                 "--train-seeds", "2", "--test-seeds", "2", "--steps", "3", "--lr", "0.2",
                 "--scales", "vy=0.05", "--out", str(out), "--no-progress",
                 "--vehicle", str(car), "--hold", "q_Fyr_dd"])  # fmt: skip
    assert code == 0
    return out


def test_writes_params_report_and_figure(tuned_dir):
    report = json.loads((tuned_dir / "report.json").read_text())
    for key in ("loss", "train", "test", "rmse_test_before", "rmse_test_after", "steps"):
        assert key in report
    assert set(report["train"]) == {"before", "after"} == set(report["test"])
    assert report["steps"] == 3 and report["loss"] == "rmse"
    assert report["maneuvers"] == ["thesis"] and "rmse_test_by_maneuver" not in report
    assert report["vehicle"]["vehicle"]["m"] == 1301.0  # the --vehicle record
    assert report["scales"]["vy"] == 0.05 and report["scales"]["vx"] == 0.1
    assert report["train"]["after"] < report["train"]["before"]
    assert set(report["rmse_test_after"]) == {"vx", "vy", "r", "Fxf", "Fyf", "Fxr", "Fyr"}
    assert os.path.getsize(tuned_dir / "tuning.png") > 1000
    kind, model = load_filter_params(str(tuned_dir / "params.json"))
    assert kind == "ls"
    assert np.allclose(np.asarray(model.Q), np.asarray(report["tuned"]["Q"]))
    # --hold: Fyr_dd's walk (state 16) kept at the default 0.1 (to the log-transform's
    # rounding), the other entries moved.
    assert report["held"] == ["q_Fyr_dd"] and abs(float(model.Q[16, 16]) - 0.1) < 1e-15
    assert np.all(np.diagonal(np.asarray(model.Q))[:16] != 0.1)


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


@pytest.mark.parametrize("maneuvers", ["thesis,slalom", "thesis,thesis", ","])
def test_bad_maneuvers_are_named(tmp_path, capsys, maneuvers):
    with pytest.raises(SystemExit) as exit_info:
        main(["tune", "--filter", "ls", "--tune", "q", "--maneuvers", maneuvers,
              "--out", str(tmp_path)])  # fmt: skip
    assert exit_info.value.code == 2
    assert "need distinct manoeuvres from thesis, step-steer" in capsys.readouterr().err


def test_bad_params_file(tmp_path):
    bad = tmp_path / "params.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_filter_params(str(bad))
    bad.write_text(json.dumps({"filter": "xx"}))
    with pytest.raises(ValueError, match="'filter' must name a registered filter") as info:
        load_filter_params(str(bad))
    for name in ("'ls'", "'nd'", "'nd_thesis'", "'nd_static'"):
        assert name in str(info.value)
    bad.write_text(json.dumps({"filter": "kinematic"}))  # registered, but no design model
    with pytest.raises(ValueError, match="'filter' must name a registered filter"):
        load_filter_params(str(bad))
    bad.write_text(json.dumps({"filter": "nd", "Q": 0.0, "R": [1e-5, 0.01, 0.01]}))
    with pytest.raises(ValueError, match="lacks the key 'tire'"):
        load_filter_params(str(bad))
    bad.write_text(json.dumps({"filter": "ls", "Q": 0.1, "R": [1.0, -1.0, 1.0, 1.0, 1.0]}))
    with pytest.raises(ValueError, match="R must be positive definite"):
        load_filter_params(str(bad))
    with pytest.raises(ValueError, match="does not exist"):
        load_filter_params(str(tmp_path / "missing.json"))


def test_rmse_table_lists_every_label_and_quantity():
    from vke_jax.workflows.tuning import format_rmse_table

    rows = {"before": {"vx": 0.4384, "vy": 0.5633}, "after": {"vx": 0.4346, "vy": 0.5639}}
    lines = format_rmse_table(rows, names=("vx", "vy")).splitlines()
    assert lines[0].split() == ["held-out", "RMSE", "vx", "vy"]
    assert lines[1].split() == ["before", "0.4384", "0.5633"]
    assert lines[2].split() == ["after", "0.4346", "0.5639"]


def test_nll_settings_defaults_and_overrides():
    from vke_jax.workflows.tuning import nll_settings

    # The ND filter with wheel-speed inputs gets the robust NLL; the default nd, whose wheel
    # speeds are states measured with their noise, the plain Gaussian one.
    nd = nll_settings("nd_inputs", "nll", None, None, 1000.0)
    assert nd == {"dof": 5.0, "wheel_speed_smoothing_s": 0.036, "wheel_speed_smoothing": 37}
    raw = nll_settings("nd_inputs", "nll", np.inf, 0.0, 250.0)  # --nll-dof gaussian, raw
    assert raw["dof"] is None and raw["wheel_speed_smoothing"] == 1
    states = nll_settings("nd", "nll", None, None, 1000.0)
    assert states["dof"] is None and states["wheel_speed_smoothing"] == 1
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


@pytest.mark.parametrize("name", ["nd_static", "nd_thesis", "nd", "nd_inputs", "ls"])
def test_params_round_trip_for_every_registered_filter(tmp_path, name):
    import equinox as eqx

    from vke_jax import get_estimator
    from vke_jax.io import save_filter_params

    model = get_estimator(name).model
    n = model.Q.shape[0]
    model = eqx.tree_at(lambda m: m.Q, model, model.Q + 1e-3 * np.eye(n))
    if hasattr(model, "tire"):
        model = eqx.tree_at(lambda m: m.tire, model, model.tire.with_unit_c1())
        model = eqx.tree_at(lambda m: m.tire.c2, model, 21.5)
    path = str(tmp_path / "params.json")
    save_filter_params(path, get_estimator(name), model)
    data = json.loads(open(path).read())
    inputs = hasattr(model, "wheel_speed_noise")  # wheel speeds as inputs (not nd's states)
    keys = ["filter", "Q", "R"] + (["tire"] if name != "ls" else []) + (
        ["wheel_speed_noise"] if inputs else [])  # fmt: skip
    assert list(data) == keys and data["filter"] == name
    kind, loaded = load_filter_params(path)
    assert kind == name and type(loaded) is type(model)
    np.testing.assert_array_equal(np.asarray(loaded.Q), np.asarray(model.Q))
    np.testing.assert_array_equal(np.asarray(loaded.R), np.asarray(model.R))
    if hasattr(model, "tire"):
        assert float(loaded.tire.c2) == 21.5 and float(loaded.tire.c1) == 1.0
    if inputs:
        noise = model.wheel_speed_noise
        assert (loaded.wheel_speed_noise is None) == (noise is None)
        if noise is not None:
            np.testing.assert_array_equal(np.asarray(loaded.wheel_speed_noise), noise)
    assert eqx.tree_equal(loaded.vehicle, model.vehicle)


def test_save_params_needs_a_registered_filter(tmp_path):
    from vke_jax import get_estimator
    from vke_jax.io import save_filter_params

    nd = get_estimator("nd")
    with pytest.raises(ValueError, match="not a registered filter estimator"):
        save_filter_params(str(tmp_path / "p.json"), nd.replace(name="nd_mine"), nd.model)
    with pytest.raises(ValueError, match="unknown estimator.*xx"):
        save_filter_params(str(tmp_path / "p.json"), "xx", nd.model)


def test_filter_choices_come_from_the_registry(tmp_path, capsys):
    # nd_static is accepted (the run stops at the first argument check), kinematic is not.
    base = ["tune", "--tune", "q", "--lr", "0", "--out", str(tmp_path)]
    assert main(base + ["--filter", "nd_static"]) == 2
    assert "--lr must be > 0" in capsys.readouterr().err
    assert main(base + ["--filter", "kinematic"]) == 2
    assert "--filter kinematic has no design model to tune" in capsys.readouterr().err
    assert main(base + ["--filter", "ukf"]) == 2
    assert "unknown estimator(s) ['ukf']" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, message",
    [(["--filter", "ls", "--init", "c1=0.8"], "--init c1 applies to a filter with a tire"),
     (["--filter", "ls", "--init", "q_lambda=1e-3"], "--init q_lambda applies to a filter "
      "with a state lam"),
     (["--filter", "ls", "--tune", "lambda-noise"], "needs the ND filter"),
     (["--filter", "ls", "--hold", "q_tau_f"], "--hold q_tau_f: ls's design model has no "
      "such entry"),
     (["--filter", "ls", "--hold", "r_ax"], "--hold r_ax holds an entry of R, which is not "
      "tuned: add r to --tune"),
     (["--filter", "ls", "--init", "q_lam=1e-3"], "--init q_lam: ls's design model has no "
      "such entry"),
     (["--filter", "ls", "--loss", "nll", "--smooth-wheel-speeds", "0.03"],
      "the LS filter measures them")],
)  # fmt: skip
def test_capability_errors_exit_2(tmp_path, capsys, argv, message):
    base = {"--tune": "q", "--out": str(tmp_path)}
    for flag, value in zip(argv[::2], argv[1::2], strict=True):
        base[flag] = value
    assert main(["tune"] + [x for kv in base.items() for x in kv]) == 2
    assert message in capsys.readouterr().err


def test_the_documented_nd_noise_command_parses_and_starts_at_its_grid_point():
    """docs/model.md's command behind `DEFAULT_ND_Q` stays runnable: it parses, starts at the
    grid point it names and holds the torques' walk at the shipped value."""
    import pathlib
    import re
    import shlex

    from vke_jax.cli import build_parser
    from vke_jax.estimators import DEFAULT_ND_Q
    from vke_jax.workflows.tuning import held_entries, initial_model

    docs = (pathlib.Path(__file__).parents[1] / "docs" / "model.md").read_text()
    block = re.search(r"```bash\n(vke tune --filter nd --tune q --loss consistency.*?)```",
                      docs, re.S)  # fmt: skip
    assert block is not None
    argv = shlex.split(block.group(1).replace("\\\n", " "))[1:]
    args = build_parser().parse_args(argv)
    assert args.filter == "nd" and args.loss == "consistency" and len(args.maneuvers) == 4
    start = np.diagonal(np.asarray(initial_model(args.filter, args.tune, args.init).Q))
    names = ("vx", "vy", "r", "z_s", "z_s_dot", "theta", "theta_dot", "omega_f", "omega_r",
             "lam", "tau_f", "tau_r")  # fmt: skip
    np.testing.assert_array_equal(start, [args.init[f"q_{n}"] for n in names])
    held = held_entries(args.filter, args.tune, args.hold)["Q"]
    assert [names[i] for i in held.nonzero()[0]] == ["tau_f", "tau_r"]
    assert all(args.init[f"q_{n}"] == DEFAULT_ND_Q[n] for n in ("tau_f", "tau_r"))
