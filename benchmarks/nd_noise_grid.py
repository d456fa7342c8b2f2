"""The grid behind `DEFAULT_ND_Q`: the default ND filter's consistency over four manoeuvres.

For each process-noise point (the shipped values with some entries replaced), runs the
default `nd` on the thesis manoeuvre, the step steer, the sine with dwell and the friction
step (`--rate`, default 1 kHz, 3 s, `--seeds` noise seeds each, offsets e spread over
[0, 1]) and scores it by the uncertainty issue's targets over t >= 0.5 s: 3-sigma
coverage >= 97% and mean z^2 in [0.3, 2.5] for vx, vy, r and lambda; >= 95% and <= 3 for
the four forces; ANEES within 2x the number of states with a truth; 0 diverged. Prints
per point the number of missed targets, then per manoeuvre the smallest coverage, the
range of mean z^2, the forces' worst coverage / mean z^2, ANEES and the mean NIS (5
signals). One compiled program serves every point and manoeuvre (the estimator and the
trajectory are arguments).

Run: `python benchmarks/nd_noise_grid.py` (the shipped point and its neighbours, ~2 min),
or `--point "lam=0.1,vy=3e-5"` for one point (entries of `DEFAULT_ND_Q`).
"""

import argparse
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import vke_jax as vk  # noqa: E402
from vke_jax.estimators import DEFAULT_ND_Q, default_nd_model, get_estimator  # noqa: E402
from vke_jax.estimators._base import truth_of  # noqa: E402
from vke_jax.vehicle.maneuvers import MANEUVERS  # noqa: E402

MANOEUVRES = ("thesis", "step-steer", "sine-dwell", "friction-step")
WINDOW_START = 0.5
# The shipped point and one step either side on the entries the grid found to matter.
NEIGHBOURS = (
    {}, {"lam": 0.1}, {"lam": 0.3}, {"vy": 3e-5}, {"vy": 1e-5},
    {"tau_f": 1e5, "tau_r": 1e5}, {"z_s_dot": 1e-5, "theta_dot": 1e-5},
)  # fmt: skip


@eqx.filter_jit
def _runs(est, traj, seeds, offsets):
    def one(seed, e):
        run = est.run_record(traj, vk.sample_sensors(traj, key=jax.random.key(seed)), e)
        res = run.result
        return res.x, res.P_diag, res.nis, run.diverged, run.estimate, run.std

    return jax.vmap(one)(seeds, offsets)


def score(point: dict, trajs: dict, seeds: int, rate: float = 1000.0) -> tuple[int, list]:
    """(missed targets, per-manoeuvre rows) of the default nd with Q entries `point`, on
    trajectories sampled at `rate` [Hz]."""
    q = {**DEFAULT_ND_Q, **point}
    est = get_estimator("nd")
    est = est.replace(model=default_nd_model(Q=tuple(q[n] for n in est.model.state_names)))
    est = est.at_interval(1.0 / rate)
    rows, missed = [], 0
    for name, traj in trajs.items():
        truth = np.asarray(est.truth_states(traj))
        forces = np.asarray(truth_of(traj))[:, 3:]
        w = np.asarray(traj.ts) >= WINDOW_START
        x, P, nis, div, estimate, std = (
            np.asarray(a)
            for a in _runs(est, traj, jnp.arange(seeds) + 100, jnp.linspace(0.0, 1.0, seeds))
        )
        states = est.nees_states
        z2 = ((x[..., states] - truth) ** 2 / P[..., states])[:, w]
        fz2 = (((estimate[..., 3:] - forces) / std[..., 3:]) ** 2)[:, w]
        names = [est.model.state_names[i] for i in states]
        main = [names.index(n) for n in ("vx", "vy", "r", "lam")]
        cover = min(np.mean(z2[..., i] <= 9) for i in main)
        msz = [z2[..., i].mean() for i in main]
        fcover = min(np.mean(fz2[..., i] <= 9) for i in range(4))
        fmsz = max(fz2[..., i].mean() for i in range(4))
        anees = z2.sum(-1).mean()
        dof = len(states)
        missed += int(div.sum() > 0) + (cover < 0.97) + (min(msz) < 0.3) + (max(msz) > 2.5)
        missed += (fcover < 0.95) + (fmsz > 3) + (not dof / 2 <= anees <= 2 * dof)
        rows.append((name, int(div.sum()), cover, min(msz), max(msz), fcover, fmsz, anees,
                     nis[:, w].mean()))  # fmt: skip
    return missed, rows


def _parse(text: str) -> dict:
    point = {}
    for item in filter(None, text.split(",")):
        key, _, value = item.partition("=")
        if key not in DEFAULT_ND_Q:
            raise SystemExit(f"unknown Q entry {key!r}; use one of {list(DEFAULT_ND_Q)}.")
        point[key] = float(value)
    return point


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=8, help="noise seeds per manoeuvre")
    parser.add_argument("--rate", type=float, default=1000.0, help="sensor rate [Hz]")
    parser.add_argument(
        "--point",
        action="append",
        default=None,
        help='Q entries to replace, e.g. "lam=0.1,vy=3e-5" (repeatable)',
    )
    args = parser.parse_args()
    points = [_parse(p) for p in args.point] if args.point else list(NEIGHBOURS)
    trajs = {m: vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), MANEUVERS[m](),
                            rate=args.rate, duration=3.0) for m in MANOEUVRES}  # fmt: skip
    for point in points:
        t0 = time.perf_counter()
        missed, rows = score(point, trajs, args.seeds, args.rate)
        took = time.perf_counter() - t0
        print(f"{missed} missed  {point or 'shipped DEFAULT_ND_Q'}  ({took:.1f} s)")
        for r in rows:
            print(f"    {r[0]:13s} diverged {r[1]}  cover >= {100 * r[2]:.1f}%  msz "
                  f"{r[3]:.2f}-{r[4]:.2f}  forces {100 * r[5]:.1f}% / {r[6]:.2f}  "
                  f"ANEES {r[7]:.1f}  NIS {r[8]:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
