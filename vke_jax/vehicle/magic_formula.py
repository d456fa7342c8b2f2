"""Magic Formula 6.1/6.2 steady-state tyre forces and the `.tir` property file.

The force model is Pacejka's (Tire and Vehicle Dynamics, 3rd ed., 2012, eqs 4.E1-4.E67) in
the form MFeval and TNO MF-Tyre evaluate it (ISO-W axes, `useAlphaStar` off, Amu = 1):

- pure slip: Fx0 (4.E9-4.E18) and Fy0 (4.E19-4.E30) with their load (dfz), inflation
  pressure (dpi) and camber (gamma) terms;
- combined slip: the weighting functions Gxa (4.E50-4.E57) and Gyk (4.E58-4.E65) and the
  kappa-induced side force SVyk (4.E66-4.E67);
- every force scaling factor (LFZO, LCX, LMUX, LEX, LKX, LHX, LVX, LCY, LMUY, LEY, LKY,
  LKYC, LHY, LVY, LXAL, LYKA, LVYKA).

Left out, as a steady-state force model for a forward-rolling wheel can leave them: turn
slip (all zeta_i = 1), the low-speed corrections below VXLOW and the input saturation of
MFeval's limit checks (KPUMIN/KPUMAX, ALPMIN/ALPMAX, FZMIN/FZMAX, ...), the slip-speed
friction decay (LMUV = 0), backward running (Vcx < 0), the moments Mx, My, Mz and the
loaded/effective radius. What MFeval's limit check does keep here is the clamp of the
curvature factors at 1 (Ex, Ey, Exa, Eyk <= 1); `check_magic_formula` reports a coefficient
set that needs the clamp (or has a non-positive peak Dx, Dy or shape factor) at given loads.

Everything numeric in `MagicFormulaParams` is a pytree leaf, so `jit`, `vmap` (a batch of
tyres) and `grad` (with respect to any coefficient) go through `magic_formula_forces`. The
formula is smooth in kappa and alpha through zero slip (no 0/0), so the gradients are
finite there; the only divisions are by Cx Dx + eps, Cy Dy + eps, Kya + eps (MFeval's
epsilons, with sign(0) taken as +1) and by the nominal load and pressure.
"""

import dataclasses
import math
import os
import re

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._checks import is_concrete
from .._types import Array, Float, ScalarLike

# MFeval's singularity guards (Solver.m): of Bx, By (Dx, Dy -> 0) and of SHy (Kya -> 0).
EPS_X = 1e-3
EPS_Y = 1e-3
EPS_K = 1e-6

SUPPORTED_FITTYP = (61, 62)
_MF52_FITTYP = (6, 21)

# The .tir keys the force model reads, by section, in the order `to_tir` writes them.
# Scaling factors default to 1 when a file leaves them out, every other key to 0 (MFeval).
SCALING_KEYS = (
    "LFZO", "LCX", "LMUX", "LEX", "LKX", "LHX", "LVX", "LCY", "LMUY", "LEY", "LKY", "LKYC",
    "LHY", "LVY", "LXAL", "LYKA", "LVYKA",
)  # fmt: skip
LONGITUDINAL_KEYS = (
    "PCX1", "PDX1", "PDX2", "PDX3", "PEX1", "PEX2", "PEX3", "PEX4", "PKX1", "PKX2", "PKX3",
    "PHX1", "PHX2", "PVX1", "PVX2", "PPX1", "PPX2", "PPX3", "PPX4", "RBX1", "RBX2", "RBX3",
    "RCX1", "REX1", "REX2", "RHX1",
)  # fmt: skip
LATERAL_KEYS = (
    "PCY1", "PDY1", "PDY2", "PDY3", "PEY1", "PEY2", "PEY3", "PEY4", "PEY5", "PKY1", "PKY2",
    "PKY3", "PKY4", "PKY5", "PKY6", "PKY7", "PHY1", "PHY2", "PVY1", "PVY2", "PVY3", "PVY4",
    "PPY1", "PPY2", "PPY3", "PPY4", "PPY5", "RBY1", "RBY2", "RBY3", "RBY4", "RCY1", "REY1",
    "REY2", "RHY1", "RHY2", "RVY1", "RVY2", "RVY3", "RVY4", "RVY5", "RVY6",
)  # fmt: skip
OPERATING_KEYS = ("NOMPRES", "INFLPRES")
VERTICAL_KEYS = ("FNOMIN",)
SECTIONS = {
    "OPERATING_CONDITIONS": OPERATING_KEYS,
    "VERTICAL": VERTICAL_KEYS,
    "SCALING_COEFFICIENTS": SCALING_KEYS,
    "LONGITUDINAL_COEFFICIENTS": LONGITUDINAL_KEYS,
    "LATERAL_COEFFICIENTS": LATERAL_KEYS,
}
COEFFICIENT_KEYS = OPERATING_KEYS + VERTICAL_KEYS + SCALING_KEYS + LONGITUDINAL_KEYS + LATERAL_KEYS
# The [UNITS] the coefficients are read in; other units would need converting first.
SI_UNITS = {
    "LENGTH": ("meter", "m"),
    "FORCE": ("newton", "n"),
    "ANGLE": ("radians", "radian", "rad"),
    "MASS": ("kg", "kilogram"),
    "TIME": ("second", "s", "sec"),
}


class MagicFormulaParams(eqx.Module):
    """A Magic Formula 6.1/6.2 tyre: the coefficients of its force model (SI units, ISO-W).

    Attribute names are the `.tir` keys (Pacejka's symbols). Missing coefficients are 0 and
    scaling factors (L...) 1, as in MFeval; FNOMIN (nominal load [N]) has no default.
    NOMPRES (nominal inflation pressure [Pa]) and INFLPRES (the pressure the tyre runs at
    when `magic_formula_forces` is given none [Pa]): NOMPRES = 0 turns the pressure terms
    off (dpi = 0). `FITTYP` (61 or 62) and `extra` (the rest of the `.tir` file: header,
    dimensions, moment coefficients, tables, as (section, key, text) rows, kept for
    `to_tir`) are static. Read a file with `MagicFormulaParams.from_tir(path)`.

    Example:
        >>> tyre = MagicFormulaParams(FNOMIN=4000.0, PCX1=1.6, PDX1=1.0, PKX1=20.0)
        >>> float(tyre.LMUX), float(tyre.PEX1)
        (1.0, 0.0)
    """

    FNOMIN: ScalarLike
    NOMPRES: ScalarLike = 0.0
    INFLPRES: ScalarLike = 0.0
    # scaling factors
    LFZO: ScalarLike = 1.0
    LCX: ScalarLike = 1.0
    LMUX: ScalarLike = 1.0
    LEX: ScalarLike = 1.0
    LKX: ScalarLike = 1.0
    LHX: ScalarLike = 1.0
    LVX: ScalarLike = 1.0
    LCY: ScalarLike = 1.0
    LMUY: ScalarLike = 1.0
    LEY: ScalarLike = 1.0
    LKY: ScalarLike = 1.0
    LKYC: ScalarLike = 1.0
    LHY: ScalarLike = 1.0
    LVY: ScalarLike = 1.0
    LXAL: ScalarLike = 1.0
    LYKA: ScalarLike = 1.0
    LVYKA: ScalarLike = 1.0
    # longitudinal
    PCX1: ScalarLike = 0.0
    PDX1: ScalarLike = 0.0
    PDX2: ScalarLike = 0.0
    PDX3: ScalarLike = 0.0
    PEX1: ScalarLike = 0.0
    PEX2: ScalarLike = 0.0
    PEX3: ScalarLike = 0.0
    PEX4: ScalarLike = 0.0
    PKX1: ScalarLike = 0.0
    PKX2: ScalarLike = 0.0
    PKX3: ScalarLike = 0.0
    PHX1: ScalarLike = 0.0
    PHX2: ScalarLike = 0.0
    PVX1: ScalarLike = 0.0
    PVX2: ScalarLike = 0.0
    PPX1: ScalarLike = 0.0
    PPX2: ScalarLike = 0.0
    PPX3: ScalarLike = 0.0
    PPX4: ScalarLike = 0.0
    RBX1: ScalarLike = 0.0
    RBX2: ScalarLike = 0.0
    RBX3: ScalarLike = 0.0
    RCX1: ScalarLike = 0.0
    REX1: ScalarLike = 0.0
    REX2: ScalarLike = 0.0
    RHX1: ScalarLike = 0.0
    # lateral
    PCY1: ScalarLike = 0.0
    PDY1: ScalarLike = 0.0
    PDY2: ScalarLike = 0.0
    PDY3: ScalarLike = 0.0
    PEY1: ScalarLike = 0.0
    PEY2: ScalarLike = 0.0
    PEY3: ScalarLike = 0.0
    PEY4: ScalarLike = 0.0
    PEY5: ScalarLike = 0.0
    PKY1: ScalarLike = 0.0
    PKY2: ScalarLike = 0.0
    PKY3: ScalarLike = 0.0
    PKY4: ScalarLike = 0.0
    PKY5: ScalarLike = 0.0
    PKY6: ScalarLike = 0.0
    PKY7: ScalarLike = 0.0
    PHY1: ScalarLike = 0.0
    PHY2: ScalarLike = 0.0
    PVY1: ScalarLike = 0.0
    PVY2: ScalarLike = 0.0
    PVY3: ScalarLike = 0.0
    PVY4: ScalarLike = 0.0
    PPY1: ScalarLike = 0.0
    PPY2: ScalarLike = 0.0
    PPY3: ScalarLike = 0.0
    PPY4: ScalarLike = 0.0
    PPY5: ScalarLike = 0.0
    RBY1: ScalarLike = 0.0
    RBY2: ScalarLike = 0.0
    RBY3: ScalarLike = 0.0
    RBY4: ScalarLike = 0.0
    RCY1: ScalarLike = 0.0
    REY1: ScalarLike = 0.0
    REY2: ScalarLike = 0.0
    RHY1: ScalarLike = 0.0
    RHY2: ScalarLike = 0.0
    RVY1: ScalarLike = 0.0
    RVY2: ScalarLike = 0.0
    RVY3: ScalarLike = 0.0
    RVY4: ScalarLike = 0.0
    RVY5: ScalarLike = 0.0
    RVY6: ScalarLike = 0.0
    FITTYP: int = eqx.field(static=True, default=61)
    extra: tuple = eqx.field(static=True, default=())

    def __check_init__(self):
        if self.FITTYP not in SUPPORTED_FITTYP:
            raise ValueError(_fittyp_message(self.FITTYP, "MagicFormulaParams.FITTYP"))
        if is_concrete(self.FNOMIN) and not np.all(np.asarray(self.FNOMIN, float) > 0):
            raise ValueError(
                f"FNOMIN (the nominal load) must be > 0 N, got {self.FNOMIN!r}: give the "
                "tyre's rated load, e.g. FNOMIN=4000.0."
            )

    @classmethod
    def from_tir(cls, path: str | os.PathLike) -> "MagicFormulaParams":
        """Read a TNO/ADAMS `.tir` property file (MF 6.1 or 6.2, FITTYP 61/62).

        Sections `[NAME]`, `KEY = value` lines, comments after `$` or `!` (outside quotes),
        quoted strings. The force coefficients missing from the file are 0 and the scaling
        factors 1. The curve is checked at the nominal load FNOMIN (`check_magic_formula`).

        Args:
            path: the file.

        Returns:
            The tyre; keys the force model does not use are kept in `extra` for `to_tir`.

        Raises:
            ValueError: not a `.tir` file, an unsupported FITTYP (MF 5.2 is 6 or 21), a
                non-numeric or duplicated coefficient, non-SI [UNITS], or a curve that is not
                physical at FNOMIN; the message names the key and the line.
        """
        values, extra = read_tir(path)
        params = cls(**values, extra=extra)
        check_magic_formula(params, params.FNOMIN, where=f"in {os.fspath(path)!r}")
        return params

    def to_tir(self, path: str | os.PathLike) -> None:
        """Write the tyre as a `.tir` file that `from_tir` reads back to the same values.

        Floats are written with `repr` (exact round trip). Keys kept in `extra` from the file
        it was read from are written back in their sections.

        Args:
            path: the output file (overwritten).
        """
        with open(path, "w", encoding="utf-8") as f:
            f.write(tir_text(self))


def _fittyp_message(fittyp, where: str) -> str:
    if fittyp in _MF52_FITTYP:
        return (
            f"{where} = {fittyp} is MF 5.2, whose lateral force uses other equations (PHY3, "
            "no PKY6/PKY7); vke_jax reads MF 6.1 and 6.2 files (FITTYP = 61 or 62). Refit "
            "or convert the tyre to MF 6.1."
        )
    return (
        f"{where} = {fittyp} is not supported: vke_jax reads Magic Formula 6.1 and 6.2 "
        "files (FITTYP = 61 or 62)."
    )


# ----------------------------------------------------------------------------------------
# The force model
# ----------------------------------------------------------------------------------------


def _sign1(x):
    """sign(x) with sign(0) = +1: MFeval's guard that keeps x + eps sign(x) away from 0."""
    return jnp.where(x >= 0, 1.0, -1.0)


def _magic(B, C, D, E, x):
    """D sin(C atan(B x - E (B x - atan(B x)))), the Magic Formula (4.E9, 4.E19)."""
    Bx = B * x
    return D * jnp.sin(C * jnp.arctan(Bx - E * (Bx - jnp.arctan(Bx))))


def _weight(B, C, E, x):
    """cos(C atan(B x - E (B x - atan(B x)))), the combined-slip weighting (4.E51, 4.E59)."""
    Bx = B * x
    return jnp.cos(C * jnp.arctan(Bx - E * (Bx - jnp.arctan(Bx))))


def magic_formula_forces(
    kappa: Float[Array, "*b"] | ScalarLike,
    alpha: Float[Array, "*b"] | ScalarLike,
    gamma: Float[Array, "*b"] | ScalarLike,
    Fz: Float[Array, "*b"] | ScalarLike,
    params: MagicFormulaParams,
    *,
    pressure: Float[Array, "*b"] | ScalarLike | None = None,
) -> tuple[Float[Array, "*b"], Float[Array, "*b"]]:
    """Steady-state combined-slip forces of one MF 6.1/6.2 tyre (Pacejka eqs 4.E1-4.E67).

    Inputs broadcast against each other. Frame and signs are the `.tir` model's, ISO-W
    (TYDEX W): x forward along the wheel heading, y to the left, kappa = (Omega Re - Vcx) /
    Vcx (> 0 driving), alpha = atan(Vcy / Vcx) (a velocity to the left, alpha > 0, gives
    Fy < 0 for the usual PKY1 < 0), forward speed (Vcx > 0). What is left out (turn slip,
    low speed, input limits, moments) is listed in the module docstring.

    Args:
        kappa: longitudinal slip [-].
        alpha: slip angle [rad].
        gamma: inclination (camber) angle [rad].
        Fz: normal load [N], >= 0.
        params: the tyre.
        pressure: inflation pressure [Pa]; default `params.INFLPRES`.

    Returns:
        (Fx, Fy) [N], the broadcast shape of the inputs.

    Example:
        >>> tyre = MagicFormulaParams(FNOMIN=4000.0, PCX1=1.6, PDX1=1.0, PKX1=20.0, RCX1=1.0)
        >>> Fx, Fy = magic_formula_forces(0.05, 0.0, 0.0, 4000.0, tyre)
        >>> round(float(Fx))
        3118
    """
    p = params
    kappa, alpha, gamma, Fz = (jnp.asarray(v, float) for v in (kappa, alpha, gamma, Fz))
    pressure = jnp.asarray(p.INFLPRES if pressure is None else pressure, float)

    # Basic quantities (4.E1-4.E2b, 4.E7-4.E8 with LMUV = 0 and Amu = 1: LMU* = LMU' = LMU).
    Fz0p = p.LFZO * p.FNOMIN
    dfz = (Fz - Fz0p) / Fz0p
    nominal = jnp.asarray(p.NOMPRES, float)
    has_nominal = nominal > 0
    dpi = jnp.where(has_nominal, (pressure - nominal) / jnp.where(has_nominal, nominal, 1.0), 0.0)
    gamma2 = gamma * gamma

    # Pure longitudinal slip (4.E9-4.E18).
    Cx = p.PCX1 * p.LCX
    mux = (p.PDX1 + p.PDX2 * dfz) * (1 + p.PPX3 * dpi + p.PPX4 * dpi**2)
    mux = jnp.where(Fz == 0, 0.0, mux * (1 - p.PDX3 * gamma2) * p.LMUX)
    Dx = mux * Fz
    Kxk = Fz * (p.PKX1 + p.PKX2 * dfz) * jnp.exp(p.PKX3 * dfz)
    Kxk = Kxk * (1 + p.PPX1 * dpi + p.PPX2 * dpi**2) * p.LKX
    Bx = Kxk / (Cx * Dx + EPS_X * _sign1(Dx))
    SHx = (p.PHX1 + p.PHX2 * dfz) * p.LHX
    SVx = Fz * (p.PVX1 + p.PVX2 * dfz) * p.LVX * p.LMUX
    kappa_x = kappa + SHx
    Ex = (p.PEX1 + p.PEX2 * dfz + p.PEX3 * dfz**2) * (1 - p.PEX4 * jnp.sign(kappa_x)) * p.LEX
    Fx0 = _magic(Bx, Cx, Dx, jnp.minimum(Ex, 1.0), kappa_x) + SVx

    # Pure lateral slip (4.E19-4.E30).
    Kya = (
        p.PKY1 * Fz0p * (1 + p.PPY1 * dpi) * (1 - p.PKY3 * jnp.abs(gamma))
        * jnp.sin(p.PKY4 * jnp.arctan(
            (Fz / Fz0p) / ((p.PKY2 + p.PKY5 * gamma2) * (1 + p.PPY2 * dpi))))
        * p.LKY
    )  # fmt: skip
    SVyg = Fz * (p.PVY3 + p.PVY4 * dfz) * gamma * p.LKYC * p.LMUY
    Kyg0 = Fz * (p.PKY6 + p.PKY7 * dfz) * (1 + p.PPY5 * dpi) * p.LKYC
    SHy = (p.PHY1 + p.PHY2 * dfz) * p.LHY + (Kyg0 * gamma - SVyg) / (Kya + EPS_K * _sign1(Kya))
    SVy = Fz * (p.PVY1 + p.PVY2 * dfz) * p.LVY * p.LMUY + SVyg
    alpha_y = alpha + SHy
    Cy = p.PCY1 * p.LCY
    muy = (p.PDY1 + p.PDY2 * dfz) * (1 + p.PPY3 * dpi + p.PPY4 * dpi**2)
    muy = jnp.where(Fz == 0, 0.0, muy * (1 - p.PDY3 * gamma2) * p.LMUY)
    Dy = muy * Fz
    Ey = (p.PEY1 + p.PEY2 * dfz) * (1 + p.PEY5 * gamma2 - (p.PEY3 + p.PEY4 * gamma)
                                    * _sign1(alpha_y)) * p.LEY  # fmt: skip
    By = Kya / (Cy * Dy + EPS_Y * _sign1(Dy))
    Fy0 = _magic(By, Cy, Dy, jnp.minimum(Ey, 1.0), alpha_y) + SVy

    # Combined slip, longitudinal (4.E50-4.E57).
    Exa = jnp.minimum(p.REX1 + p.REX2 * dfz, 1.0)
    Bxa = (p.RBX1 + p.RBX3 * gamma2) * jnp.cos(jnp.arctan(p.RBX2 * kappa)) * p.LXAL
    Gxa = _weight(Bxa, p.RCX1, Exa, alpha + p.RHX1) / _weight(Bxa, p.RCX1, Exa, p.RHX1)
    Fx = Gxa * Fx0

    # Combined slip, lateral (4.E58-4.E67).
    DVyk = muy * Fz * (p.RVY1 + p.RVY2 * dfz + p.RVY3 * gamma) * jnp.cos(jnp.arctan(p.RVY4 * alpha))
    SVyk = DVyk * jnp.sin(p.RVY5 * jnp.arctan(p.RVY6 * kappa)) * p.LVYKA
    SHyk = p.RHY1 + p.RHY2 * dfz
    Eyk = jnp.minimum(p.REY1 + p.REY2 * dfz, 1.0)
    Byk = (p.RBY1 + p.RBY4 * gamma2) * jnp.cos(jnp.arctan(p.RBY2 * (alpha - p.RBY3))) * p.LYKA
    Gyk = _weight(Byk, p.RCY1, Eyk, kappa + SHyk) / _weight(Byk, p.RCY1, Eyk, SHyk)
    Fy = Gyk * Fy0 + SVyk
    return Fx, Fy


# ----------------------------------------------------------------------------------------
# Physical checks on concrete coefficients
# ----------------------------------------------------------------------------------------


def curve_factors(params: MagicFormulaParams, Fz, *, gamma=0.0, pressure=None) -> dict:
    """The load-dependent factors of the curves at loads Fz, in NumPy (for checks and plots).

    Args:
        params: the tyre (concrete values). Fz: (n,) loads [N]. gamma: camber [rad].
        pressure: [Pa], default INFLPRES.

    Returns:
        {"Cx", "Dx", "Kxk", "Ex+", "Ex-", "Cy", "Dy", "Kya", "Ey+", "Ey-", "Exa", "Eyk"}: (n,)
        arrays; "+"/"-" are the values for positive/negative corrected slip.
    """
    p = params
    v = {k: float(np.asarray(getattr(p, k))) for k in COEFFICIENT_KEYS}
    Fz = np.atleast_1d(np.asarray(Fz, float))
    pres = v["INFLPRES"] if pressure is None else float(pressure)
    Fz0p = v["LFZO"] * v["FNOMIN"]
    dfz = (Fz - Fz0p) / Fz0p
    dpi = (pres - v["NOMPRES"]) / v["NOMPRES"] if v["NOMPRES"] > 0 else 0.0
    g2 = gamma * gamma
    mux = (v["PDX1"] + v["PDX2"] * dfz) * (1 + v["PPX3"] * dpi + v["PPX4"] * dpi**2)
    muy = (v["PDY1"] + v["PDY2"] * dfz) * (1 + v["PPY3"] * dpi + v["PPY4"] * dpi**2)
    ex = (v["PEX1"] + v["PEX2"] * dfz + v["PEX3"] * dfz**2) * v["LEX"]
    ey = (v["PEY1"] + v["PEY2"] * dfz) * v["LEY"]
    kxk = Fz * (v["PKX1"] + v["PKX2"] * dfz) * np.exp(v["PKX3"] * dfz) * v["LKX"]
    with np.errstate(divide="ignore", invalid="ignore"):  # PKY2 = 0: Kya is not checked
        kya_arg = (Fz / Fz0p) / ((v["PKY2"] + v["PKY5"] * g2) * (1 + v["PPY2"] * dpi))
    kya = (v["PKY1"] * Fz0p * (1 + v["PPY1"] * dpi) * (1 - v["PKY3"] * abs(gamma))
           * np.sin(v["PKY4"] * np.arctan(kya_arg)) * v["LKY"])  # fmt: skip
    ones = np.ones_like(Fz)
    return {
        "Cx": v["PCX1"] * v["LCX"] * ones,
        "Dx": mux * (1 - v["PDX3"] * g2) * v["LMUX"] * Fz,
        "Kxk": kxk * (1 + v["PPX1"] * dpi + v["PPX2"] * dpi**2),
        "Ex+": ex * (1 - v["PEX4"]),
        "Ex-": ex * (1 + v["PEX4"]),
        "Cy": v["PCY1"] * v["LCY"] * ones,
        "Dy": muy * (1 - v["PDY3"] * g2) * v["LMUY"] * Fz,
        "Kya": kya,
        "Ey+": ey * (1 + v["PEY5"] * g2 - (v["PEY3"] + v["PEY4"] * gamma)),
        "Ey-": ey * (1 + v["PEY5"] * g2 + (v["PEY3"] + v["PEY4"] * gamma)),
        "Exa": v["REX1"] + v["REX2"] * dfz,
        "Eyk": v["REY1"] + v["REY2"] * dfz,
    }


# factor -> (condition text, the keys that set it)
_CHECKS = {
    "Cx": ("> 0", "PCX1, LCX"),
    "Dx": ("> 0", "PDX1, PDX2, PDX3, PPX3, PPX4, LMUX"),
    "Ex+": ("<= 1", "PEX1, PEX2, PEX3, PEX4, LEX"),
    "Ex-": ("<= 1", "PEX1, PEX2, PEX3, PEX4, LEX"),
    "Cy": ("> 0", "PCY1, LCY"),
    "Dy": ("> 0", "PDY1, PDY2, PDY3, PPY3, PPY4, LMUY"),
    "Ey+": ("<= 1", "PEY1, PEY2, PEY3, PEY4, PEY5, LEY"),
    "Ey-": ("<= 1", "PEY1, PEY2, PEY3, PEY4, PEY5, LEY"),
    "Exa": ("<= 1", "REX1, REX2"),
    "Eyk": ("<= 1", "REY1, REY2"),
}


def check_magic_formula(
    params: MagicFormulaParams, Fz, *, gamma=0.0, pressure=None, where: str = ""
) -> None:
    """Raise ValueError if the tyre's curves are not physical at the loads Fz.

    Physical: shape factors Cx, Cy > 0, peaks Dx, Dy > 0, and curvature factors Ex, Ey,
    Exa, Eyk <= 1 before the clamp that `magic_formula_forces` applies (4.E14, 4.E24,
    4.E56, 4.E64). Skipped for traced coefficients.

    Args:
        params: the tyre. Fz: load or loads [N] to check at. gamma: camber [rad].
        pressure: [Pa], default INFLPRES. where: appended to the message (e.g. the file).
    """
    if not is_concrete((params, Fz, gamma, pressure)):
        return
    Fz = np.atleast_1d(np.asarray(Fz, float))
    factors = curve_factors(params, Fz, gamma=gamma, pressure=pressure)
    for name, (condition, keys) in _CHECKS.items():
        value = factors[name]
        bad = ~(value > 0) if condition == "> 0" else ~(value <= 1)
        if np.any(bad):
            i = int(np.argmax(bad))
            label = name.rstrip("+-")
            side = {"+": " (slip > 0)", "-": " (slip < 0)"}.get(name[-1], "")
            raise ValueError(
                f"Magic Formula curve not physical{' ' + where if where else ''}: "
                f"{label}{side} = {value[i]:.6g} at Fz = {Fz[i]:.6g} N, gamma = {gamma} rad; "
                f"it must be {condition}. It is set by {keys}: check those coefficients "
                f"({keys.split(',')[0]} first)."
            )


# ----------------------------------------------------------------------------------------
# The .tir file
# ----------------------------------------------------------------------------------------

_SECTION = re.compile(r"^\[([A-Za-z0-9_ ]+)\]$")
_KEY = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)\s*=\s*(.*)$")


def _strip_comment(line: str) -> str:
    """The line without its comment: from the first $ or ! outside quotes."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "'\"":
            quote = ch
        elif ch in "$!":
            return line[:i]
    return line


def _unquote(text: str) -> str | None:
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
        return text[1:-1]
    return None


def read_tir(path: str | os.PathLike) -> tuple[dict, tuple]:
    """Parse a `.tir` file into the coefficients the force model uses and the rest.

    Args:
        path: the file.

    Returns:
        (values, extra): {key: float} of `COEFFICIENT_KEYS` present (and "FITTYP": int);
        extra: (section, key, raw text) rows of everything else (key "" for table rows).

    Raises:
        ValueError: see `MagicFormulaParams.from_tir`.
    """
    name = os.fspath(path)
    try:
        with open(path, encoding="utf-8", errors="strict") as f:
            lines = f.read().splitlines()
    except UnicodeDecodeError:
        raise ValueError(
            f"{name!r} is not a .tir property file: it is not text (a binary file?)."
        ) from None
    section, values, extra, seen = "", {}, [], {}
    fittyp = None
    for number, raw in enumerate(lines, start=1):
        line = _strip_comment(raw).strip()
        if not line:
            continue
        head = _SECTION.match(line)
        if head:
            section = head.group(1).strip().upper()
            continue
        kv = _KEY.match(line)
        if kv is None:
            if not section:
                raise ValueError(
                    f"{name!r} is not a .tir property file: line {number} ({raw.strip()!r}) "
                    "is neither a [SECTION] header nor KEY = value."
                )
            extra.append((section, "", line))  # a table row, e.g. in [SHAPE]
            continue
        key, text = kv.group(1).upper(), kv.group(2).strip()
        if key == "FITTYP":
            fittyp = _number(text, key, name, number)
            if fittyp != int(fittyp):
                raise ValueError(f"FITTYP in {name!r} (line {number}) must be an integer.")
            fittyp = int(fittyp)
            continue
        if key in COEFFICIENT_KEYS:
            if key in seen:
                raise ValueError(
                    f"{key} is given twice in {name!r} (lines {seen[key]} and {number}); keep one."
                )
            seen[key] = number
            values[key] = _number(text, key, name, number)
            continue
        if section == "UNITS" and key in SI_UNITS:
            unit = (_unquote(text) or text).strip().lower()
            if unit not in SI_UNITS[key]:
                raise ValueError(
                    f"[UNITS] {key} = {text} in {name!r} (line {number}): vke_jax reads "
                    f".tir files in SI units ({SI_UNITS[key][0]!r}); convert the file first."
                )
        extra.append((section, key, text))
    if fittyp is None:
        raise ValueError(
            f"{name!r} is not a .tir property file: it has no FITTYP key (the [MODEL] "
            "section's Magic Formula version, 61 or 62)."
        )
    if fittyp not in SUPPORTED_FITTYP:
        raise ValueError(_fittyp_message(fittyp, f"FITTYP in {name!r}"))
    if "FNOMIN" not in values:
        raise ValueError(f"{name!r} has no FNOMIN (the nominal load [N], in [VERTICAL]).")
    values["FITTYP"] = fittyp
    return values, tuple(extra)


def _number(text: str, key: str, name: str, number: int) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise ValueError(
            f"{key} in {name!r} (line {number}) must be a finite number, got {text!r}."
        )
    return value


def tir_text(params: MagicFormulaParams) -> str:
    """The `.tir` file text of a tyre (see `MagicFormulaParams.to_tir`)."""
    kept: dict[str, list] = {}
    for section, key, text in params.extra:
        kept.setdefault(section, []).append((key, text))
    out = [
        "[MDI_HEADER]",
        "FILE_TYPE                = 'tir'",
        "FILE_VERSION             = 3.0",
        "FILE_FORMAT              = 'ASCII'",
        f"$ written by vke_jax (MagicFormulaParams.to_tir), FITTYP {params.FITTYP}",
    ]
    out += [f"{k:<24} = {t}" for k, t in kept.pop("MDI_HEADER", []) if k not in
            ("FILE_TYPE", "FILE_VERSION", "FILE_FORMAT")]  # fmt: skip
    units = kept.pop("UNITS", None) or [
        ("LENGTH", "'meter'"), ("FORCE", "'newton'"), ("ANGLE", "'radians'"),
        ("MASS", "'kg'"), ("TIME", "'second'"),
    ]  # fmt: skip
    out += ["[UNITS]"] + [f"{k:<24} = {t}" for k, t in units]
    model = kept.pop("MODEL", [])
    out += ["[MODEL]", f"{'FITTYP':<24} = {params.FITTYP}"]
    out += [f"{k:<24} = {t}" for k, t in model]
    for section, keys in SECTIONS.items():
        out.append(f"[{section}]")
        for key in keys:
            out.append(f"{key:<24} = {float(np.asarray(getattr(params, key)))!r}")
        out += [f"{k:<24} = {t}" if k else t for k, t in kept.pop(section, [])]
    for section, rows in kept.items():
        out.append(f"[{section}]")
        out += [f"{k:<24} = {t}" if k else t for k, t in rows]
    return "\n".join(out) + "\n"


def coefficient_names() -> tuple[str, ...]:
    """The numeric coefficients of `MagicFormulaParams`, in field order."""
    return tuple(
        f.name for f in dataclasses.fields(MagicFormulaParams) if f.name not in ("FITTYP", "extra")
    )
