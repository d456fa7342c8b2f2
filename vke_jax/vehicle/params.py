"""Vehicle and tire parameters (thesis Tables 1 and 2) and named road surfaces.

Parameters are data: every number is a pytree leaf, so a user can `vmap` over a batch of
vehicles or take `jax.grad` with respect to any coefficient. Change one with `eqx.tree_at`
or `dataclasses.replace`, never by mutation.
"""

from typing import Literal

import equinox as eqx
import jax.numpy as jnp

from .._checks import check_positive
from .._types import ScalarLike

PitchModel = Literal["thesis", "textbook"]
ZeroSlipRule = Literal["exact", "threshold"]

# The sensor vector z of the plant (thesis eqs (10)-(12)) and its per-sample noise
# covariance R0 (MODEL.md section 6) [rad^2/s^2, rad^2/s^2, rad^2/s^2, m^2/s^4, m^2/s^4].
SENSOR_NAMES = ("r", "omega_f", "omega_r", "ax", "ay")
DEFAULT_R0 = (1e-5, 0.1, 0.1, 0.01, 0.01)


class VehicleParams(eqx.Module):
    """Single-track vehicle with pitch/heave suspension (thesis Table 1). SI units.

    Attributes:
        m: total mass [kg].
        mb: sprung (body) mass [kg].
        mf, mr: front, rear unsprung mass [kg].
        Lf, Lr: distance from the centre of gravity to the front, rear axle [m].
        hf, hr: CG height above the front, rear wheel centre [m].
        Iz: yaw inertia [kg m^2].
        Ip: pitch inertia [kg m^2] (the thesis says "roll axis": a typo, MODEL.md section 9).
        Rw: wheel radius [m].
        Iw: wheel spin inertia [kg m^2].
        Ksf, Ksr: lumped suspension+tire stiffness, front, rear [N/m].
        Bsf, Bsr: lumped damping, front, rear [N s/m].
        Kb: front share of the total brake torque [-], in [0, 1].
        g: gravity [m/s^2].
        pitch_model: "thesis" implements eq (7) literally (braking lifts load off the front
            axle, the only sign that reproduces the thesis' figures); "textbook" flips the
            sign of the tire-force pitching terms so braking loads the front axle. Static
            configuration, not a leaf.

    Example:
        >>> import equinox as eqx
        >>> heavy = eqx.tree_at(lambda p: p.m, VehicleParams(), 1500.0)
    """

    m: ScalarLike = 1301.0
    mb: ScalarLike = 1171.0
    mf: ScalarLike = 70.0
    mr: ScalarLike = 60.0
    Lf: ScalarLike = 1.0
    Lr: ScalarLike = 1.45
    hf: ScalarLike = 0.53
    hr: ScalarLike = 0.52
    Iz: ScalarLike = 1627.0
    Ip: ScalarLike = 2035.0
    Rw: ScalarLike = 0.33
    Iw: ScalarLike = 4.07
    Ksf: ScalarLike = 30000.0
    Ksr: ScalarLike = 35000.0
    Bsf: ScalarLike = 5000.0
    Bsr: ScalarLike = 4500.0
    Kb: ScalarLike = 0.6
    g: ScalarLike = 9.81
    pitch_model: PitchModel = eqx.field(static=True, default="thesis")

    def __check_init__(self):
        for name in ("m", "mb", "mf", "mr", "Iz", "Ip", "Iw"):
            check_positive(
                f"VehicleParams.{name}",
                getattr(self, name),
                what="Masses and inertias are in kg and kg m^2 and must be positive.",
            )
        for name in ("Lf", "Lr", "Rw", "Ksf", "Ksr", "g"):
            check_positive(f"VehicleParams.{name}", getattr(self, name))
        for name in ("hf", "hr", "Bsf", "Bsr"):
            # Zero is physical here (no damping, CG at wheel height); negative is not.
            check_positive(f"VehicleParams.{name}", getattr(self, name), allow_zero=True)
        check_positive("VehicleParams.Kb", self.Kb, allow_zero=True)
        check_positive(
            "1 - VehicleParams.Kb",
            1.0 - self.Kb,
            allow_zero=True,
            what="Kb is the front share of brake torque, in [0, 1].",
        )
        if self.pitch_model not in ("thesis", "textbook"):
            raise ValueError(
                f"pitch_model must be 'thesis' or 'textbook', got {self.pitch_model!r}."
            )


class BurckhardtParams(eqx.Module):
    """Burckhardt friction curve mu(s) = c1 (1 - exp(-c2 s)) - c3 s (thesis Table 2).

    Attributes:
        c1: peak-level coefficient [-].
        c2: initial-slope coefficient [-] (the slope at s = 0 is c1 c2 - c3).
        c3: sliding decay coefficient [-].
        zero_slip: how mu(s)/s is evaluated near s = 0. "exact" (default): the continuous
            limit c1 c2 - c3, with finite gradients. "threshold": the thesis' eq (32), F = 0
            for s <= 0.001, which makes the force jump; for comparison only. Static.

    The thesis' values (1, 26, 0.25) give a peak mu of about 0.95 at s ~ 0.18 (MODEL.md
    section 9); the thesis calls it 0.85. Named surfaces are in `ROAD_SURFACES`.
    """

    c1: ScalarLike = 1.0
    c2: ScalarLike = 26.0
    c3: ScalarLike = 0.25
    zero_slip: ZeroSlipRule = eqx.field(static=True, default="exact")

    def __check_init__(self):
        check_positive("BurckhardtParams.c1", self.c1)
        check_positive("BurckhardtParams.c2", self.c2)
        if self.zero_slip not in ("exact", "threshold"):
            raise ValueError(f"zero_slip must be 'exact' or 'threshold', got {self.zero_slip!r}.")

    def with_unit_c1(self) -> "BurckhardtParams":
        """The same curve shape scaled to c1 = 1: (1, c2, c3 / c1).

        mu scales by 1/c1. In the ND filter c1 and the friction scale lambda appear only
        as their product, so this is the convention that lets lambda carry the level.
        """
        return eqx.tree_at(lambda t: (t.c1, t.c3), self,
                           (jnp.ones_like(jnp.asarray(self.c1, float)),
                            jnp.asarray(self.c3, float) / self.c1))  # fmt: skip


# Burckhardt, M. (1993), "Fahrwerktechnik: Radschlupf-Regelsysteme", Vogel, Würzburg, as
# tabulated in Kiencke, U. and Nielsen, L. (2005), "Automotive Control Systems", 2nd ed.,
# Springer, Table 7.1 (also used by, e.g., Burckhardt-model ABS papers). "thesis" is Table 2
# of the thesis that vke_jax reproduces.
ROAD_SURFACES: dict[str, BurckhardtParams] = {
    "thesis": BurckhardtParams(1.0, 26.0, 0.25),
    "dry_asphalt": BurckhardtParams(1.2801, 23.99, 0.52),
    "wet_asphalt": BurckhardtParams(0.857, 33.822, 0.347),
    "dry_concrete": BurckhardtParams(1.1973, 25.168, 0.5373),
    "dry_cobblestone": BurckhardtParams(1.3713, 6.4565, 0.6691),
    "wet_cobblestone": BurckhardtParams(0.4004, 33.708, 0.1204),
    "snow": BurckhardtParams(0.1946, 94.129, 0.0646),
    "ice": BurckhardtParams(0.05, 306.39, 0.001),
}
