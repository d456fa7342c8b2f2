"""The reproduction's report: error tables, the thesis' claims checked, summary.json/.md.

Library code on top of `reproduction`: `summary_dict` builds the summary.json contract,
`summary_markdown` the text of summary.md; `vke reproduce` writes them.
"""

from .._constants import ESTIMATE_NAMES, UNITS, WINDOW
from ..evaluation.consistency import COVERAGE_NAMES
from .reproduction import (
    THESIS_TABLE3,
    Reproduction,
    consistency_summary,
    step_statistics,
    summarize,
)


def summary_dict(
    rep: Reproduction, *, rate_hz: float, seeds: int, discrete_rows=None, solver: dict | None = None
) -> dict:
    """The summary.json contract of a reproduction.

    Keys: "mode", "window", "rate_hz", "seeds", "results" (`summarize` over `WINDOW`),
    "results_full" (over the whole run), "consistency" (`consistency_summary` over
    `WINDOW`: 3-sigma coverage and mean z^2 per estimator, offset and quantity); in
    continuous mode also
    "results_continuous_discrete" (`discrete_rows`), "solver", "step_statistics" and
    "thesis_table3".

    Args:
        rep: the reproduction. rate_hz: sensor rate [Hz]. seeds: seeds per offset.
        discrete_rows: continuous mode: the `summarize` rows of the same seeds in the
            default mode. solver: continuous mode: the solver settings to report.
    """
    summary = {
        "mode": rep.mode,
        "window": list(WINDOW),
        "rate_hz": rate_hz,
        "seeds": seeds,
        "results": summarize(rep, WINDOW),
        "results_full": summarize(rep, (0.0, float(rep.traj.ts[-1]))),
        "consistency": consistency_summary(rep, WINDOW),
    }
    if rep.mode == "continuous":
        summary["results_continuous_discrete"] = discrete_rows
        summary["solver"] = solver
        summary["step_statistics"] = step_statistics(rep)
        summary["thesis_table3"] = THESIS_TABLE3
    return summary


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.4g}"


def results_table(rows, title) -> list[str]:
    """A markdown table of RMSE mean ± std per estimator and offset, with divergences.

    Args:
        rows: `summarize` rows. title: the table's heading.

    Returns:
        The table's lines.
    """
    names = ESTIMATE_NAMES
    lines = [f"### {title}", "", "| estimator | e | " + " | ".join(
        f"{n} [{UNITS[n]}]" for n in names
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


def consistency_table(rows) -> list[str]:
    """A markdown table of 3-sigma coverage and mean z^2 per estimator and offset.

    Args:
        rows: `consistency_summary` rows.

    Returns:
        The table's lines; a cell is "coverage % / mean z^2", "-" where the estimator
        reports no std of the quantity.
    """
    lines = ["| estimator | e | " + " | ".join(COVERAGE_NAMES) + " | diverged |",
             "|---|---|" + "---|" * (len(COVERAGE_NAMES) + 1)]  # fmt: skip
    for row in rows:
        if row.get("note"):
            cells = [row["note"]] + [""] * (len(COVERAGE_NAMES) - 1)
        else:
            q = row["quantities"]
            cells = [f"{100 * q[n]['cover3']:.1f}% / {q[n]['msz']:.3g}" if n in q else "-"
                     for n in COVERAGE_NAMES]  # fmt: skip
        lines.append(f"| {row['estimator']} | {row['e']:g} | " + " | ".join(cells)
                     + f" | {row['diverged']}/{row['runs']} |")  # fmt: skip
    return lines + [""]


def claims(rows, *, kinematic: str = "kinematic", ls: str = "ls", nd: str = "nd") -> list[str]:
    """One sentence per thesis claim (MODEL.md section 8) on whether this run agrees.

    The claims compare the thesis' kinematic, LS and ND estimators; the keywords name the
    results (estimator names) that stand for them. A claim whose estimators were not run
    is left out.

    Args:
        rows: `summarize` rows.
        kinematic, ls, nd: the result names of the three estimators the claims are about.

    Returns:
        Markdown bullet lines.
    """
    by = {(r["estimator"], r["e"]): r for r in rows}
    offsets = sorted({r["e"] for r in rows})
    ran = {r["estimator"] for r in rows}
    out = []
    if nd not in ran:
        return out
    nd_vx = [by[(nd, e)]["rmse"]["vx"] for e in offsets]
    kin = [by[(kinematic, e)]["rmse"]["vx"] for e in offsets] if kinematic in ran else None
    out += [] if kin is None else [
        "- *The kinematic estimator is visibly wrong once the wheels slip* (Fig. 6): "
        + ("agrees" if all(k is not None and n is not None and k > 3 * n
                           for k, n in zip(kin, nd_vx, strict=True)) else "does not agree")
        + f": kinematic vx RMSE {', '.join(_fmt(k) for k in kin)} m/s against ND "
        f"{', '.join(_fmt(n) for n in nd_vx)} m/s (e = {', '.join(f'{e:g}' for e in offsets)})."
    ]  # fmt: skip
    for e in offsets if ls in ran else ():
        ls_rmse, nd_rmse = by[(ls, e)]["rmse"], by[(nd, e)]["rmse"]
        better, worse = [], []
        for q in ESTIMATE_NAMES:
            a, b = nd_rmse.get(q), ls_rmse.get(q)
            if a is None or b is None:
                continue
            (better if a < b else worse).append(f"{q} ({_fmt(a)} vs {_fmt(b)})")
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


def side_by_side_table(continuous_rows, discrete_rows, filters) -> list[str]:
    """Continuous vs continuous-discrete RMSE per filter and offset, cells "cont / c-d".

    Args:
        continuous_rows, discrete_rows: `summarize` rows of the two modes.
        filters: the names of the estimators that have a filter (the others are the same in
            both modes and left out).
    """
    names = ESTIMATE_NAMES
    other = {(r["estimator"], r["e"]): r for r in discrete_rows}
    lines = ["| estimator | e | " + " | ".join(names) + " | diverged |",
             "|---|---|" + "---|" * (len(names) + 1)]  # fmt: skip
    for row in continuous_rows:
        base = other.get((row["estimator"], row["e"]))
        if base is None or row["estimator"] not in filters:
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


def continuous_section(summary, filters) -> list[str]:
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
        *side_by_side_table(summary["results"], summary["results_continuous_discrete"], filters),
        "## Step statistics (cf. the thesis' Table 3)",
        "",
        "Accepted and rejected steps are means over the seeds; min step is the smallest "
        "over the seeds, mean step = (time reached - t0) / accepted steps, averaged over "
        "the seeds; reached is the earliest time any seed's solve got to.",
        "",
        *table3(summary["step_statistics"]),
    ]


def summary_markdown(summary, estimators, elapsed_s) -> str:
    """summary.md: tables, the thesis claims checked, and the ND start comparison.

    Args:
        summary: the summary.json dict (`summary_dict`). estimators: the estimators run.
        elapsed_s: wall time to report [s].
    """
    rows = summary["results"]
    lambda_filters = {est.name for est in estimators if est.has_lambda}
    nd_rows = [r for r in rows if r["estimator"] in lambda_filters]
    filters = {est.name for est in estimators if est.model is not None}
    lines = [
        "# Thesis reproduction",
        "",
        f"Filters integrated in {summary['mode']} mode. "
        f"Thesis manoeuvre, {summary['rate_hz']:g} Hz sensors, {summary['seeds']} noise seeds "
        f"per offset (seed i uses `jax.random.key(i)`). RMSE over t in "
        f"[{summary['window'][0]}, {summary['window'][1]}] s, mean ± std over the seeds that "
        f"did not diverge. Wall time {elapsed_s:.1f} s including compilation.",
        "",
        "Estimators: " + "; ".join(f"`{est.name}` ({est.description or est.label})"
                                   for est in estimators) + ".",
        "",
        *results_table(rows, "Window [0.5, 3] s"),
        *results_table(summary["results_full"], "Whole run [0, 3] s"),
        "## Consistency of the reported standard deviations",
        "",
        f"Over t in [{summary['window'][0]}, {summary['window'][1]}] s and every seed that "
        "did not diverge (diverged seeds are left out): the share of samples with |error| <= "
        "3 std (99.7% for a consistent filter) / the mean of (error / std)^2 (1 for a "
        "consistent filter). A quantity without a std (not reported, or unobservable: NaN "
        "std) is \"-\".",
        "",
        *consistency_table(summary["consistency"]),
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
        *(continuous_section(summary, filters) if summary["mode"] == "continuous" else []),
        "The LS filter with the thesis' Q0 keeps its vx, vy offsets (no LS measurement "
        "depends on them) and its lateral forces drift apart after the inputs are released at "
        "1.8 s; that is the thesis' setting, reported as it is (`vke tune` addresses it; "
        "`ls_tuned` has force covariances that cover its errors).",
        "",
    ]  # fmt: skip
    return "\n".join(lines)
