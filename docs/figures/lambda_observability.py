"""Figure for docs/model.md, "Honest uncertainty": lambda's std while the tires coast.

Braking in a turn (0-1 s), coasting with no steer and no brake (1-2 s; the road friction
drops from 1 to 0.4 at 1.5 s, unseen), then braking in a turn again (2-3 s). Run from the
repository root: `python docs/figures/lambda_observability.py` (about a minute); writes
docs/img/lambda_observability.png.
"""

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import vke_jax as vk  # noqa: E402

SEEDS = 4


def maneuver() -> vk.TabulatedManeuver:
    """The table: braking in a turn, coasting, braking in a turn (zero-order hold)."""
    times = np.array([0.0, 1.0, 1.5, 2.0])
    delta = np.array([0.04, 0.0, 0.0, 0.04])
    brake = np.array([800.0, 0.0, 0.0, 800.0])
    lam = np.array([1.0, 1.0, 0.4, 0.4])
    return vk.TabulatedManeuver(times, delta, brake, lam)


def main(path: str = "docs/img/lambda_observability.png") -> None:
    traj = vk.simulate(vk.VehicleParams(), vk.BurckhardtParams(), maneuver(), rate=1000.0,
                       duration=3.0)  # fmt: skip
    nd = vk.get_estimator("nd")

    @jax.jit
    def run(key):
        out = nd.run_record(traj, vk.sample_sensors(traj, key=key), 0.5)
        return out.lam, out.lam_std

    ts = np.asarray(traj.ts)
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    for seed in range(SEEDS):
        lam, std = (np.asarray(a) for a in run(jax.random.key(seed)))
        ax1.plot(ts, lam, color="tab:blue", lw=0.8, label="ND estimate" if seed == 0 else None)
        ax1.fill_between(ts, lam - 3 * std, lam + 3 * std, color="tab:blue", alpha=0.08,
                         label="+-3 std" if seed == 0 else None)  # fmt: skip
        ax2.plot(ts, std, color="tab:blue", lw=0.8)
    ax1.plot(ts, np.asarray(traj.lam), "k--", label="truth")
    for ax in (ax1, ax2):
        ax.axvspan(1.0, 2.0, color="0.9", zorder=0)
    ax1.set_ylim(0.0, 1.6)
    ax1.set_ylabel("lambda [-]")
    ax1.legend(loc="upper right")
    ax1.set_title(
        "Coasting (grey): little slip, lambda barely observable: its std widens, then shrinks"
    )
    ax2.set_yscale("log")
    ax2.set_ylabel("lambda std [-]")
    ax2.set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
