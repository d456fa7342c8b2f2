"""Issue 19's 42 failing bad inputs, rebuilt from the issue text and re-run.

Every input is built at run time from one short simulated log (the thesis manoeuvre, 100 Hz,
2 s, 200 rows) in a temporary folder. The CLI runs in-process (`vke_jax.cli.main`): its
exit code and its stdout/stderr are captured, an exception escaping it counts as a crash
(a traceback). Each case states the outcome the issue demands:

- ``error``: exit 2 (or a `ValueError` from the Python API) with a message whose last line
  names the problem, no traceback, before any output is written;
- ``warning``: exit 1 with a one-line warning, the output complete (all rows; NaN rows
  after a divergence, ``fit_ok = 0`` where the log does not fit);
- ``intact``: a command interrupted (Ctrl-C, a full disk) after work started leaves the old
  output as it was and no partial new one;
- ``accepted``: exit 0, output written.

Prints one row per case: name, class, expected, observed, PASS/FAIL, and the counts.
Run: `python benchmarks/bad_inputs.py` (a few minutes; `-k TEXT` runs the matching cases).
"""

import argparse
import contextlib
import csv
import io
import json
import os
import tempfile
import time
import traceback

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import vke_jax.cli.reproduce as cli_reproduce  # noqa: E402
import vke_jax.cli.tune as cli_tune  # noqa: E402
import vke_jax.io.montecarlo as io_montecarlo  # noqa: E402
import vke_jax.io.tables as io_tables  # noqa: E402
import vke_jax.workflows.logs as wf_logs  # noqa: E402
from vke_jax import (  # noqa: E402
    BurckhardtParams,
    ThesisManeuver,
    VehicleParams,
    sample_sensors,
    simulate,
)
from vke_jax.cli import main  # noqa: E402
from vke_jax.estimators import default_nd_model  # noqa: E402
from vke_jax.estimators.linear_stochastic import run_ls  # noqa: E402
from vke_jax.estimators.nonlinear_deterministic import run_nd  # noqa: E402
from vke_jax.filters.ekf import run_filter, select_signals  # noqa: E402
from vke_jax.io import save_filter_params  # noqa: E402
from vke_jax.workflows.logs import estimate  # noqa: E402

RATE, DURATION, SEED = 100.0, 2.0, 5
COLUMNS = ("t", "delta", "Tb", "r", "omega_f", "omega_r", "ax", "ay")
CASES = []  # (name, class, expected, function)


def case(name, klass, expected):
    def register(fn):
        CASES.append((name, klass, expected, fn))
        return fn

    return register


class Context:
    """The simulated log and a scratch folder per case."""

    def __init__(self, root):
        self.root = root
        self.traj = simulate(VehicleParams(), BurckhardtParams(), ThesisManeuver(), rate=RATE,
                             duration=DURATION)  # fmt: skip
        self.z = np.asarray(sample_sensors(self.traj, key=jax.random.key(SEED)))
        z = self.z
        self.cols = {"t": np.asarray(self.traj.ts), "delta": np.asarray(self.traj.inputs[:, 0]),
                     "Tb": np.asarray(self.traj.inputs[:, 1]), "r": z[:, 0],
                     "omega_f": z[:, 1], "omega_r": z[:, 2], "ax": z[:, 3],
                     "ay": z[:, 4]}  # fmt: skip
        self.rows = len(self.cols["t"])
        self.n = 0

    def folder(self):
        self.n += 1
        path = os.path.join(self.root, f"case{self.n:02d}")
        os.makedirs(path)
        return path

    def log(self, path, change=None, *, bom=False):
        cols = {k: v.copy() for k, v in self.cols.items()}
        if change is not None:
            change(cols)
        io_tables.write_csv(path, list(COLUMNS), np.column_stack([cols[c] for c in COLUMNS]))
        if bom:
            with open(path, encoding="utf-8") as handle:
                text = handle.read()
            with open(path, "w", encoding="utf-8") as handle:
                handle.write("\ufeff" + text)
        return path

    def changed(self, change):
        cols = {k: v.copy() for k, v in self.cols.items()}
        change(cols)
        return cols


def cli(argv):
    """(exit code or "crash: <exception>", stdout, stderr) of `vke argv` run in-process."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse
            rc = exc.code
        except Exception as exc:  # a crash: what the user would see as a traceback
            traceback.print_exc(file=err)
            rc = f"crash: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    return rc, out.getvalue(), err.getvalue()


def short(text, n=90):
    text = " ".join(text.split())
    return text if len(text) <= n else text[: n - 3] + "..."


def read_table(path):
    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    header, body = rows[0], rows[1:]
    data = np.array([[float(c) if c else np.nan for c in r] for r in body]).reshape(-1, len(header))
    return header, data


def expect_error(rc, out, err, *needles):
    """exit 2, no traceback, the last line of stderr is the error and names the problem."""
    lines = [s for s in err.splitlines() if s.strip()]
    last = lines[-1] if lines else ""
    ok = rc == 2 and "Traceback" not in err and "error" in last
    ok &= all(n in last for n in needles)
    return f"exit {rc}: {short(last) if rc == 2 else short(str(rc))}", bool(ok)


def expect_api_error(fn, *needles):
    try:
        fn()
    except ValueError as exc:
        text = str(exc)
        ok = all(n in text for n in needles) and "{" not in text
        return f"ValueError: {short(text)}", ok
    except Exception as exc:
        return f"crash: {type(exc).__name__}: {short(str(exc))}", False
    return "accepted (no error)", False


# ------------------------------------------------------------------ class 1: divergence


def _gap(c):
    c["t"][100:] += 1e4  # a long gap (2.8 h) in the middle


def _spike(c):
    c["ay"][100] = 1e5  # a spike in one signal


def _ms(c):
    c["t"] = c["t"] * 1000.0  # times in ms


def _diverging(ctx, change, filt, *, chunk=None, overwrite=False):
    d = ctx.folder()
    log = ctx.log(os.path.join(d, "log.csv"), change)
    out = os.path.join(d, "est.csv")
    argv = ["estimate", "--log", log, "--out", out, "--filter", filt]
    if chunk:
        argv += ["--chunk", str(chunk)]
    if overwrite:
        rc0, *_ = cli(["estimate", "--log", ctx.log(os.path.join(d, "good.csv")), "--out", out,
                       "--filter", filt])  # fmt: skip
        if rc0 != 0:
            return f"the good run before exits {rc0}", False
    rc, out_text, err = cli(argv)
    if not isinstance(rc, int) or rc != 1:
        return f"exit {rc}: {short(err.splitlines()[-1] if err else out_text)}", False
    warnings = [s for s in out_text.splitlines() if "warning" in s]
    header, data = read_table(out)
    complete = data.shape[0] == ctx.rows
    fit_ok = data[:, header.index("fit_ok")]
    nan_rows = int(np.isnan(data[:, 1:-1]).all(1).sum())
    diverged = [s for s in warnings if "diverged" in s]
    if diverged:
        line = diverged[0]
        what = f"diverged {short(line.split('diverged ', 1)[1], 60)}; {nan_rows} NaN rows"
        ok = nan_rows > 0 and " at t = " in line and "after a step of dt" in line
    else:
        what = f"fit warning, no divergence: {short(warnings[0], 60)}" if warnings else "?"
        ok = bool(warnings) and (fit_ok == 0).any()
    return f"exit 1, {ctx.rows if complete else data.shape[0]} rows: {what}", bool(ok and complete)


for _filt in ("nd", "ls"):
    for _cause, _fn in (("a long time gap", _gap), ("a spike in ay", _spike),
                        ("times in ms", _ms)):  # fmt: skip
        case(f"estimate --filter {_filt}: {_cause}", 1, "warning")(
            lambda ctx, f=_fn, filt=_filt: _diverging(ctx, f, filt)
        )
case("estimate nd: diverging log over a good existing output", 1, "warning")(
    lambda ctx: _diverging(ctx, _spike, "nd", overwrite=True)
)


@case("estimate(...) API: a spike in ay", 1, "warning")
def _(ctx):
    try:
        est = estimate(ctx.changed(_spike), estimator="nd")
    except Exception as exc:
        return f"crash: {type(exc).__name__}: {short(str(exc))}", False
    if est.diverged_row is None:
        return f"no divergence; fit ok = {est.fit.ok}", not est.fit.ok
    i = est.diverged_row
    nan_after = bool(np.isnan(est.table[i:, 1:-1]).all())
    why = short(est.diverged_reason, 50)
    return (f"diverged_row {i} at t = {est.diverged_time:g} s, NaN after: {nan_after}; {why}",
            nan_after and bool(est.diverged_reason))  # fmt: skip


# ------------------------------------------------------------------ class 2: wrong units


def _g(c):
    c["ax"] /= 9.81
    c["ay"] /= 9.81


def _m_s(c):
    c["omega_f"] *= VehicleParams().Rw
    c["omega_r"] *= VehicleParams().Rw


def _neg_tb(c):
    c["Tb"] = -c["Tb"]


def _zero(c):
    c["omega_f"][1:30] = 0.0
    c["omega_r"][1:30] = 0.0


def _squeezed(c):
    c["t"] = c["t"] * (1e-3 / c["t"][-1])


def _misfit(ctx, change, filt, cause):
    d = ctx.folder()
    out = os.path.join(d, "est.csv")
    rc, out_text, err = cli(["estimate", "--log", ctx.log(os.path.join(d, "log.csv"), change),
                             "--out", out, "--filter", filt])  # fmt: skip
    if rc != 1:
        return f"exit {rc}: {short(err.splitlines()[-1] if err else 'no warning')}", False
    warnings = [s for s in out_text.splitlines() if "warning" in s]
    header, data = read_table(out)
    marked = int((data[:, header.index("fit_ok")] == 0).sum())
    named = any(cause in s for s in warnings)
    found = [s.split("likely: ", 1)[1] for s in warnings if "likely: " in s]
    what = short(found[0], 55) if found else short(warnings[0] if warnings else "", 55)
    return (f"exit 1, {marked} rows fit_ok = 0, cause {'named' if named else 'NOT named'}: "
            f"{what}", named and data.shape[0] == ctx.rows)  # fmt: skip


for _filt in ("nd", "ls"):
    for _what, _fn, _cause in (
        ("accelerations in g", _g, "given in g?"),
        ("wheel speeds in m/s", _m_s, "given in m/s?"),
        ("a negated brake torque", _neg_tb, "Negate Tb"),
        ("zero wheel speeds in the first rows", _zero, "omega_f and omega_r are 0 in"),
        ("the log squeezed into 1 ms", _squeezed, "look squeezed"),
    ):
        if _filt == "nd" and _fn is _neg_tb:
            continue  # nd does not read Tb: its own case below
        case(f"estimate --filter {_filt}: {_what}", 2, "warning")(
            lambda ctx, f=_fn, filt=_filt, cause=_cause: _misfit(ctx, f, filt, cause)
        )


@case("estimate --filter nd: a negated brake torque (nd does not read Tb)", 2, "accepted")
def _(ctx):
    # The default nd has the wheel speeds as states and delta as its only input: a wrong Tb
    # cannot make its estimates wrong, so it is rightly accepted with the correct log's
    # numbers (the LS case above, which reads Tb, must be flagged).
    d = ctx.folder()
    outs = []
    for name, change in (("ok", None), ("neg", _neg_tb)):
        out = os.path.join(d, f"{name}.csv")
        rc, _, err = cli(["estimate", "--log", ctx.log(os.path.join(d, f"{name}_log.csv"),
                          change), "--out", out, "--filter", "nd"])  # fmt: skip
        if rc != 0:
            return f"exit {rc} ({name}): {short(err or 'a warning')}", False
        outs.append(open(out, "rb").read())
    same = outs[0] == outs[1]
    return f"exit 0, output {'identical to' if same else 'DIFFERS from'} the correct log's", same


# ------------------------------------------------------------------ class 3: atomic writes


def _snapshot(folder):
    return {n: open(os.path.join(folder, n), "rb").read() for n in sorted(os.listdir(folder))}


def _interrupted(ctx, argv_of, target, attribute, *, calls=1, folder_out=False, fresh=False):
    """Run the command once (the good output), then again with `target.attribute` raising
    KeyboardInterrupt on its `calls`-th call: the old output must stay, no partial one."""
    d = ctx.folder()
    out = os.path.join(d, "out" if folder_out else "out.csv")
    argv = argv_of(d, out)
    if not fresh:
        rc, _, err = cli(argv)
        if rc != 0:
            return f"the good run exits {rc}: {short(err)}", False
    before = _snapshot(out) if folder_out and not fresh else None
    before_file = None if folder_out or fresh else open(out, "rb").read()
    listing = sorted(os.listdir(d))
    original = getattr(target, attribute)
    count = [0]

    def interrupt(*args, **kwargs):
        count[0] += 1
        if count[0] >= calls:
            raise KeyboardInterrupt  # Ctrl-C after work started
        return original(*args, **kwargs)

    setattr(target, attribute, interrupt)
    try:
        rc, _, err = cli(argv)
        outcome = f"exit {rc}"
    except KeyboardInterrupt:
        outcome = "interrupted"
    finally:
        setattr(target, attribute, original)
    if count[0] < calls:
        return f"{outcome} before the interruption point", False
    if fresh:
        left = sorted(set(os.listdir(d)) - set(listing))
        return f"{outcome}; new files left: {left or 'none'}", not left
    same = (_snapshot(out) == before) if folder_out else (open(out, "rb").read() == before_file)
    left = sorted(set(os.listdir(d)) - set(listing))
    return (f"{outcome}; old output {'intact' if same else 'CHANGED'}, temporary files left: "
            f"{left or 'none'}", same and not left)  # fmt: skip


def _estimate_argv(ctx, chunk=True):
    def argv(d, out):
        log = os.path.join(d, "log.csv")
        if not os.path.exists(log):
            ctx.log(log)
        return ["estimate", "--log", log, "--out", out, "--filter", "nd",
                *(["--chunk", "100"] if chunk else [])]  # fmt: skip

    return argv


_TUNE = "tune --filter ls --tune q --steps 1 --train-seeds 1 --test-seeds 1 --rate 100 "
_TUNE += "--duration 1 --no-progress --out"
_REPRODUCE = "reproduce --seeds 1 --estimators kinematic --offsets 0.1 --rate 100 --no-figures"
_MONTECARLO = "montecarlo --runs 2 --estimators kinematic --rate 100 --duration 0.6 "
_MONTECARLO += "--no-figures --no-progress --out"


def _command(text):
    return lambda d, out: [*text.split(), *(["--out"] if not text.endswith("--out") else []),
                           out]  # fmt: skip


case("estimate: Ctrl-C in the 2nd chunk over an existing output", 3, "intact")(
    lambda ctx: _interrupted(ctx, _estimate_argv(ctx), wf_logs._Runner, "block", calls=2)
)
case("estimate: Ctrl-C in the 2nd chunk, no output before", 3, "intact")(
    lambda ctx: _interrupted(
        ctx, _estimate_argv(ctx), wf_logs._Runner, "block", calls=2, fresh=True
    )  # fmt: skip
)
case("simulate: Ctrl-C mid-way through writing the CSV", 3, "intact")(
    lambda ctx: _interrupted(
        ctx, _command("simulate --rate 100 --duration 1"), io_tables, "format_cell", calls=50
    )  # fmt: skip
)
case("tune: failure writing tuning.png over an existing --out", 3, "intact")(
    lambda ctx: _interrupted(ctx, _command(_TUNE), cli_tune, "save_figures", folder_out=True)
)
case("reproduce: Ctrl-C after summary.md, before summary.json", 3, "intact")(
    lambda ctx: _interrupted(
        ctx, _command(_REPRODUCE), cli_reproduce, "write_json", folder_out=True
    )  # fmt: skip
)
case("montecarlo: Ctrl-C writing runs.csv over an existing --out", 3, "intact")(
    lambda ctx: _interrupted(
        ctx, _command(_MONTECARLO), io_montecarlo, "write_runs_csv", folder_out=True
    )  # fmt: skip
)


# ------------------------------------------------------------------ class 4: validation


@case("run_nd with a (T, 4) measurement array", 4, "error")
def _(ctx):
    return expect_api_error(lambda: run_nd(ctx.traj, ctx.z[:, :4], 0.1),
                            "must have shape (T, 5)", "got (201, 4)")  # fmt: skip


@case("run_ls with a (T, 4) measurement array", 4, "error")
def _(ctx):
    return expect_api_error(lambda: run_ls(ctx.traj, ctx.z[:, :4], 0.1),
                            "must have shape (T, 5)", "got (201, 4)")  # fmt: skip


@case("run_filter (nd model) with a P0 of the wrong size", 4, "error")
def _(ctx):
    model = default_nd_model()
    us, zs = select_signals(model, ctx.cols)
    n = len(model.state_names)
    x0 = np.zeros(n)
    x0[0] = 20.0
    return expect_api_error(lambda: run_filter(model, x0, np.eye(n - 1), ctx.traj.ts, us, zs),
                            "P0")  # fmt: skip


def _reproduce_offsets(ctx, value):
    out = os.path.join(ctx.folder(), "rep")
    observed, ok = expect_error(*cli(["reproduce", "--seeds", "1", "--estimators", "ls",
                                      "--offsets", value, "--rate", "100", "--no-figures",
                                      "--out", out]), "offset")  # fmt: skip
    left = os.path.exists(out) and os.listdir(out)
    return observed + ("; files left in --out" if left else ""), ok and not left


for _value in ("nan", "inf", "30"):
    case(f"reproduce --offsets {_value}", 4, "error")(
        lambda ctx, v=_value: _reproduce_offsets(ctx, v)
    )


@case("estimate --params with a NaN tire coefficient", 4, "error")
def _(ctx):
    d = ctx.folder()
    path = os.path.join(d, "params.json")
    save_filter_params(path, "nd", default_nd_model())
    data = json.load(open(path))
    data["tire"]["c1"] = float("nan")
    with open(path, "w") as handle:
        json.dump(data, handle)
    log = ctx.log(os.path.join(d, "log.csv"))
    return expect_error(*cli(["estimate", "--log", log, "--params", path, "--out",
                              os.path.join(d, "e.csv")]), "c1 must be finite")  # fmt: skip


# ------------------------------------------------------------------ class 5: messages


@case("estimate --out naming a directory", 5, "error")
def _(ctx):
    d = ctx.folder()
    return expect_error(*cli(["estimate", "--log", ctx.log(os.path.join(d, "log.csv")), "--out",
                              d]), "is a directory; name a file")  # fmt: skip


@case("simulate --out naming a directory", 5, "error")
def _(ctx):
    d = ctx.folder()
    return expect_error(*cli(["simulate", "--duration", "0.1", "--out", d]),
                        "is a directory; name a file")  # fmt: skip


@case("estimate --out under a file (unwritable path)", 5, "error")
def _(ctx):
    d = ctx.folder()
    log = ctx.log(os.path.join(d, "log.csv"))
    return expect_error(*cli(["estimate", "--log", log, "--filter", "kinematic", "--out",
                              os.path.join(log, "est.csv")]), "choose another --out")  # fmt: skip


def _params_case(ctx, write, *needles):
    d = ctx.folder()
    path = write(d)
    log = ctx.log(os.path.join(d, "log.csv"))
    return expect_error(*cli(["estimate", "--log", log, "--params", path, "--out",
                              os.path.join(d, "e.csv")]), *needles)  # fmt: skip


def _json_list(d):
    path = os.path.join(d, "list.json")
    with open(path, "w") as handle:
        handle.write("[1, 2]")
    return path


def _unknown_key(d):
    path = os.path.join(d, "params.json")
    save_filter_params(path, "nd", default_nd_model())
    data = json.load(open(path))
    data["tire"]["c4"] = 1.0
    with open(path, "w") as handle:
        json.dump(data, handle)
    return path


case("estimate --params: a JSON list", 5, "error")(
    lambda ctx: _params_case(ctx, _json_list, "must hold a JSON object")
)
case("estimate --params: an unknown tire key", 5, "error")(
    lambda ctx: _params_case(ctx, _unknown_key, "unknown 'tire' key(s) ['c4']")
)
case("estimate --params: a directory", 5, "error")(
    lambda ctx: _params_case(ctx, lambda d: d, "it is a directory")
)


@case("simulate --duration 1e6 (too long)", 5, "error")
def _(ctx):
    d = ctx.folder()
    observed, ok = expect_error(*cli(["simulate", "--duration", "1e6", "--out",
                                      os.path.join(d, "s.csv")]), "--duration")  # fmt: skip
    return observed, ok and "max_steps" not in observed


@case("estimate: a CSV starting with a byte-order mark", 5, "accepted")
def _(ctx):
    d = ctx.folder()
    out = os.path.join(d, "e.csv")
    rc, _, err = cli(["estimate", "--log", ctx.log(os.path.join(d, "log.csv"), bom=True),
                      "--filter", "kinematic", "--out", out])  # fmt: skip
    if rc != 0:
        return f"exit {rc}: {short(err)}", False
    header, data = read_table(out)
    return f"exit 0, {data.shape[0]} rows, header {','.join(header[:3])},...", header[0] == "t"


@case("tune with a run shorter than its window", 5, "error")
def _(ctx):
    d = ctx.folder()
    return expect_error(*cli(["tune", "--filter", "nd", "--tune", "burckhardt", "--duration",
                              "0.4", "--out", os.path.join(d, "t")]),
                        "ends before the tuning window")  # fmt: skip


@case("estimate(vx0=-3) API: a negative start speed passed by the user", 5, "error")
def _(ctx):
    return expect_api_error(lambda: estimate(ctx.cols, vx0=-3.0), "the start speed you passed")


@case("estimate(...) API: wheel speeds in rpm (the {hint} message)", 5, "error")
def _(ctx):
    def rpm(c):
        c["omega_f"] = c["omega_f"] * 60 / (2 * np.pi) * 10
        c["omega_r"] = c["omega_r"] * 60 / (2 * np.pi) * 10

    return expect_api_error(lambda: estimate(ctx.changed(rpm), estimator="kinematic"),
                            "looks like rpm", "--no-unit-check")  # fmt: skip


def main_() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-k", default="", help="run only the cases whose name contains this")
    args = parser.parse_args()
    selected = [c for c in CASES if args.k in c[0]]
    start = time.perf_counter()
    results = []
    with tempfile.TemporaryDirectory() as root:
        ctx = Context(root)
        for name, klass, expected, fn in selected:
            t0 = time.perf_counter()
            try:
                observed, ok = fn(ctx)
            except BaseException as exc:  # the case itself broke: report it, go on
                observed, ok = f"case error {type(exc).__name__}: {short(str(exc))}", False
            results.append((name, klass, expected, observed, ok))
            print(f"[{time.perf_counter() - t0:5.1f} s] {'PASS' if ok else 'FAIL'} {name}",
                  flush=True)  # fmt: skip
    print()
    print("| # | case | class | expected | observed | |\n|---|---|---|---|---|---|")
    for i, (name, klass, expected, observed, ok) in enumerate(results, 1):
        observed = observed.replace("|", "/")
        print(f"| {i} | {name} | {klass} | {expected} | {observed} | "
              f"{'PASS' if ok else 'FAIL'} |")  # fmt: skip
    passed = sum(r[-1] for r in results)
    print(f"\n{passed} of {len(results)} cases pass ({time.perf_counter() - start:.0f} s)")
    return 0 if passed == len(results) else 1


if __name__ == "__main__":
    raise SystemExit(main_())
