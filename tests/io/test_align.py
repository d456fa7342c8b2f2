"""Multi-rate alignment: the grid, measurements at their own samples, inputs interpolated."""

import numpy as np
import pytest

from vke_jax.io.align import align, check_time_base


def test_measurements_sit_at_their_own_samples_and_inputs_are_interpolated():
    t200, t50 = np.arange(21) * 0.005, np.arange(6) * 0.02
    a = align({"delta": (t50, 2 * t50), "r": (t200[::2], np.arange(11.0)),
               "ay": (t50, -t50)}, ["delta"])  # fmt: skip
    assert a.rate == 100.0  # the fastest signal's (r at 100 Hz)
    np.testing.assert_allclose(a.columns["t"], np.arange(11) * 0.01, atol=1e-15)
    np.testing.assert_allclose(a.columns["delta"], 2 * a.columns["t"], atol=1e-15)
    np.testing.assert_array_equal(a.columns["r"], np.arange(11.0))
    ay = a.columns["ay"]
    assert np.isnan(ay[1::2]).all()
    np.testing.assert_allclose(ay[::2], -t50, atol=1e-15)
    assert a.gaps == () and a.dropped == {"r": 0, "ay": 0}


def test_a_finer_rate_and_the_span_of_the_inputs():
    t = np.arange(11) * 0.1
    a = align({"delta": (t[2:], t[2:]), "r": (t, t)}, ["delta"], rate=20.0)
    assert a.columns["t"][0] == pytest.approx(0.2) and a.columns["t"][-1] == pytest.approx(1.0)
    assert a.columns["t"].shape == (17,)
    assert np.isnan(a.columns["r"][1::2]).all()  # r at 10 Hz on a 20 Hz grid


def test_a_coarser_rate_keeps_the_nearest_sample():
    t = np.arange(11) * 0.01
    a = align({"delta": (t, t), "r": (t + 0.001, t)}, ["delta"], rate=50.0)
    np.testing.assert_allclose(a.columns["r"], t[::2], atol=1e-15)
    assert a.dropped == {"r": 5}


def test_gaps_are_reported():
    t = np.concatenate([np.arange(10) * 0.01, 0.5 + np.arange(10) * 0.01])
    a = align({"delta": (t, t), "r": (t, t)}, ["delta"])
    assert [(g.signal, g.start, g.end) for g in a.gaps] == [("delta", 0.09, 0.5), ("r", 0.09, 0.5)]
    assert np.isnan(a.columns["r"][10:50]).all()


def test_bad_time_bases():
    with pytest.raises(ValueError, match="signal 'r': the time base goes backwards at sample 2"):
        check_time_base(np.array([0.0, 0.2, 0.1]), "signal 'r'")
    with pytest.raises(ValueError, match="the time base repeats at sample 1"):
        check_time_base(np.array([0.0, 0.0, 0.1]), "x")
    with pytest.raises(ValueError, match="sample 1 has no finite time"):
        check_time_base(np.array([0.0, np.nan]), "x")
    t = np.arange(5) * 0.1
    with pytest.raises(ValueError, match="do not overlap in time"):
        align({"delta": (t, t), "Tb": (t + 1.0, t)}, ["delta", "Tb"])
    with pytest.raises(ValueError, match="at least two present samples"):
        align({"delta": (t, np.full(5, np.nan))}, ["delta"])
