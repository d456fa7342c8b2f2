"""Issue 4 (d): 10,000 runs of the default ND filter, e uniform in [0, 1], per manoeuvre.

For each manoeuvre runs

    vke montecarlo --runs 10000 --offset-range 0:1 --maneuver M --estimators nd
        --devices 2 --no-figures --no-progress --out OUT/mc10k_M

(one after the other) and then checks what it wrote: `per_estimator.nd.diverged` and
`nonfinite` in metrics.json, and every row of runs.csv: the diverged flag, the nonfinite flag
and empty cells (the CLI writes a NaN or inf as an empty cell) in the per-run metrics
rmse_vx ... rmse_Fyr, nees_mean, nis_mean and lam_rmse. Empty `diverged_time` (not diverged)
and `lam_recovery_time` (lambda never within tolerance) cells are expected and counted apart.
Prints one line per manoeuvre and, for any diverged or non-finite run, its run index and e.

Run:  python benchmarks/montecarlo_10k.py [--runs 10000] [--out /tmp]
      [--maneuvers thesis step-steer sine-dwell friction-step] [--check-only]
"""

import argparse
import csv
import json
import os
import subprocess
import time

METRICS = ["rmse_vx", "rmse_vy", "rmse_r", "rmse_Fxf", "rmse_Fyf", "rmse_Fxr", "rmse_Fyr",
           "nees_mean", "nis_mean", "lam_rmse"]  # fmt: skip


def run(maneuver: str, runs: int, out: str, devices: int) -> float:
    command = ["vke", "montecarlo", "--runs", str(runs), "--offset-range", "0:1", "--maneuver",
               maneuver, "--estimators", "nd", "--devices", str(devices), "--no-figures",
               "--no-progress", "--out", out]  # fmt: skip
    start = time.perf_counter()
    subprocess.run(command, check=True)
    return time.perf_counter() - start


def check(out: str) -> dict:
    with open(os.path.join(out, "metrics.json")) as handle:
        metrics = json.load(handle)
    nd = metrics["per_estimator"]["nd"]
    bad, empty, rows = [], 0, 0
    no_recovery = 0
    with open(os.path.join(out, "runs.csv"), newline="") as handle:
        for row in csv.DictReader(handle):
            rows += 1
            missing = [c for c in METRICS if row[c] == ""]
            empty += len(missing)
            no_recovery += row["lam_recovery_time"] == ""
            if missing or row["diverged"] != "0" or row["nonfinite"] != "0":
                bad.append((int(row["run"]), float(row["e"]), missing, row["diverged"],
                            row["diverged_time"]))  # fmt: skip
    return {"maneuver": metrics["maneuver"], "runs": metrics["runs"], "rows": rows,
            "diverged": nd["diverged"], "nonfinite": nd["nonfinite"], "empty_cells": empty,
            "no_lambda_recovery": no_recovery, "bad": bad, "wall_s": metrics["wall_s"],
            "compile_s": metrics["compile_s"], "runs_per_s": metrics["runs_per_s"],
            "rmse_mean": nd["rmse_mean"], "anees": nd["anees"], "anis": nd["anis"]}  # fmt: skip


def _num(value) -> str:
    """metrics.json writes a NaN or inf as null."""
    return "null (NaN/inf)" if value is None else f"{value:.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10000)
    parser.add_argument("--out", default="/tmp", help="parent of the mc10k_<maneuver> dirs")
    parser.add_argument("--devices", type=int, default=2)
    default = ["thesis", "step-steer", "sine-dwell", "friction-step"]
    parser.add_argument("--maneuvers", nargs="+", default=default)
    parser.add_argument("--check-only", action="store_true", help="only check existing output")
    args = parser.parse_args()
    for maneuver in args.maneuvers:
        out = os.path.join(args.out, f"mc10k_{maneuver}")
        if not args.check_only:
            run(maneuver, args.runs, out, args.devices)
        c = check(out)
        rmse = c["rmse_mean"]
        print(f"{maneuver:<14} runs {c['runs']} (csv rows {c['rows']}): diverged {c['diverged']}, "
              f"nonfinite {c['nonfinite']}, empty metric cells {c['empty_cells']}, lambda not "
              f"recovered {c['no_lambda_recovery']}; wall {c['wall_s']:.0f} s (compile "
              f"{c['compile_s']:.0f} s, {c['runs_per_s']:.1f} runs/s); RMSE mean vx "
              f"{rmse['vx']:.3f} m/s, vy {rmse['vy']:.3f} m/s, r {rmse['r']:.4f} rad/s; "
              f"ANEES {_num(c['anees'])}, ANIS {_num(c['anis'])}", flush=True)  # fmt: skip
        if c["bad"]:
            e = sorted(b[1] for b in c["bad"])
            times = sorted(float(b[4]) for b in c["bad"] if b[4] != "")
            deciles = [sum(int(10 * v) == d for v in e) for d in range(10)]
            deciles[9] += sum(v == 1.0 for v in e)
            print(f"    {len(e)} bad runs: e in [{e[0]:.4f}, {e[-1]:.4f}], per e-decile "
                  f"{deciles}; divergence time min/median/max "
                  + (f"{times[0]:.3f}/{times[len(times) // 2]:.3f}/{times[-1]:.3f} s"
                     if times else "-"))  # fmt: skip
        for run_index, e, missing, diverged, at in c["bad"][:10]:
            print(f"    run {run_index} e = {e:.4f}: diverged {diverged} (t = {at or '-'} s), "
                  f"non-finite {missing}")  # fmt: skip
        if len(c["bad"]) > 10:
            print(f"    ... and {len(c['bad']) - 10} more")


if __name__ == "__main__":
    main()
