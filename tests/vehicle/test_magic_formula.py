"""Magic Formula 6.1 forces against an independent plain-Python implementation.

`reference_forces` below is written from Pacejka, Tire and Vehicle Dynamics (3rd ed.),
eqs 4.E1-4.E67, in the TNO/MFeval reading (ISO-W, no alpha-star, Amu = 1, LMUV = 0, no
turn slip, the curvature factors clamped at 1), one point at a time with `math`; it shares
no code with `vke_jax.vehicle.magic_formula`. The .tir file in tests/data sets every force
coefficient to a non-zero value.
"""

import itertools
import math
import pathlib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vke_jax.vehicle.magic_formula import (
    COEFFICIENT_KEYS,
    MagicFormulaParams,
    check_magic_formula,
    magic_formula_forces,
)

TIR = pathlib.Path(__file__).parent.parent / "data" / "mf61_all_coefficients.tir"


def parse_tir_plainly(path) -> dict[str, float]:
    """KEY = number pairs of a .tir file (comments after $ or !; quoted values skipped)."""
    out = {}
    for line in pathlib.Path(path).read_text().splitlines():
        if "=" not in line or line.lstrip().startswith(("$", "!", "[")):
            continue
        key, value = line.split("=", 1)
        value = value.strip()
        if value.startswith(("'", '"')):
            continue
        for mark in "$!":
            value = value.split(mark)[0]
        out[key.strip()] = float(value)
    return out


def reference_forces(kappa, alpha, gamma, Fz, c, pressure):
    """(Fx, Fy) [N] of one tyre at one point, eqs 4.E1-4.E67 (see the module docstring)."""

    def sgn(x):  # sign with sign(0) = +1 (MFeval's guard against division by zero)
        return 1.0 if x >= 0 else -1.0

    def mf(B, C, D, E, x):
        return D * math.sin(C * math.atan(B * x - E * (B * x - math.atan(B * x))))

    def g(B, C, E, x):
        return math.cos(C * math.atan(B * x - E * (B * x - math.atan(B * x))))

    L = c.get
    Fz0 = L("LFZO") * c["FNOMIN"]  # 4.E1
    dfz = (Fz - Fz0) / Fz0  # 4.E2a
    dpi = (pressure - c["NOMPRES"]) / c["NOMPRES"]  # 4.E2b
    lmux, lmuy = c["LMUX"], c["LMUY"]  # 4.E7, 4.E8 with LMUV = 0, Amu = 1
    # 4.E9 - 4.E18
    Cx = c["PCX1"] * c["LCX"]
    mux = ((c["PDX1"] + c["PDX2"] * dfz) * (1 + c["PPX3"] * dpi + c["PPX4"] * dpi**2)
           * (1 - c["PDX3"] * gamma**2) * lmux)  # fmt: skip
    Dx = mux * Fz
    Kx = (Fz * (c["PKX1"] + c["PKX2"] * dfz) * math.exp(c["PKX3"] * dfz)
          * (1 + c["PPX1"] * dpi + c["PPX2"] * dpi**2) * c["LKX"])  # fmt: skip
    Bx = Kx / (Cx * Dx + 1e-3 * sgn(Dx))
    SHx = (c["PHX1"] + c["PHX2"] * dfz) * c["LHX"]
    SVx = Fz * (c["PVX1"] + c["PVX2"] * dfz) * c["LVX"] * lmux
    kx = kappa + SHx
    sign_kx = 0.0 if kx == 0 else math.copysign(1.0, kx)
    Ex = (c["PEX1"] + c["PEX2"] * dfz + c["PEX3"] * dfz**2) * (1 - c["PEX4"] * sign_kx)
    Ex = min(Ex * c["LEX"], 1.0)
    Fx0 = mf(Bx, Cx, Dx, Ex, kx) + SVx
    # 4.E19 - 4.E30
    Kya = (c["PKY1"] * Fz0 * (1 + c["PPY1"] * dpi) * (1 - c["PKY3"] * abs(gamma))
           * math.sin(c["PKY4"] * math.atan(
               Fz / Fz0 / ((c["PKY2"] + c["PKY5"] * gamma**2) * (1 + c["PPY2"] * dpi))))
           * c["LKY"])  # fmt: skip
    SVyg = Fz * (c["PVY3"] + c["PVY4"] * dfz) * gamma * c["LKYC"] * lmuy
    Kyg0 = Fz * (c["PKY6"] + c["PKY7"] * dfz) * (1 + c["PPY5"] * dpi) * c["LKYC"]
    SHy = (c["PHY1"] + c["PHY2"] * dfz) * c["LHY"] + (Kyg0 * gamma - SVyg) / (Kya + 1e-6 * sgn(Kya))
    SVy = Fz * (c["PVY1"] + c["PVY2"] * dfz) * c["LVY"] * lmuy + SVyg
    ay = alpha + SHy
    Cy = c["PCY1"] * c["LCY"]
    muy = ((c["PDY1"] + c["PDY2"] * dfz) * (1 + c["PPY3"] * dpi + c["PPY4"] * dpi**2)
           * (1 - c["PDY3"] * gamma**2) * lmuy)  # fmt: skip
    Dy = muy * Fz
    Ey = (
        (c["PEY1"] + c["PEY2"] * dfz)
        * (1 + c["PEY5"] * gamma**2 - (c["PEY3"] + c["PEY4"] * gamma) * sgn(ay))
        * c["LEY"]
    )
    Ey = min(Ey, 1.0)
    By = Kya / (Cy * Dy + 1e-3 * sgn(Dy))
    Fy0 = mf(By, Cy, Dy, Ey, ay) + SVy
    # 4.E50 - 4.E57
    Exa = min(c["REX1"] + c["REX2"] * dfz, 1.0)
    Bxa = (c["RBX1"] + c["RBX3"] * gamma**2) * math.cos(math.atan(c["RBX2"] * kappa)) * L("LXAL")
    Gxa = g(Bxa, c["RCX1"], Exa, alpha + c["RHX1"]) / g(Bxa, c["RCX1"], Exa, c["RHX1"])
    # 4.E58 - 4.E67
    DVyk = (muy * Fz * (c["RVY1"] + c["RVY2"] * dfz + c["RVY3"] * gamma)
            * math.cos(math.atan(c["RVY4"] * alpha)))  # fmt: skip
    SVyk = DVyk * math.sin(c["RVY5"] * math.atan(c["RVY6"] * kappa)) * c["LVYKA"]
    SHyk = c["RHY1"] + c["RHY2"] * dfz
    Eyk = min(c["REY1"] + c["REY2"] * dfz, 1.0)
    Byk = ((c["RBY1"] + c["RBY4"] * gamma**2)
           * math.cos(math.atan(c["RBY2"] * (alpha - c["RBY3"]))) * c["LYKA"])  # fmt: skip
    Gyk = g(Byk, c["RCY1"], Eyk, kappa + SHyk) / g(Byk, c["RCY1"], Eyk, SHyk)
    return Gxa * Fx0, Gyk * Fy0 + SVyk


@pytest.fixture(scope="module")
def tyre():
    return MagicFormulaParams.from_tir(TIR)


@pytest.fixture(scope="module")
def coefficients():
    return parse_tir_plainly(TIR)


KAPPAS = (-0.6, -0.1, -0.02, 0.0, 0.01, 0.08, 0.3, 1.0)
ALPHAS = (-0.35, -0.05, 0.0, 0.004, 0.1, 0.5)
GAMMAS = (-0.08, 0.0, 0.05)
LOADS = (800.0, 4000.0, 7500.0)
GRID = np.array(list(itertools.product(KAPPAS, ALPHAS, GAMMAS, LOADS)))


def test_every_force_coefficient_is_in_the_file_and_non_zero(coefficients, tyre):
    for key in COEFFICIENT_KEYS:
        assert key in coefficients, key
        assert coefficients[key] != 0.0, key
        assert float(getattr(tyre, key)) == coefficients[key], key
    assert tyre.FITTYP == 61


@pytest.mark.parametrize("pressure", [None, 200000.0])
def test_forces_match_the_independent_reference(tyre, coefficients, pressure):
    """Pure slip (kappa or alpha 0), combined slip and camber, on a 432-point grid."""
    k, a, g, fz = (jnp.asarray(GRID[:, i]) for i in range(4))
    Fx, Fy = jax.jit(magic_formula_forces)(k, a, g, fz, tyre, pressure=pressure)
    p = coefficients["INFLPRES"] if pressure is None else pressure
    ref = np.array([reference_forces(*row, coefficients, p) for row in GRID])
    np.testing.assert_allclose(np.asarray(Fx), ref[:, 0], rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(np.asarray(Fy), ref[:, 1], rtol=1e-9, atol=1e-6)
    # The grid covers what it claims: both signs of each force, and pure longitudinal slip.
    assert np.ptp(np.sign(ref[:, 0])) == 2 and np.ptp(np.sign(ref[:, 1])) == 2


def test_signs_are_iso_w(tyre):
    Fx, _ = magic_formula_forces(0.05, 0.0, 0.0, 4000.0, tyre)
    _, Fy = magic_formula_forces(0.0, 0.05, 0.0, 4000.0, tyre)
    assert float(Fx) > 0 and float(Fy) < 0  # driving slip pushes; a left sideslip pulls right


def test_gradients_match_finite_differences(tyre):
    names = ("PDX1", "PKX1", "PDY1", "PKY1", "PEY1", "RBX1", "RVY1", "LMUY", "INFLPRES")
    point = (0.04, -0.03, 0.02, 3500.0)

    def f(values):
        t = eqx.tree_at(lambda m: [getattr(m, n) for n in names], tyre, list(values))
        Fx, Fy = magic_formula_forces(*point, t)
        return Fx + 2.0 * Fy

    x0 = jnp.array([float(getattr(tyre, n)) for n in names])
    grad = np.asarray(jax.grad(f)(x0))
    for i, name in enumerate(names):
        h = 1e-6 * max(abs(float(x0[i])), 1.0)
        fd = (float(f(x0.at[i].add(h))) - float(f(x0.at[i].add(-h)))) / (2 * h)
        assert grad[i] == pytest.approx(fd, rel=1e-6, abs=1e-6), name


def test_gradients_are_finite_at_zero_slip(tyre):
    def total(kappa, alpha, t):
        Fx, Fy = magic_formula_forces(kappa, alpha, 0.0, 4000.0, t)
        return Fx + Fy

    dk, da, dt = jax.grad(total, argnums=(0, 1, 2))(0.0, 0.0, tyre)
    leaves = [dk, da] + jax.tree_util.tree_leaves(dt)
    assert all(np.isfinite(np.asarray(v)).all() for v in leaves)
    assert float(dk) > 0 and float(da) < 0  # the slip and cornering stiffnesses


def test_vmap_over_a_batch_of_tyres(tyre):
    scales = jnp.array([0.6, 0.8, 1.0])
    batch = jax.tree_util.tree_map(lambda x: jnp.full(3, float(x)), tyre)
    batch = eqx.tree_at(lambda t: t.LMUX, batch, scales)
    Fx, _ = jax.vmap(lambda t: magic_formula_forces(0.3, 0.0, 0.0, 4000.0, t))(batch)
    loop = [float(magic_formula_forces(0.3, 0.0, 0.0, 4000.0,
                                       eqx.tree_at(lambda t: t.LMUX, tyre, s))[0])
            for s in (0.6, 0.8, 1.0)]  # fmt: skip
    np.testing.assert_allclose(np.asarray(Fx), loop, rtol=1e-13)


def test_tir_round_trip(tyre, tmp_path):
    out = tmp_path / "copy.tir"
    tyre.to_tir(out)
    again = MagicFormulaParams.from_tir(out)
    for key in COEFFICIENT_KEYS:
        assert float(getattr(again, key)) == float(getattr(tyre, key)), key
    text = out.read_text()
    assert "QBZ1" in text and "{radial width}" in text and "TYRESIDE" in text

    def by_section(extra):  # the writer may reorder sections, never rows within one
        return {s: [row for row in extra if row[0] == s] for s in {row[0] for row in extra}}

    assert by_section(again.extra) == by_section(tyre.extra)


def test_missing_coefficients_default_to_zero_and_scaling_to_one(tmp_path):
    path = tmp_path / "small.tir"
    path.write_text("[MODEL]\nFITTYP = 62\n[VERTICAL]\nFNOMIN = 3000 $ N\n"
                    "[LONGITUDINAL_COEFFICIENTS]\nPCX1 = 1.5\nPDX1 = 1\n"
                    "[LATERAL_COEFFICIENTS]\nPCY1 = 1.3\nPDY1 = 0.9\n")  # fmt: skip
    t = MagicFormulaParams.from_tir(path)
    assert t.FITTYP == 62 and float(t.PKX1) == 0.0 and float(t.LMUX) == 1.0
    assert float(t.LKYC) == 1.0 and float(t.RVY6) == 0.0


def _write(tmp_path, text):
    path = tmp_path / "bad.tir"
    path.write_text(text)
    return path


BASE = "[MODEL]\nFITTYP = 61\n[VERTICAL]\nFNOMIN = 4000\n[LONGITUDINAL_COEFFICIENTS]\n"


@pytest.mark.parametrize(
    "text, match",
    [
        ("just some text\nwithout sections\n", "not a .tir property file"),
        ("[MODEL]\nTYRESIDE = 'LEFT'\n", "no FITTYP"),
        ("[MODEL]\nFITTYP = 21\n[VERTICAL]\nFNOMIN = 4000\n", "MF 5.2"),
        ("[MODEL]\nFITTYP = 52\n", "FITTYP .* = 52 is not supported"),
        (BASE + "PCX1 = 1.6\nPDX1 = high\n", r"PDX1 .*line 7.* finite number, got 'high'"),
        (BASE + "PCX1 = 1.6\nPDX1 = -0.2\n", r"Dx = .* must be > 0.*PDX1"),
        (BASE + "PCX1 = 1.6\nPDX1 = 1\nPEX1 = 1.4\n", r"Ex \(slip > 0\) = 1.4 .* <= 1.*PEX1"),
        (BASE + "PCX1 = 1.6\nPDX1 = 1\nPDX1 = 1.1\n", "PDX1 is given twice"),
        ("[UNITS]\nLENGTH = 'mm'\n[MODEL]\nFITTYP = 61\n", "SI units"),
        ("[MODEL]\nFITTYP = 61\n", "no FNOMIN"),
    ],
)
def test_bad_files_are_refused_naming_the_key(tmp_path, text, match):
    with pytest.raises(ValueError, match=match):
        MagicFormulaParams.from_tir(_write(tmp_path, text))


def test_check_at_other_loads_names_the_key(tyre):
    bad = eqx.tree_at(lambda t: t.REY2, tyre, 1.0)  # Eyk = REY1 + REY2 dfz > 1 at high load
    check_magic_formula(bad, 4000.0)
    with pytest.raises(ValueError, match=r"Eyk = .* at Fz = 9000 N.*REY1"):
        check_magic_formula(bad, [4000.0, 9000.0])
