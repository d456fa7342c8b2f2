"""The named signals of the thesis' sensor record, for the design models' `signals`."""

from ..._types import Array, Float
from ...vehicle.params import SENSOR_NAMES


def sensor_record(
    delta: Float[Array, " T"], Tb: Float[Array, " T"] | None, z: Float[Array, "T 5"]
) -> dict[str, Float[Array, " T"]]:
    """{"delta", "Tb" (when given), "r", "omega_f", "omega_r", "ax", "ay"}: (T,) arrays."""
    named = {"delta": delta} if Tb is None else {"delta": delta, "Tb": Tb}
    named.update({n: z[:, i] for i, n in enumerate(SENSOR_NAMES)})
    return named
