"""Names and defaults shared by every layer (defined once, imported everywhere).

- `ESTIMATE_NAMES`: the quantities every estimator's results are reported in, in this order
  (thesis section 6): body velocity, yaw rate, the four tire forces.
- `UNITS`: their SI units (and lambda's), for tables and figure labels.
- `WINDOW`: the thesis' error window [s]: RMSE and consistency are averaged over
  0.5 s <= t <= 3 s, after the start transient of the P0 = 1e6 prior.
"""

ESTIMATE_NAMES = ("vx", "vy", "r", "Fxf", "Fyf", "Fxr", "Fyr")
UNITS = {"vx": "m/s", "vy": "m/s", "r": "rad/s", "Fxf": "N", "Fyf": "N", "Fxr": "N", "Fyr": "N",
         "lam": "-"}  # fmt: skip
WINDOW = (0.5, 3.0)
