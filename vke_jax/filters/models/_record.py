"""The named signals of the thesis' sensor record, for the design models' `signals`."""

from ..._types import Array, Float
from ...vehicle.params import SENSOR_NAMES


def sensor_record(
    delta: Float[Array, " T"], Tb: Float[Array, " T"] | None, z: Float[Array, "T s"]
) -> dict[str, Float[Array, " T"]]:
    """{"delta", "Tb" (when given), "r", "omega_f", "omega_r", "ax", "ay"}: (T,) arrays.

    Raises:
        ValueError: z is not (T, 5) (under `jit` an index past the last column would be
            clamped silently, e.g. ay read as ax).
    """
    if z.ndim != 2 or z.shape[-1] != len(SENSOR_NAMES):
        raise ValueError(
            f"the sensor record z must have shape (T, {len(SENSOR_NAMES)}) = (T, "
            f"[{', '.join(SENSOR_NAMES)}]), got {tuple(z.shape)}."
        )
    named = {"delta": delta} if Tb is None else {"delta": delta, "Tb": Tb}
    named.update({n: z[:, i] for i, n in enumerate(SENSOR_NAMES)})
    return named
