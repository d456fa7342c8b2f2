"""`vke reproduce`: the thesis comparison over offsets and seeds, with figures and tables."""

import argparse
import os
import time

from ..estimators import truth_of
from ..filters.continuous import FORMS, ContinuousOptions
from ..io import ensure_writable_dir, load_filter_params, write_json
from ..workflows.reproduction import (
    MODES,
    THESIS_OFFSETS,
    THESIS_TABLE3,
    WINDOW,
    reproduce,
    step_statistics,
    summarize,
)
from ._args import parse_offsets

NAME = "reproduce"
FORCES = ("Fxf", "Fyf", "Fxr", "Fyr")


def add_parser(subparsers) -> None:
    """Register `vke reproduce`."""
    p = subparsers.add_parser(
        NAME,
        help="reproduce the thesis' LS vs ND comparison over offsets and noise seeds",
        description="Run the thesis manoeuvre, the kinematic, LS and ND estimators (and the "
        "ND filter exactly as the thesis has it, for comparison) for every offset and seed; "
        "write summary.json, summary.md and the figures.",
    )
    p.add_argument("--seeds", type=int, default=8, help="noise seeds per offset (8)")
    p.add_argument("--offsets", type=parse_offsets, default=THESIS_OFFSETS,
                   help="comma-separated initial offsets e (0.1,0.3,0.5,1)")  # fmt: skip
    p.add_argument("--rate", type=float, default=1000.0, help="sensor rate [Hz] (1000)")
    p.add_argument("--out", default="reproduction", help="output directory (./reproduction)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--params", help="params.json from `vke tune`: replaces that filter's model")
    p.add_argument("--mode", choices=MODES, default=MODES[0],
                   help="integration of the LS/ND filters: continuous-discrete (default) or "
                   "continuous (the thesis' Kalman-Bucy ODE; also runs the default for a "
                   "side-by-side table and reports Table 3 step statistics)")  # fmt: skip
    p.add_argument("--rtol", type=float, default=8e-4,
                   help="continuous mode: solver rtol (thesis ode45: 8e-4)")  # fmt: skip
    p.add_argument("--atol", type=float, default=8e-4,
                   help="continuous mode: solver atol (thesis ode45: 8e-4)")  # fmt: skip
    p.add_argument("--form", choices=FORMS, default="information",
                   help="continuous mode: integrate P^-1 (information, default) or P")  # fmt: skip
    p.add_argument("--max-steps", type=int, default=100_000,
                   help="continuous mode: solver step budget per run (100000)")  # fmt: skip
    p.set_defaults(run=run)


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.4g}"


def results_table(rows, title) -> list[str]:
    names = ("vx", "vy", "r", *FORCES)
    lines = [f"### {title}", "", "| estimator | e | " + " | ".join(
        f"{n} [{'m/s' if n[0] == 'v' else 'rad/s' if n == 'r' else 'N'}]" for n in names
    ) + " | diverged |", "|---|---|" + "---|" * (len(names) + 1)]  # fmt: skip
    for row in rows:
        cells = [
            f"{_fmt(row['rmse'].get(n))} ± {_fmt(row['rmse_std'].get(n))}"
            if row["rmse"].get(n) is not None else "-"
            for n in names
        ]  # fmt: skip
        lines.append(f"| {row['estimator']} | {row['e']:g} | " + " | ".join(cells)
                     + f" | {row['diverged']}/{row['runs']} |")  # fmt: skip
    return lines + [""]


def claims(rows) -> list[str]:
    """One sentence per thesis claim (MODEL.md section 8) on whether this run agrees."""
    by = {(r["estimator"], r["e"]): r for r in rows}
    offsets = sorted({r["e"] for r in rows})
    out = []
    kin = [by[("kinematic", e)]["rmse"]["vx"] for e in offsets]
    nd_vx = [by[("nd", e)]["rmse"]["vx"] for e in offsets]
    out.append(
        "- *The kinematic estimator is visibly wrong once the wheels slip* (Fig. 6): "
        + ("agrees" if all(k is not None and n is not None and k > 3 * n
                           for k, n in zip(kin, nd_vx, strict=True)) else "does not agree")
        + f": kinematic vx RMSE {', '.join(_fmt(k) for k in kin)} m/s against ND "
        f"{', '.join(_fmt(n) for n in nd_vx)} m/s (e = {', '.join(f'{e:g}' for e in offsets)})."
    )  # fmt: skip
    for e in offsets:
        ls, nd = by[("ls", e)]["rmse"], by[("nd", e)]["rmse"]
        better, worse = [], []
        for q in ("vx", "vy", "r", *FORCES):
            if ls.get(q) is None or nd.get(q) is None:
                continue
            (better if nd[q] < ls[q] else worse).append(f"{q} ({_fmt(nd[q])} vs {_fmt(ls[q])})")
        if e == 0.1:
            claim = ("*at e = 0.1, ND tracks vy, r and the forces better than LS, and LS is "
                     "slightly better for vx*")  # fmt: skip
            agree = all(not w.startswith(("vy", "r ", "F")) for w in worse) and any(
                w.startswith("vx") for w in worse)  # fmt: skip
        else:
            claim = f"*at e = {e:g}, ND tracks everything better than LS*"
            agree = not worse
        verdict = "agrees" if agree else "partly disagrees"
        out.append(
            f"- {claim}: {verdict}. ND better (ND vs LS RMSE): {', '.join(better) or 'nothing'};"
            f" ND not better: {', '.join(worse) or 'nothing'}."
        )
    return out


def side_by_side_table(continuous_rows, discrete_rows) -> list[str]:
    """Continuous vs continuous-discrete RMSE per estimator and offset, cells "cont / c-d"."""
    names = ("vx", "vy", "r", *FORCES)
    other = {(r["estimator"], r["e"]): r for r in discrete_rows}
    lines = ["| estimator | e | " + " | ".join(names) + " | diverged |",
             "|---|---|" + "---|" * (len(names) + 1)]  # fmt: skip
    for row in continuous_rows:
        base = other.get((row["estimator"], row["e"]))
        if base is None or row["estimator"] == "kinematic":
            continue
        cells = [f"{_fmt(row['rmse'].get(n))} / {_fmt(base['rmse'].get(n))}" for n in names]
        div = f"{row['diverged']}/{row['runs']} / {base['diverged']}/{base['runs']}"
        lines.append(f"| {row['estimator']} | {row['e']:g} | " + " | ".join(cells) + f" | {div} |")
    return lines + [""]


def table3(rows) -> list[str]:
    """Step statistics per estimator and offset beside the thesis' Table 3."""
    lines = ["| estimator | e | runs | failed | reached [s] | accepted (mean) | rejected (mean) "
             "| min step [s] | mean step [s] | thesis min step [s] | thesis mean step [s] |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(
            f"| {r['estimator']} | {r['e']:g} | {r['runs']} | {r['failed']} | "
            f"{r['t_end_min']:.4g} | "
            f"{r['accepted_mean']:.0f} | {r['rejected_mean']:.0f} | {r['min_step']:.3g} | "
            f"{r['mean_step']:.3g} | {_fmt(r['thesis_min_step'])} | {_fmt(r['thesis_mean_step'])} |"
        )
    failures = [line for r in rows for line in r["failures"]]
    if failures:
        lines += ["", "Failed solves (counted as diverged):", ""] + [f"- {f}" for f in failures]
    return lines + [""]


def continuous_section(summary) -> list[str]:
    """summary.md's continuous-mode part: the side-by-side table and Table 3."""
    solver = summary["solver"]
    return [
        "## Continuous vs continuous-discrete",
        "",
        f"RMSE over [{summary['window'][0]}, {summary['window'][1]}] s, mean over the seeds "
        "that did not diverge; each cell is *continuous / continuous-discrete* (same seeds, "
        "same design models and priors). Continuous mode: the Kalman-Bucy ODE of x_hat and "
        f"P (eqs 47-49, 59-61), {solver['solver']} at rtol = {solver['rtol']:g}, "
        f"atol = {solver['atol']:g}, {solver['form']} form, measurements held between "
        "samples, R read as the density R dt.",
        "",
        *side_by_side_table(summary["results"], summary["results_continuous_discrete"]),
        "## Step statistics (cf. the thesis' Table 3)",
        "",
        "Accepted and rejected steps are means over the seeds; min step is the smallest "
        "over the seeds, mean step = (time reached - t0) / accepted steps, averaged over "
        "the seeds; reached is the earliest time any seed's solve got to.",
        "",
        *table3(summary["step_statistics"]),
    ]


def write_summary_md(path, summary, elapsed_s) -> None:
    """Write summary.md: tables, the thesis claims checked, and the ND start comparison."""
    rows = summary["results"]
    nd_rows = [r for r in rows if r["estimator"] in ("nd", "nd_thesis")]
    lines = [
        "# Thesis reproduction",
        "",
        f"Filters integrated in {summary['mode']} mode. "
        f"Thesis manoeuvre, {summary['rate_hz']:g} Hz sensors, {summary['seeds']} noise seeds "
        f"per offset (seed i uses `jax.random.key(i)`). RMSE over t in "
        f"[{summary['window'][0]}, {summary['window'][1]}] s, mean ± std over the seeds that "
        f"did not diverge. Wall time {elapsed_s:.1f} s including compilation.",
        "",
        "Estimators: `kinematic` (eq 43); `ls` (17-state LS EKF, thesis Q0 = 0.1 I, P0 = 1e6 I);"
        " `nd` (8-state ND EKF, thesis x0 and P0 = 1e6 I with the robust start: split first "
        "updates, the suspension states' and lambda's physical bounds applied by PDF "
        "truncation, wheel-speed noise in the innovation covariance, lambda random walk; in "
        "continuous mode the bounds become a prior variance of 1 on the suspension states); "
        "`nd_thesis` (the ND EKF with one plain update per sample, Q = 0 and no bounds, as "
        "the thesis' equations read).",
        "",
        *results_table(rows, "Window [0.5, 3] s"),
        *results_table(summary["results_full"], "Whole run [0, 3] s"),
        "## The thesis' claims (MODEL.md section 8)",
        "",
        *claims(rows),
        "",
        "## Robust ND start vs the plain update",
        "",
        "Diverged runs (non-finite or non-positive covariance, or an estimate outside the "
        "physical range) per offset: "
        + "; ".join(f"{r['estimator']} e={r['e']:g}: {r['diverged']}/{r['runs']}"
                    for r in nd_rows) + ".",
        "",
        *(continuous_section(summary) if summary["mode"] == "continuous" else []),
        "The LS filter with the thesis' Q0 keeps its vx, vy offsets (no LS measurement "
        "depends on them) and its lateral forces drift apart after the inputs are released at "
        "1.8 s; that is the thesis' setting, reported as it is (`vke tune` addresses it).",
        "",
    ]  # fmt: skip
    with open(path, "w") as handle:
        handle.write("\n".join(lines))


def run(args: argparse.Namespace) -> int:
    """Run `vke reproduce`."""
    if args.seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {args.seeds}.")
    if not args.rate > 0:
        raise ValueError(f"--rate must be > 0 Hz, got {args.rate}.")
    if args.mode == "continuous" and not (args.rtol > 0 and args.atol > 0):
        raise ValueError(f"--rtol and --atol must be > 0, got {args.rtol}, {args.atol}.")
    out = ensure_writable_dir(args.out)
    start = time.perf_counter()

    def say(text):
        print(f"[{time.perf_counter() - start:6.1f} s] {text}", flush=True)

    continuous = None
    if args.mode == "continuous":
        continuous = ContinuousOptions(rtol=args.rtol, atol=args.atol, form=args.form,
                                       max_steps=args.max_steps)  # fmt: skip
    models = {}
    if args.params:
        kind, model = load_filter_params(args.params)
        models[f"{kind}_model"] = model
        say(f"using the tuned {kind.upper()} filter from {args.params}")
    common = {"seeds": args.seeds, "offsets": args.offsets, "rate": args.rate, "progress": say,
              **models}  # fmt: skip
    if continuous is not None:
        discrete = summarize(reproduce(**common), WINDOW)
    rep = reproduce(mode=args.mode, continuous=continuous, **common)
    say("computing error tables")
    summary = {
        "mode": args.mode,
        "window": list(WINDOW),
        "rate_hz": args.rate,
        "seeds": args.seeds,
        "results": summarize(rep, WINDOW),
        "results_full": summarize(rep, (0.0, float(rep.traj.ts[-1]))),
    }
    if continuous is not None:
        stats = step_statistics(rep)
        summary["results_continuous_discrete"] = discrete
        summary["solver"] = {"solver": "Dopri5", "rtol": args.rtol, "atol": args.atol,
                             "form": args.form, "max_steps": args.max_steps}  # fmt: skip
        summary["step_statistics"] = stats
        summary["thesis_table3"] = THESIS_TABLE3
        for line in (f for row in stats for f in row["failures"]):
            say(f"solve failed: {line}")
    write_json(os.path.join(out, "summary.json"), summary)
    if not args.no_figures:
        say("drawing figures")
        from ..plots.figures import reproduction_figures

        reproduction_figures(rep, truth_of(rep.traj), out)
    write_summary_md(os.path.join(out, "summary.md"), summary, time.perf_counter() - start)
    say(f"wrote {out}/summary.json, {out}/summary.md" + ("" if args.no_figures else " and figures"))
    return 0
