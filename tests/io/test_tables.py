"""Tables through the new readers: Parquet as a CSV, and a CSV or Parquet with a map."""

import numpy as np
import pytest

pytest.importorskip("pyarrow")
pytest.importorskip("pint")

from vke_jax.cli import main  # noqa: E402
from vke_jax.io import write_csv  # noqa: E402
from vke_jax.io.readers import open_log  # noqa: E402
from vke_jax.workflows.logs import estimate  # noqa: E402

ROWS = 50


def _si():
    t = 0.01 * np.arange(ROWS)
    return {"t": t, "delta": 0.02 + 0.01 * np.sin(t), "omega_f": 60.0 - t, "omega_r": 61.0 - t,
            "r": 0.1 * np.cos(t)}  # fmt: skip


def _parquet(path, cols, units=None):
    import pyarrow as pa
    import pyarrow.parquet as pq

    units = units or {}
    fields = [pa.field(c, pa.float64(), metadata={"unit": units[c]} if c in units else None)
              for c in cols]  # fmt: skip
    pq.write_table(pa.Table.from_arrays([pa.array(v) for v in cols.values()],
                                        schema=pa.schema(fields)), str(path))  # fmt: skip
    return str(path)


def _table(path):
    log = open_log(str(path))
    cols = log.channels([n for n in log.names()])
    return np.column_stack([next(iter(cols.values())).t, *[c.values for c in cols.values()]])


def test_parquet_without_a_map_reads_like_the_csv(tmp_path):
    cols = _si()
    log = _parquet(tmp_path / "log.parquet", cols)
    out = tmp_path / "kin.parquet"
    assert main(["estimate", "--log", log, "--filter", "kinematic", "--out", str(out)]) == 0
    ref = estimate(cols, estimator="kinematic")
    np.testing.assert_array_equal(_table(out), ref.table)


def test_csv_and_parquet_with_a_map_and_a_time_unit(tmp_path):
    si = _si()
    raw = {"time_ms": si["t"] * 1000.0, "SWA_deg": np.degrees(si["delta"]) * 15.0,
           "WF_rpm": si["omega_f"] * 60 / (2 * np.pi), "WR_kmh": si["omega_r"] * 0.33 * 3.6,
           "Yaw": si["r"]}  # fmt: skip
    cmap = tmp_path / "map.toml"
    cmap.write_text(
        '[signals.t]\nchannel = "time_ms"\nunit = "ms"\n'
        '[signals.delta]\nchannel = "SWA_deg"\nunit = "deg"\nfactor = 0.0666666666666666667\n'
        '[signals.omega_f]\nchannel = "WF_rpm"\nunit = "rpm"\n'
        '[signals.omega_r]\nchannel = "WR_kmh"\nunit = "km/h"\n'
        '[signals.r]\nchannel = "Yaw"\nunit = "rad/s"\n'
    )
    ref = estimate(si, estimator="kinematic")
    csv_log = tmp_path / "raw.csv"
    write_csv(str(csv_log), list(raw), np.column_stack(list(raw.values())))
    pq_log = _parquet(tmp_path / "raw.parquet", raw, units={"Yaw": "rad/s", "WF_rpm": "1/min"})
    for log in (str(csv_log), pq_log):
        out = tmp_path / "kin.csv"
        assert main(["estimate", "--log", log, "--channels", str(cmap), "--filter",
                     "kinematic", "--out", str(out)]) == 0  # fmt: skip
        got = _table(out)
        assert got.shape == ref.table.shape  # a table keeps its rows (no --rate)
        np.testing.assert_allclose(got, ref.table, rtol=1e-12, atol=1e-12)


def test_parquet_unit_contradicting_the_map(tmp_path, capsys):
    si = _si()
    log = _parquet(tmp_path / "log.parquet", si, units={"r": "deg/s"})
    cmap = tmp_path / "map.toml"
    cmap.write_text("".join(f'[signals.{s}]\nchannel = "{s}"\nunit = "{u}"\n' for s, u in (
        ("delta", "rad"), ("omega_f", "rad/s"), ("omega_r", "rad/s"), ("r", "rad/s"))))  # fmt: skip
    out = tmp_path / "o.csv"
    assert main(["estimate", "--log", log, "--channels", str(cmap), "--filter", "kinematic",
                 "--out", str(out)]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "signal 'r' (channel 'r' of Parquet file" in err
    assert "the map says unit = 'rad/s' but the file stores 'deg/s'" in err
    assert not out.exists()
