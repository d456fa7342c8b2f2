"""`vke estimate`: a simulated noisy log round trip (CSV -> estimates), chunking, errors."""

import jax
import numpy as np
import pytest
from helpers import read_csv_table

from vke_jax import BurckhardtParams, ThesisManeuver, VehicleParams, sample_sensors, simulate
from vke_jax.cli import main
from vke_jax.estimators import get_estimator
from vke_jax.filters.ekf import run_filter
from vke_jax.filters.models.linear_stochastic import LinearStochasticModel
from vke_jax.io import save_filter_params, write_csv
from vke_jax.workflows.logs import estimate, output_columns

HELD_DELTA_ROWS = (100, 900, 1700)


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    """A noisy thesis run as a log: ~10% of rows dropped (non-uniform t), some empty cells."""
    traj = simulate(VehicleParams(), BurckhardtParams(), ThesisManeuver(), rate=1000.0,
                    duration=3.0)  # fmt: skip
    z = np.asarray(sample_sensors(traj, key=jax.random.key(7)))
    rng = np.random.default_rng(0)
    keep = rng.random(z.shape[0]) > 0.1
    keep[0] = True
    cols = {
        "ay": z[:, 4], "extra": np.arange(z.shape[0], dtype=float), "t": np.asarray(traj.ts),
        "omega_r": z[:, 2], "ax": z[:, 3], "delta": np.asarray(traj.inputs[:, 0]),
        "r": z[:, 0], "omega_f": z[:, 1], "Tb": np.asarray(traj.inputs[:, 1]),
    }  # fmt: skip
    truth = {"t": np.asarray(traj.ts)[keep], "vx": np.asarray(traj.states[keep, 0]),
             "vy": np.asarray(traj.states[keep, 1])}  # fmt: skip
    cols = {k: v[keep].copy() for k, v in cols.items()}
    clean = {k: v.copy() for k, v in cols.items()}
    missing = rng.random(cols["t"].shape[0]) < 0.05
    missing[0] = False
    cols["ax"][missing] = np.nan
    cols["ay"][rng.random(missing.shape[0]) < 0.05] = np.nan
    cols["ay"][0] = clean["ay"][0]
    for i in HELD_DELTA_ROWS:
        cols["delta"][i] = np.nan
    path = str(tmp_path_factory.mktemp("log") / "drive.csv")
    write_csv(path, list(cols), np.column_stack(list(cols.values())))
    return {"path": path, "cols": cols, "truth": truth}


@pytest.fixture(scope="module")
def nd_cli(log):
    out = log["path"].replace(".csv", "_nd.csv")
    rc = main(["estimate", "--log", log["path"], "--out", out, "--chunk", "1000", "--plot"])
    header, data = read_csv_table(out)
    return {"rc": rc, "header": header, "data": data, "out": out}


def test_round_trip_matches_the_in_memory_filter(log, nd_cli):
    assert nd_cli["rc"] == 0
    assert nd_cli["header"] == list(output_columns("nd"))
    cols = log["cols"]
    delta = cols["delta"].copy()
    for i in HELD_DELTA_ROWS:  # the documented zero-order hold of a missing input
        delta[i] = delta[i - 1]
    est = get_estimator("nd")
    first = {"omega_f": cols["omega_f"][0], "omega_r": cols["omega_r"][0], "r": cols["r"][0]}
    x0, P0 = est.log_prior(first)
    us, zs = est.select_signals({**cols, "delta": delta})
    ref = run_filter(est.model, x0, P0, cols["t"], us, zs, options=est.options)
    data = nd_cli["data"]
    assert data.shape[0] == cols["t"].shape[0] > 2000
    np.testing.assert_array_equal(data[:, 0], cols["t"])
    y, s = np.asarray(ref.outputs), np.asarray(ref.outputs_std)
    expected = np.column_stack([y[:, :7], s[:, :7], y[:, 7:], s[:, 7:]])
    # The CLI ran in three chunks carrying (x, P); the reference in one run.
    columns = output_columns("nd")
    np.testing.assert_allclose(data[:, 1 : columns.index("fit_ok")], expected, rtol=1e-10,
                               atol=1e-10)  # fmt: skip


def test_round_trip_is_close_to_the_truth(log, nd_cli):
    data, truth = nd_cli["data"], log["truth"]
    window = (truth["t"] >= 0.5) & (truth["t"] <= 3.0)
    for j, q in ((1, "vx"), (2, "vy")):
        err = data[window, j] - truth[q][window]
        assert np.sqrt(np.mean(err**2)) < 0.3, q
    lam = data[:, output_columns("nd").index("lam")]
    assert np.all(np.isfinite(lam))


def test_plot_is_written(nd_cli, capsys):
    assert open(nd_cli["out"].replace(".csv", ".png"), "rb").read(4) == b"\x89PNG"


def test_arrays_api_chunked_equals_the_cli(log, nd_cli):
    est = estimate(log["cols"], chunk_size=1000)
    np.testing.assert_array_equal(est.table, nd_cli["data"])


def test_pandas_dataframe(log, nd_cli):
    pd = pytest.importorskip("pandas")
    est = estimate(pd.DataFrame(log["cols"]), chunk_size=1000)
    np.testing.assert_array_equal(est.table, nd_cli["data"])
    assert list(est.to_pandas().columns) == list(output_columns("nd"))


def test_ls_and_kinematic(log, tmp_path):
    out = str(tmp_path / "ls.csv")
    assert main(["estimate", "--log", log["path"], "--filter", "ls", "--out", out]) == 0
    header, data = read_csv_table(out)
    assert header == list(output_columns("ls"))
    # vx, vy are unobservable in the LS model: their std is empty (NaN), not the prior's.
    unobservable = [header.index(c) for c in ("vx_std", "vy_std")]
    assert np.isnan(data[:, unobservable]).all()
    assert np.all(np.isfinite(np.delete(data, unobservable, axis=1)))
    out = str(tmp_path / "kin.csv")
    assert main(["estimate", "--log", log["path"], "--filter", "kinematic", "--out", out]) == 0
    header, data = read_csv_table(out)
    assert np.isnan(data[:, header.index("vx_std")]).all()
    assert np.isfinite(data[:, header.index("vx")]).all()


def test_bad_log_is_exit_code_2(tmp_path, capsys):
    path = tmp_path / "bad.csv"
    path.write_text("t,delta,omega_f,r,ax,ay\n" + "0,0,75,0,0,0\n" * 20)
    assert main(["estimate", "--log", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vke estimate: error: ") and "missing column(s) ['omega_r']" in err
    assert "Traceback" not in err
    # --filter takes any registered estimator name; an unknown one is a user error.
    assert main(["estimate", "--log", str(path), "--filter", "ukf"]) == 2
    err = capsys.readouterr().err
    assert "filter must be one of ['kinematic', 'ls', 'nd'" in err and "'ukf'" in err


def test_params_of_the_wrong_filter(log, tmp_path, capsys):
    params = str(tmp_path / "params.json")
    save_filter_params(params, "ls", LinearStochasticModel())
    assert main(["estimate", "--log", log["path"], "--filter", "nd", "--params", params]) == 2
    assert "holds a 'ls' model, but --filter is 'nd'" in capsys.readouterr().err
    assert main(["estimate", "--log", log["path"], "--out", log["path"]]) == 2
    assert "--out must differ from --log" in capsys.readouterr().err
