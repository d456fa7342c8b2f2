"""`vke reproduce`: the thesis comparison over offsets and seeds, with figures and tables."""

import argparse
import os
import time

from ..estimators import truth_of
from ..io import ensure_writable_dir, load_filter_params, write_json
from ..reproduction import THESIS_OFFSETS, WINDOW, reproduce, summarize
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


def write_summary_md(path, summary, elapsed_s) -> None:
    """Write summary.md: tables, the thesis claims checked, and the ND start comparison."""
    rows = summary["results"]
    nd_rows = [r for r in rows if r["estimator"] in ("nd", "nd_thesis")]
    lines = [
        "# Thesis reproduction",
        "",
        f"Thesis manoeuvre, {summary['rate_hz']:g} Hz sensors, {summary['seeds']} noise seeds "
        f"per offset (seed i uses `jax.random.key(i)`). RMSE over t in "
        f"[{summary['window'][0]}, {summary['window'][1]}] s, mean ± std over the seeds that "
        f"did not diverge. Wall time {elapsed_s:.1f} s including compilation.",
        "",
        "Estimators: `kinematic` (eq 43); `ls` (17-state LS EKF, thesis Q0 = 0.1 I, P0 = 1e6 I);"
        " `nd` (8-state ND EKF, thesis x0/P0 with the robust start: split first updates, "
        "wheel-speed noise in the innovation covariance, lambda random walk); `nd_thesis` (the "
        "ND EKF with one plain update per sample and Q = 0, as the thesis' equations read).",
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
    out = ensure_writable_dir(args.out)
    start = time.perf_counter()

    def say(text):
        print(f"[{time.perf_counter() - start:6.1f} s] {text}", flush=True)

    models = {}
    if args.params:
        kind, model = load_filter_params(args.params)
        models[f"{kind}_model"] = model
        say(f"using the tuned {kind.upper()} filter from {args.params}")
    rep = reproduce(seeds=args.seeds, offsets=args.offsets, rate=args.rate, progress=say,
                    **models)  # fmt: skip
    say("computing error tables")
    summary = {
        "window": list(WINDOW),
        "rate_hz": args.rate,
        "seeds": args.seeds,
        "results": summarize(rep, WINDOW),
        "results_full": summarize(rep, (0.0, float(rep.traj.ts[-1]))),
    }
    write_json(os.path.join(out, "summary.json"), summary)
    if not args.no_figures:
        say("drawing figures")
        from ..plots import reproduction_figures

        reproduction_figures(rep, truth_of(rep.traj), out)
    write_summary_md(os.path.join(out, "summary.md"), summary, time.perf_counter() - start)
    say(f"wrote {out}/summary.json, {out}/summary.md" + ("" if args.no_figures else " and figures"))
    return 0
