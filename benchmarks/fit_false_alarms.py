"""False-alarm rate (and detection rate) of the model-fit diagnostics on simulated logs.

Simulates every manoeuvre of `MANEUVERS` once, draws `--logs` sensor records over the noise
seeds (cycling the manoeuvres), runs `workflows.logs.estimate` on each log and counts the
logs whose `FitReport` is not ok (or that diverged). Prints the count, the rate, how many
were flagged from the innovations (rows with fit_ok = 0) and how many by a likely cause
from the data checks, and for each false alarm its message. With `--case` the logs are
corrupted first (issue 19's class 2: "g", "m/s", "negated-Tb", "zero-wheel-speeds",
"squeezed") and the count is the detections.
Run: `python benchmarks/fit_false_alarms.py --logs 100`.
"""

import argparse
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from vke_jax import BurckhardtParams, VehicleParams, sample_sensors, simulate  # noqa: E402
from vke_jax.estimators import get_estimator  # noqa: E402
from vke_jax.vehicle.maneuvers import MANEUVERS  # noqa: E402
from vke_jax.workflows.logs import estimate  # noqa: E402


def _g(log, rate):
    log["ax"] /= 9.81
    log["ay"] /= 9.81


def _ms(log, rate):
    log["omega_f"] *= VehicleParams().Rw
    log["omega_r"] *= VehicleParams().Rw


def _tb(log, rate):
    log["Tb"] = -log["Tb"]


def _zero(log, rate):
    n = int(0.3 * rate)
    log["omega_f"][1:n] = 0.0
    log["omega_r"][1:n] = 0.0


def _squeezed(log, rate):
    log["t"] = log["t"] * (1e-3 / log["t"][-1])


CASES = {"g": _g, "m/s": _ms, "negated-Tb": _tb, "zero-wheel-speeds": _zero,
         "squeezed": _squeezed}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--logs", type=int, default=100)
    parser.add_argument("--estimator", default="nd")
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--duration", type=float, default=3.0)
    parser.add_argument("--case", default=None, choices=sorted(CASES))
    args = parser.parse_args()
    trajs = {name: simulate(VehicleParams(), BurckhardtParams(), cls(), rate=args.rate,
                            duration=args.duration) for name, cls in MANEUVERS.items()}  # fmt: skip
    names = list(trajs)
    alarms, worst, start = [], [], time.perf_counter()
    by_innovations = by_cause = 0
    # A case that leaves every signal the estimator reads as it was (Tb on a run that does
    # not brake, or on an estimator without Tb) cannot be detected: it is left out.
    read = {"t", *get_estimator(args.estimator).signal_names}
    unchanged = []
    for i in range(args.logs):
        name = names[i % len(names)]
        traj = trajs[name]
        z = np.array(sample_sensors(traj, key=jax.random.key(1000 + i)))
        log = {"t": np.array(traj.ts), "delta": np.asarray(traj.inputs[:, 0]),
               "Tb": np.array(traj.inputs[:, 1]), "r": z[:, 0], "omega_f": z[:, 1],
               "omega_r": z[:, 2], "ax": z[:, 3], "ay": z[:, 4]}  # fmt: skip
        if args.case:
            before = {k: v.copy() for k, v in log.items()}
            CASES[args.case](log, args.rate)
            if all(np.array_equal(before[k], log[k]) for k in read):
                unchanged.append(f"{i} ({name})")
                continue
        result = estimate(log, estimator=args.estimator)
        fit = result.fit
        worst.append(max([fit.worst_nis, *(s for _, s in fit.worst)]))
        by_innovations += fit.misfit_rows > 0
        by_cause += bool(fit.causes)
        if not fit.ok or result.diverged_row is not None:
            why = fit.message or f"diverged: {result.diverged_reason}"
            alarms.append((i, name, why))
    wall = time.perf_counter() - start
    kind = f"{args.case!r} logs" if args.case else "correct logs"
    judged = args.logs - len(unchanged)
    scores = (f"largest windowed NIS score {max(worst):.1f} (median {np.median(worst):.1f})"
              if worst else "none judged")  # fmt: skip
    print(f"{args.estimator}, {judged} {kind} ({args.rate:g} Hz, {args.duration:g} s, "
          f"manoeuvres {', '.join(names)}): {len(alarms)} flagged (warning or divergence), rate "
          f"{len(alarms) / max(judged, 1):.1%}; {scores}; {wall:.0f} s")  # fmt: skip
    if unchanged:
        print(f"  left out, the case changes nothing {args.estimator} reads: logs "
              f"{', '.join(unchanged)}")  # fmt: skip
    print(f"  of these logs: {by_innovations} with fit_ok = 0 rows (the innovations), "
          f"{by_cause} with a likely cause named (the data checks)")  # fmt: skip
    for i, name, message in alarms if not args.case else alarms[:3]:
        print(f"  log {i} ({name}): {message}")


if __name__ == "__main__":
    main()
