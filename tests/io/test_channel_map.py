"""Channel maps: TOML parsing, pint conversions, stored-unit checks, several channels."""

import numpy as np
import pytest

pytest.importorskip("pint")

from vke_jax.io.channel_map import (  # noqa: E402
    check_stored_unit,
    load_channel_map,
    parse_channel_map,
    read_signals,
    si_scale,
)
from vke_jax.io.readers import Channel, LogFile  # noqa: E402


def test_parse_a_map(tmp_path):
    path = tmp_path / "map.toml"
    text = '[signals.omega_f]\nchannel = ["FL", "FR"]\nunit = "km/h"\n'
    path.write_text(text + '[signals.delta]\nchannel = "SWA"\nunit = "deg"\nfactor = -0.0625\n')
    m = load_channel_map(str(path))
    assert m.signals["omega_f"].channels == ("FL", "FR")
    assert m.signals["delta"].factor == -0.0625 and m.signals["delta"].unit == "deg"
    assert m.to_dict()["omega_f"] == {"channel": ["FL", "FR"], "unit": "km/h", "factor": 1.0}


@pytest.mark.parametrize(
    "data, match",
    [
        ({}, "has no \\[signals.NAME\\] tables"),
        ({"signals": {"ax": {"channel": "A"}}, "units": {}}, "unknown table\\(s\\) \\['units'\\]"),
        ({"signals": {"steer": {"channel": "A"}}}, "\\[signals.steer\\]: unknown signal"),
        ({"signals": {"ax": {"channel": 3}}}, "channel must be a name or a list of names"),
        ({"signals": {"ax": {"channel": []}}}, "channel must be a name or a list of names"),
        ({"signals": {"ax": {"channel": "A", "unit": 9.81}}}, "unit must be a string"),
        ({"signals": {"ax": {"channel": "A", "factor": 0}}}, "factor must be a finite non-zero"),
        ({"signals": {"ax": {"channel": "A", "scale": 2}}}, "unknown key\\(s\\) \\['scale'\\]"),
        ({"signals": {"t": {"channel": ["a", "b"]}}}, "the time is one column"),
    ],
)
def test_bad_maps(data, match):
    with pytest.raises(ValueError, match=match):
        parse_channel_map(data)


def test_bad_toml_and_missing_file(tmp_path):
    path = tmp_path / "map.toml"
    path.write_text("[signals.ax\n")
    with pytest.raises(ValueError, match="is not valid TOML"):
        load_channel_map(str(path))
    with pytest.raises(ValueError, match="does not exist"):
        load_channel_map(str(tmp_path / "none.toml"))


def test_si_scales():
    assert si_scale("deg", "delta", Rw=0.33, where="") == pytest.approx(np.pi / 180, rel=1e-15)
    assert si_scale("rpm", "omega_r", Rw=0.33, where="") == pytest.approx(2 * np.pi / 60)
    assert si_scale("km/h", "omega_f", Rw=0.3, where="") == pytest.approx(1 / 3.6 / 0.3)
    assert si_scale("standard_gravity", "ax", Rw=0.33, where="") == 9.80665
    assert si_scale("kN*m", "Tb", Rw=0.33, where="") == pytest.approx(1000.0)
    assert si_scale("ms", "t", Rw=0.33, where="") == pytest.approx(1e-3)
    with pytest.raises(ValueError, match="r needs an angular rate"):
        si_scale("km/h", "r", Rw=0.33, where="")  # only wheel speeds take a speed


def test_stored_units():
    check_stored_unit("standard_gravity", "g", where="x")  # "g" in a log is gravity
    check_stored_unit("rpm", "U/min", where="x")
    check_stored_unit("deg/s", "°/s", where="x")
    check_stored_unit("deg", "", where="x")  # nothing stored: nothing to contradict
    check_stored_unit("deg", "Grad Celsius?", where="x")  # unreadable: no check
    with pytest.raises(ValueError, match="the map says unit = 'km/h' but the file stores 'm/s'"):
        check_stored_unit("km/h", "m/s", where="x")


class _Fake(LogFile):
    """Two wheel-speed channels on different time bases."""

    path, kind, timed = "fake.mf4", "MDF 4.10", True

    def __init__(self):
        t1, t2 = np.arange(5) * 0.1, np.arange(9) * 0.05 + 0.05
        self._c = {"FL": Channel("FL", "km/h", t1, 36.0 * np.ones(5)),
                   "FR": Channel("FR", "km/h", t2, 36.0 + 36.0 * t2)}  # fmt: skip

    def names(self):
        return list(self._c)

    def info(self):
        return []

    def channels(self, names):
        return {n: self._c[n] for n in names}


def test_several_channels_are_averaged_on_the_first_ones_times():
    m = parse_channel_map({"signals": {"omega_f": {"channel": ["FL", "FR"]}}})
    sig = read_signals(_Fake(), m, ["t", "omega_f"], Rw=0.5)["omega_f"]
    np.testing.assert_array_equal(sig.t, np.arange(5) * 0.1)
    # FL: 10 m/s; FR interpolated: 10 + 10 t m/s (NaN at t = 0, before FR's first sample)
    expected = (10.0 + (10.0 + 10.0 * sig.t)) / 2 / 0.5
    assert np.isnan(sig.values[0])
    np.testing.assert_allclose(sig.values[1:], expected[1:], rtol=1e-12)
    assert "signal 'omega_f' (channel ['FL', 'FR'] of MDF 4.10 file 'fake.mf4')" == sig.source
