"""Failure-safe (issue 19): divergence is a result with a reason, wrong units are flagged,
outputs are atomic (files and folders), shapes and parameters are checked before work, and
user errors are one-line messages. Inputs are built at test time from a short simulated log.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vke_jax import BurckhardtParams, ThesisManeuver, VehicleParams, sample_sensors, simulate
from vke_jax.cli import main
from vke_jax.estimators import default_nd_model
from vke_jax.filters.ekf import run_filter, select_signals
from vke_jax.filters.models.linear_stochastic import LinearStochasticModel, ls_initial_state
from vke_jax.io import atomic_open, staged_dir, write_csv
from vke_jax.workflows.logs import estimate, output_columns

COLUMNS = ("t", "delta", "Tb", "r", "omega_f", "omega_r", "ax", "ay")
# The ND filter with wheel-speed inputs (the registered "nd" is being reworked).
ND = "nd_inputs"


@pytest.fixture(scope="module")
def sim():
    traj = simulate(VehicleParams(), BurckhardtParams(), ThesisManeuver(), rate=100.0,
                    duration=2.0)  # fmt: skip
    z = np.asarray(sample_sensors(traj, key=jax.random.key(5)))
    cols = {"t": np.asarray(traj.ts), "delta": np.asarray(traj.inputs[:, 0]),
            "Tb": np.asarray(traj.inputs[:, 1]), "r": z[:, 0], "omega_f": z[:, 1],
            "omega_r": z[:, 2], "ax": z[:, 3], "ay": z[:, 4]}  # fmt: skip
    return {"traj": traj, "z": z, "cols": cols}


def _copy(cols):
    return {k: v.copy() for k, v in cols.items()}


def _write(path, cols, *, bom=False):
    write_csv(str(path), list(COLUMNS), np.column_stack([cols[c] for c in COLUMNS]))
    if bom:
        text = path.read_text()
        path.write_text("\ufeff" + text, encoding="utf-8")
    return str(path)


# ------------------------------------------------------------ class 1: divergence


@pytest.mark.parametrize("cause", ["spike", "gap", "ms"])
def test_divergence_says_when_and_why(sim, cause):
    cols = _copy(sim["cols"])
    if cause == "spike":
        cols["ay"][100] = 1e5
    elif cause == "gap":
        cols["t"][100:] += 1e4
    else:
        cols["t"] = cols["t"] * 1000.0
    est = estimate(cols, estimator=ND)
    # A result, never a crash; and never confident garbage: diverged, or flagged.
    assert est.diverged_row is not None or not est.fit.ok
    if est.diverged_row is not None:
        i = est.diverged_row
        assert est.diverged_time == cols["t"][i]
        assert np.isnan(est.table[i:, 1:-1]).all() and (est.column("fit_ok")[i:] == 0).all()
        checks = ("not finite", "variance is not positive", "physical range")
        assert any(c in est.diverged_reason for c in checks), est.diverged_reason
        assert "after a step of dt = " in est.diverged_reason


def test_cli_divergence_warning_has_time_and_reason(sim, tmp_path, capsys):
    cols = _copy(sim["cols"])
    cols["ay"][100] = 1e5
    out = tmp_path / "est.csv"
    log = _write(tmp_path / "log.csv", cols)
    assert main(["estimate", "--log", log, "--out", str(out), "--filter", ND]) == 1
    text = capsys.readouterr().out
    line = next(s for s in text.splitlines() if "diverged" in s)
    assert "at data row 100 (line 102) at t = 1 s: " in line and "after a step of dt" in line
    assert "ay (" in line  # the innovation that triggered it


# ------------------------------------------------------------ class 2: model fit in the CLI


def test_cli_flags_accelerations_in_g(sim, tmp_path, capsys):
    cols = _copy(sim["cols"])
    cols["ax"] /= 9.81
    cols["ay"] /= 9.81
    out = tmp_path / "est.csv"
    rc = main(["estimate", "--log", _write(tmp_path / "g.csv", cols), "--out", str(out),
               "--filter", "ls"])  # fmt: skip
    text = capsys.readouterr().out
    # The thesis LS's S is too small for its innovations to stand out (its wide margin),
    # but the data say it: the warning names the cause.
    warning = next(s for s in text.splitlines() if "warning" in s)
    assert rc == 1 and "the ls design model" in warning
    assert (
        "ax and ay look 12.5x too small" in warning
        and "given in g? Multiply them by 9.81" in warning
    )
    header = out.read_text().splitlines()[0].split(",")
    assert header == list(output_columns("ls")) and header[-1] == "fit_ok"


def test_cli_correct_log_has_no_warning(sim, tmp_path, capsys):
    out = tmp_path / "est.csv"
    rc = main(["estimate", "--log", _write(tmp_path / "ok.csv", sim["cols"]), "--out", str(out),
               "--filter", "ls"])  # fmt: skip
    assert rc == 0 and "warning" not in capsys.readouterr().out


# ------------------------------------------------------------ class 3: atomic outputs

_WRITER = """
import sys, time
from vke_jax.io import atomic_open
with atomic_open(sys.argv[1]) as handle:
    handle.write("new, half written\\n")
    handle.flush()
    print("writing", flush=True)
    time.sleep(60)
    handle.write("rest\\n")
"""


def test_writer_killed_mid_way_leaves_the_old_file(tmp_path):
    path = tmp_path / "out.csv"
    path.write_text("old, complete\n")
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(_WRITER), str(path)],
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "writing"  # the new content is on disk
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert path.read_text() == "old, complete\n"


def test_exception_while_writing_leaves_the_old_file(tmp_path):
    path = tmp_path / "out.json"
    path.write_text("old")
    with pytest.raises(RuntimeError), atomic_open(str(path)) as handle:
        handle.write("new")
        raise RuntimeError("injected")
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["out.json"]


def test_staged_folder_is_all_or_nothing(tmp_path):
    out = tmp_path / "results"
    out.mkdir()
    (out / "a.json").write_text("old a")
    (out / "b.json").write_text("old b")
    (out / "mine.txt").write_text("a user's file")
    with pytest.raises(KeyboardInterrupt), staged_dir(str(out)) as stage:
        with open(os.path.join(stage, "a.json"), "w") as handle:
            handle.write("new a")
        raise KeyboardInterrupt  # Ctrl-C before b.json is written
    assert (out / "a.json").read_text() == "old a" and (out / "b.json").read_text() == "old b"
    assert sorted(os.listdir(tmp_path)) == ["results"]  # no temporary folder left
    with staged_dir(str(out)) as stage:
        for name in ("a.json", "b.json"):
            with open(os.path.join(stage, name), "w") as handle:
                handle.write(f"new {name[0]}")
    assert (out / "a.json").read_text() == "new a" and (out / "b.json").read_text() == "new b"
    assert (out / "mine.txt").read_text() == "a user's file"
    assert sorted(os.listdir(tmp_path)) == ["results"]


def test_montecarlo_failure_while_writing_keeps_the_old_output(tmp_path, monkeypatch):
    import vke_jax.io.montecarlo as io_mc

    out = str(tmp_path / "mc")
    argv = ["montecarlo", "--runs", "2", "--estimators", "kinematic", "--rate", "100",
            "--duration", "0.6", "--no-figures", "--no-progress", "--out", out]  # fmt: skip
    assert main(argv) == 0
    before = {n: open(os.path.join(out, n)).read() for n in os.listdir(out)}
    assert sorted(before) == ["metrics.json", "runs.csv"]

    def fail(*args, **kwargs):
        raise OSError(28, "No space left on device", "runs.csv")

    monkeypatch.setattr(io_mc, "write_runs_csv", fail)
    assert main([*argv[:-1], out]) == 2  # metrics.json was written first, into the stage
    after = {n: open(os.path.join(out, n)).read() for n in os.listdir(out)}
    assert after == before
    assert sorted(os.listdir(tmp_path)) == ["mc"]


# ------------------------------------------------------------ class 4: shapes, parameters


@pytest.fixture(scope="module")
def ls_run(sim):
    model = LinearStochasticModel()
    us, zs = select_signals(model, sim["cols"])
    x0, P0 = ls_initial_state(0.1)
    return model, x0, P0, sim["traj"].ts, us, zs


def test_run_filter_checks_input_width_and_noise_sizes(ls_run):
    model, x0, P0, ts, us, zs = ls_run
    with pytest.raises(ValueError, match=r"inputs must have shape \(T, 2\) = \(len\(ts\), \['delt"):
        run_filter(model, x0, P0, ts, us[:, :1], zs)
    with pytest.raises(ValueError, match=r"measurements must have shape \(T, 5\)"):
        run_filter(model, x0, P0, ts, us, zs[:, :4])
    with pytest.raises(
        ValueError, match=r"Q \(process noise\) must have shape \(\d+, \d+\), got \(3"
    ):
        run_filter(eqx.tree_at(lambda m: m.Q, model, jnp.eye(3)), x0, P0, ts, us, zs)
    with pytest.raises(ValueError, match=r"R \(measurement noise\) must have shape \(5, 5\)"):
        run_filter(eqx.tree_at(lambda m: m.R, model, jnp.eye(2)), x0, P0, ts, us, zs)


def test_non_finite_parameters_are_rejected(tmp_path, capsys):
    with pytest.raises(ValueError, match="BurckhardtParams.c1 must be finite, got nan"):
        BurckhardtParams(c1=float("nan"))
    with pytest.raises(ValueError, match="VehicleParams.m must be finite"):
        VehicleParams(m=float("nan"))
    from vke_jax.io import save_filter_params

    path = tmp_path / "params.json"
    save_filter_params(str(path), "nd", default_nd_model())
    data = json.loads(path.read_text())
    data["tire"]["c1"] = float("nan")  # json writes NaN
    path.write_text(json.dumps(data))
    assert main(["estimate", "--log", "x.csv", "--params", str(path)]) == 2
    err = capsys.readouterr().err
    assert "c1 must be finite" in err and "Traceback" not in err


@pytest.mark.parametrize(
    ("value", "message"),
    [("nan", "offsets contain NaN or inf; give finite offsets e"),
     ("inf", "offsets contain NaN or inf; give finite offsets e"),
     ("30", "offset e = 30 in run 0 puts the filters' initial speed vx0 - e = -5 m/s")],
)  # fmt: skip
def test_reproduce_offsets_are_checked_before_work(tmp_path, capsys, value, message):
    out = tmp_path / "rep"
    argv = ["reproduce", "--seeds", "1", "--estimators", "ls", "--offsets", value, "--rate",
            "100", "--no-figures", "--out", str(out)]  # fmt: skip
    err = _error(capsys, argv)
    assert message in err
    assert not out.exists()  # checked before --out is made


# ------------------------------------------------------------ class 5: messages


def _error(capsys, argv):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 1, err
    return err


def test_out_is_a_directory_or_unwritable(sim, tmp_path, capsys):
    log = _write(tmp_path / "log.csv", sim["cols"])
    err = _error(capsys, ["estimate", "--log", log, "--out", str(tmp_path)])
    assert "is a directory; name a file" in err
    err = _error(capsys, ["simulate", "--out", str(tmp_path), "--duration", "0.1"])
    assert "is a directory; name a file" in err
    blocked = str(tmp_path / "log.csv" / "out.csv")  # under a file: cannot be created
    err = _error(capsys, ["estimate", "--log", log, "--out", blocked, "--filter", "kinematic"])
    assert "cannot create output directory" in err and "choose another --out" in err


def test_malformed_params_files(sim, tmp_path, capsys):
    log = _write(tmp_path / "log.csv", sim["cols"])
    listed = tmp_path / "list.json"
    listed.write_text("[1, 2]")
    assert "must hold a JSON object" in _error(capsys, ["estimate", "--log", log, "--params",
                                                        str(listed)])  # fmt: skip
    from vke_jax.io import save_filter_params

    path = tmp_path / "params.json"
    save_filter_params(str(path), "nd", default_nd_model())
    data = json.loads(path.read_text())
    data["tire"]["c4"] = 1.0
    path.write_text(json.dumps(data))
    err = _error(capsys, ["estimate", "--log", log, "--params", str(path)])
    assert "unknown 'tire' key(s) ['c4']; use c1, c2, c3" in err
    err = _error(capsys, ["estimate", "--log", log, "--params", str(tmp_path)])
    assert "cannot read parameter file" in err and "it is a directory" in err


def test_too_long_simulation_is_refused_before_work(tmp_path, capsys):
    err = _error(capsys, ["simulate", "--out", str(tmp_path / "s.csv"), "--duration", "1e6"])
    assert "--duration must be a time in (0, 768] s, got 1e+06" in err
    assert "max_steps" not in err


def test_csv_with_a_byte_order_mark(sim, tmp_path, capsys):
    log = _write(tmp_path / "bom.csv", sim["cols"], bom=True)
    assert open(log, "rb").read(3) == b"\xef\xbb\xbf"
    out = tmp_path / "est.csv"
    assert main(["estimate", "--log", log, "--filter", "kinematic", "--out", str(out)]) == 0
    assert out.read_text().splitlines()[0].startswith("t,vx,")


def test_tune_run_shorter_than_its_window(tmp_path, capsys):
    err = _error(capsys, ["tune", "--filter", "nd", "--tune", "burckhardt", "--duration", "0.4",
                          "--out", str(tmp_path / "t")])  # fmt: skip
    assert "--duration 0.4 s ends before the tuning window, which starts at t = 0.5 s" in err


def test_negative_start_speed_is_blamed_on_the_caller(sim):
    with pytest.raises(ValueError, match=r"vx0 = -3.0 m/s \(the start speed you passed\)"):
        estimate(sim["cols"], vx0=-3.0)
    cols = _copy(sim["cols"])
    cols["omega_f"][0] = cols["omega_r"][0] = -1.0
    with pytest.raises(ValueError, match="from the first row's wheel speeds"):
        estimate(cols)


def test_rpm_message_has_its_hint(sim):
    cols = _copy(sim["cols"])
    cols["omega_f"] = cols["omega_f"] * 60 / (2 * np.pi) * 10
    with pytest.raises(ValueError, match="looks like rpm") as info:
        estimate(cols, estimator="kinematic")
    assert "{hint}" not in str(info.value) and "--no-unit-check" in str(info.value)
