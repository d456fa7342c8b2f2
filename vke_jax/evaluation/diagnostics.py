"""Model-fit diagnostics: does a log fit the filter's design model?

A filter that is fed wrong units or signs that pass the range checks (accelerations in g,
wheel speeds in m/s, a negated brake torque, a log squeezed in time) still returns smooth
estimates with a small std: confident garbage. What gives it away is the innovation: the
measurements keep disagreeing with what the filter predicts, far beyond the innovation
covariance S. This module judges that from a run's innovations, one block of rows at a
time (so a long log can be streamed), in two ways:

- the NIS over a trailing window of `FIT_WINDOW_S` seconds (at least `FIT_MIN_WINDOW`
  samples, counted at the log's median sample interval) against its chi-square bound:
  the window's summed NIS over its summed degrees of freedom k (measured entries) must stay
  below `FIT_MARGIN` times chi2_{0.999}(k)/k; the same test per measured signal on the
  normalised innovation nu_j = innovation_j / sqrt(S_jj). A row whose window fails is
  marked ``fit_ok = 0``. The margin is wide on purpose: a mildly miscalibrated S (a NIS a
  few times its degrees of freedom) must not raise an alarm, nor must the lag of a filter
  behind a step of the inputs (a step steer: ~0.05 s of innovations 6x their sigma), while
  wrong units give windows tens to thousands of times over the bound;
- likely causes from the data, independent of the filter (and reported even when the
  innovations look fine): the ratio of ay to the kinematic v r (v = Rw (omega_f +
  omega_r)/2), of the integral of ax to the change of v, the sample rate, zero wheel
  speeds while the car moves, and a brake torque that is negative while the car brakes.

All thresholds are the constants below. The monitor is NumPy code that runs after the
compiled filter; it costs a few array passes per block.

Example:
    >>> import numpy as np
    >>> mon = FitMonitor(("r", "ax", "ay"), wheel_radius=0.3)
    >>> rng = np.random.default_rng(0)
    >>> T = 200
    >>> t = np.arange(T) * 0.01
    >>> signals = {"omega_f": np.full(T, 70.0), "omega_r": np.full(T, 70.0),
    ...            "r": np.full(T, 0.1), "ax": np.zeros(T), "ay": np.full(T, 2.1)}
    >>> nu = rng.standard_normal((T, 3))
    >>> ok = mon.block(t, signals, nu, np.ones((T, 3), bool))
    >>> bool(ok.all()), mon.report().ok
    (True, True)
"""

import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..filters.ekf import FilterOptions, model_bounds, predict, update
from ..filters.models.linear_stochastic import LinearStochasticModel

# ------------------------------------------------------------------ thresholds (one place)
FIT_WINDOW_S = 0.5  # s: the trailing window of the NIS test
FIT_MIN_WINDOW = 20  # samples: the shortest window (a slow or squeezed log)
FIT_MIN_DOF = 10  # a window needs this many measured entries before it is judged
FIT_QUANTILE_Z = 3.090232306167813  # the normal 99.9% quantile (chi-square bound's level)
FIT_MARGIN = 20.0  # a window fails above FIT_MARGIN times its chi-square 99.9% bound
G = 9.80665  # m/s^2: accelerations given in g are this many times too small
# A data ratio within this factor of an expected one is taken as that cause: ay / (v r)
# is close to 1 on a correct log; the integral of ax over the change of the wheel speed v
# less so (braked wheels slip: on a 2 s thesis log that ends braking it is 0.6).
RATIO_TOLERANCE = 1.5
AX_RATIO_TOLERANCE = 3.0
# Data checks need this much excitation to be judged.
MIN_LATERAL = 0.5  # m/s^2: RMS of v r over the rows used for the ay ratio
MIN_SPEED_CHANGE = 1.0  # m/s: change of the wheel speed v over the log for the ax ratio
MIN_SPEED = 1.0  # m/s: rows slower than this (by the wheel speeds) carry no v r
MAX_SAMPLE_RATE = 1e5  # Hz: a faster log is almost surely squeezed in time
ZERO_WHEEL_SPEED = 1e-6  # rad/s: a wheel speed this small counts as zero
MOVING_SPEED = 2.0  # m/s: a median wheel speed above this means the car moves
MIN_BRAKE_TORQUE = 50.0  # N m: |Tb| above this counts as braking for the sign check
# Design models whose innovation covariance is known to be too small take a wider margin:
# the thesis LS filter's windowed per-signal nu^2 reaches 170x its chi-square bound on a
# correct 100 Hz thesis log (0.5 s windows), a negated brake torque 950x; on sine-with-dwell
# logs its ay innovations stay ~4000x over the bound (a misfit of the LS model itself).
# Measured with the ND filter with wheel-speed inputs (`nd_inputs`): correct logs stay
# below FIT_MARGIN but for 1 in 100 (benchmarks/fit_false_alarms.py). The default nd (wheel
# speeds as states): 0 of 100 correct logs flagged, their windowed scores <= 1.0 jointly and
# <= 1.8 per signal (omega_f while braking); its 3 of 20 flagged before its suspension prior
# was set were true misfits (state errors ~100 sigma, NEES 10^4), not a calibration issue.
FIT_MARGINS = ((LinearStochasticModel, 400.0),)
# A divergence report names the measured entries whose innovation exceeded this [sigma].
LARGE_INNOVATION = 5.0


def chi2_quantile(dof, z: float = FIT_QUANTILE_Z):
    """The chi-square quantile of `dof` degrees of freedom at the normal quantile z.

    Wilson-Hilferty: k (1 - 2/(9k) + z sqrt(2/(9k)))^3, within 1% of the exact quantile for
    k >= 10 (2% at k = 3) at the 99.9% level (the package's core does not depend on SciPy).

    Args:
        dof: degrees of freedom k (scalar or array, > 0).
        z: the standard normal quantile of the level (default 99.9%).

    Example:
        >>> round(float(chi2_quantile(50)), 1)  # scipy.stats.chi2.ppf(0.999, 50) = 86.66
        86.7
    """
    k = np.asarray(dof, float)
    c = 2.0 / (9.0 * k)
    return k * (1.0 - c + z * np.sqrt(c)) ** 3


def default_fit_margin(model) -> float:
    """The `FitMonitor` margin of a design model: `FIT_MARGINS`' entry, else `FIT_MARGIN`."""
    for kind, margin in FIT_MARGINS:
        if isinstance(model, kind):
            return margin
    return FIT_MARGIN


def divergence_reason(model, state, t, u, z, *, options: FilterOptions | None = None) -> str:
    """Which health check a filter step fails, and what triggered it, in one sentence.

    Repeats `filters.ekf.step`'s predict and update from the last healthy state and checks
    the posterior part by part, as `filters._innovation.is_healthy` does at once: a
    non-finite state (naming the entries), a non-finite covariance, a non-positive variance,
    or `model.is_plausible` false. The trigger: the time step and the measured entries
    whose innovation exceeded `LARGE_INNOVATION` sigma.

    Args:
        model: the design model. state: the `FilterState` before the diverged sample.
        t: its time [s]. u: (p,) its input. z: (m,) its measurement (NaN missing).
        options: the filter options of the run.

    Returns:
        e.g. "the estimate left the model's physical range (vx = -3.1, ...) after a step of
        dt = 0.001 s; innovations beyond 5 sigma: ay (312 sigma)".
    """
    options = FilterOptions() if options is None else options
    dt = float(t) - float(state.t)
    x_pred, P_pred = predict(model, state.x, state.P, state.u, jnp.asarray(dt),
                             substeps=options.substeps)  # fmt: skip
    split = options.split_samples > 0 and int(state.index) < options.split_samples
    x, P, info = update(
        model, x_pred, P_pred, jnp.asarray(z, float), jnp.asarray(u, float),
        iterations=options.iterations, splits=options.splits if split else 1,
        split_ratio=options.split_ratio, bounds=model_bounds(model, options),
    )  # fmt: skip
    names = model.state_names
    x, P = np.asarray(x), np.asarray(P)
    nonfinite = [names[i] for i in np.flatnonzero(~np.isfinite(x))]
    if nonfinite:
        check = f"the state is not finite ({', '.join(nonfinite)})"
    elif not np.isfinite(P).all():
        check = "the covariance P is not finite"
    elif not (np.diagonal(P) > 0).all():
        bad = [names[i] for i in np.flatnonzero(~(np.diagonal(P) > 0))]
        check = f"a variance is not positive ({', '.join(bad)})"
    elif not bool(model.is_plausible(jnp.asarray(x))):
        shown = ", ".join(f"{n} = {x[i]:.3g}" for i, n in enumerate(names[:4]))
        check = f"the estimate left the model's physical range (is_plausible: {shown})"
    else:
        check = "the health check failed in the compiled run (not reproduced step by step)"
    y = np.asarray(info.innovation)
    S = np.asarray(info.innovation_cov)
    with np.errstate(invalid="ignore", divide="ignore"):
        sigma = np.abs(y) / np.sqrt(np.diagonal(S))
    measured = model.measurement_names
    z = np.asarray(z, float)
    large = [(float(sigma[j]), n) for j, n in enumerate(measured)
             if np.isfinite(z[j]) and not sigma[j] <= LARGE_INNOVATION]  # fmt: skip
    large.sort(reverse=True)
    trigger = (
        f"; innovations beyond {LARGE_INNOVATION:g} sigma: "
        + ", ".join(f"{n} ({v:.3g} sigma)" for v, n in large)
        if large
        else ""
    )
    return f"{check} after a step of dt = {dt:.3g} s{trigger}"


class FitReport(NamedTuple):
    """The verdict of a `FitMonitor` on a whole log.

    Attributes:
        ok: no window failed and no likely cause was found.
        rows: rows seen. misfit_rows: rows marked ``fit_ok = 0``.
        span: (t_first, t_last) [s] of the misfit rows, or None.
        worst: ((signal, score), ...) the signals whose windows failed, worst first; the
            score is the largest windowed mean nu_j^2 over its chi-square bound.
        worst_nis: the largest windowed NIS over its chi-square bound (0 if none judged).
        causes: sentences naming a likely cause and its fix, computed from the data.
        message: the one-line warning ("" when ok).
    """

    ok: bool
    rows: int
    misfit_rows: int
    span: tuple[float, float] | None
    worst: tuple[tuple[str, float], ...]
    worst_nis: float
    causes: tuple[str, ...]
    message: str


class _Window:
    """Trailing-window sums of a (T, c) series carried across blocks."""

    def __init__(self, columns: int, length: int):
        self.length = length
        self.tail = np.zeros((0, columns))

    def sums(self, values: np.ndarray) -> np.ndarray:
        joined = np.concatenate([self.tail, values])
        csum = np.concatenate([np.zeros((1, joined.shape[1])), np.cumsum(joined, axis=0)])
        end = np.arange(len(self.tail) + 1, len(joined) + 1)
        start = np.maximum(end - self.length, 0)
        self.tail = joined[-(self.length - 1) :] if self.length > 1 else joined[:0]
        return csum[end] - csum[start]


class FitMonitor:
    """Judges, block by block, whether a log fits a filter's design model.

    Feed it the rows of a run in order (`block`); it returns each row's ``fit_ok`` and
    accumulates what `report` needs. See the module docstring for the tests.

    Args:
        measurement_names: the filter's measured signals, length m (() for an estimator
            without innovations: only the data checks run).
        wheel_radius: Rw [m] of the design model's car (the kinematic speed).
        window: the trailing window [s] (`FIT_WINDOW_S`); its sample count is fixed from
            the first block's median sample interval (at least `FIT_MIN_WINDOW`).
        margin: how far over its chi-square bound a window may go (`FIT_MARGIN`).
    """

    def __init__(
        self,
        measurement_names: Sequence[str],
        *,
        wheel_radius: float,
        window: float = FIT_WINDOW_S,
        margin: float = FIT_MARGIN,
    ):
        if not (window > 0 and margin > 0):
            raise ValueError(f"window [s] and margin must be > 0, got {window}, {margin}.")
        self.window_s = float(window)
        self.names = tuple(measurement_names)
        self.Rw = float(wheel_radius)
        self.margin = float(margin)
        m = len(self.names)
        # Columns: [sum NIS, sum dof, per signal: sum nu^2, count]; made at the first block.
        self._window = None
        self.rows = 0
        self.misfit = 0
        self.span = None
        self.worst = np.zeros(m)
        self.worst_nis = 0.0
        # Data checks: running sums.
        self._s = {"ay_vr": 0.0, "vr2": 0.0, "n_vr": 0, "ax_dt": 0.0, "t0": None, "t1": None,
                   "v0": None, "v1": None, "zero_rows": 0, "zero_first": None,
                   "zero_last": None, "moving": [], "tb_neg_brake": 0, "tb_brake": 0,
                   "ax_brake": 0.0, "t_first": None, "t_prev": None}  # fmt: skip

    def block(
        self,
        t: np.ndarray,
        signals: Mapping[str, np.ndarray],
        nu: np.ndarray | None,
        present: np.ndarray | None,
        nis: np.ndarray | None = None,
    ) -> np.ndarray:
        """Judge the next rows of the run.

        Args:
            t: (T,) sample times [s].
            signals: {name: (T,)} the log's columns (SI units): omega_f, omega_r, r, ax, ay
                and, if the estimator reads it, Tb (missing ones skip their check).
            nu: (T, m) normalised innovations innovation_j / sqrt(S_jj), or None.
            present: (T, m) which entries were measured (NaN in the log: False), or None.
            nis: (T,) the filter's NIS (default: the sum of nu^2, which ignores the
                correlations in S).

        Returns:
            (T,) bool fit_ok of each row (True where its window was not judged).
        """
        t = np.asarray(t, float)
        T = t.shape[0]
        if T == 0:
            return np.ones(0, bool)
        self._data(t, signals)
        if nu is None or not self.names:
            self.rows += T
            return np.ones(T, bool)
        present = np.asarray(present, bool)
        nu = np.where(present, np.asarray(nu, float), 0.0)
        nis = (nu**2).sum(1) if nis is None else np.where(np.isfinite(nis), nis, 0.0)
        dof = present.sum(1).astype(float)
        values = np.column_stack([nis, dof, nu**2, present.astype(float)])
        if self._window is None:
            dt = np.median(np.diff(t)) if T > 1 else math.inf
            length = round(self.window_s / dt) if dt > 0 and math.isfinite(dt) else 1
            self._window = _Window(values.shape[1], max(FIT_MIN_WINDOW, length))
        sums = self._window.sums(values)
        m = len(self.names)
        ok = np.ones(T, bool)
        with np.errstate(invalid="ignore", divide="ignore"):
            k = sums[:, 1]
            judged = k >= FIT_MIN_DOF
            score = np.where(judged, sums[:, 0] / chi2_quantile(np.maximum(k, 1.0)), 0.0)
            ok &= score <= self.margin
            self.worst_nis = max(self.worst_nis, float(score.max(initial=0.0)))
            for j in range(m):
                kj = sums[:, 2 + m + j]
                sj = np.where(kj >= FIT_MIN_DOF,
                              sums[:, 2 + j] / chi2_quantile(np.maximum(kj, 1.0)), 0.0)  # fmt: skip
                ok &= sj <= self.margin
                self.worst[j] = max(self.worst[j], float(sj.max(initial=0.0)))
        bad = np.flatnonzero(~ok)
        if bad.size:
            self.misfit += bad.size
            first = float(t[bad[0]]) if self.span is None else self.span[0]
            self.span = (first, float(t[bad[-1]]))
        self.rows += T
        return ok

    def _data(self, t, signals):
        s = self._s
        get = signals.get
        wf, wr = get("omega_f"), get("omega_r")
        if wf is None or wr is None:
            return
        wf, wr = np.asarray(wf, float), np.asarray(wr, float)
        v = self.Rw * 0.5 * (wf + wr)
        zero = (np.abs(wf) <= ZERO_WHEEL_SPEED) & (np.abs(wr) <= ZERO_WHEEL_SPEED)
        idx = np.flatnonzero(zero)
        if idx.size:
            s["zero_rows"] += idx.size
            if s["zero_first"] is None:
                s["zero_first"] = self.rows + int(idx[0])
            s["zero_last"] = self.rows + int(idx[-1])
        finite = np.isfinite(v)
        s["moving"].append(np.median(v[finite]) if finite.any() else np.nan)
        if finite.any():
            if s["t0"] is None:
                i0 = int(np.argmax(finite))
                s["t0"], s["v0"] = float(t[i0]), float(v[i0])
            i1 = len(v) - 1 - int(np.argmax(finite[::-1]))
            s["t1"], s["v1"] = float(t[i1]), float(v[i1])
        if s["t_first"] is None:
            s["t_first"] = float(t[0])
        ax, ay, r = get("ax"), get("ay"), get("r")
        if ax is not None:
            # The integral of ax over the rows (rectangles from the previous row's time).
            first = t[0] if s["t_prev"] is None else s["t_prev"]
            t_prev = np.concatenate([[first], t[:-1]])
            a = np.asarray(ax, float)
            s["ax_dt"] += float(np.nansum(a * (t - t_prev)))
        s["t_prev"] = float(t[-1])
        if ay is not None and r is not None:
            vr = v * np.asarray(r, float)
            a = np.asarray(ay, float)
            use = np.isfinite(vr) & np.isfinite(a) & (v > MIN_SPEED)
            s["ay_vr"] += float((a[use] * vr[use]).sum())
            s["vr2"] += float((vr[use] ** 2).sum())
            s["n_vr"] += int(use.sum())
        tb = get("Tb")
        if tb is not None and ax is not None:
            tb = np.asarray(tb, float)
            brake = np.abs(tb) > MIN_BRAKE_TORQUE
            s["tb_brake"] += int(brake.sum())
            s["tb_neg_brake"] += int((brake & (tb < 0)).sum())
            s["ax_brake"] += float(np.nansum(np.asarray(ax, float)[brake]))

    def causes(self) -> tuple[str, ...]:
        """Likely causes found in the data so far, each with its fix (see the module)."""
        s, out = self._s, []
        Rw = self.Rw

        def near(value, expected, tolerance=RATIO_TOLERANCE):
            return (
                math.isfinite(value)
                and value * expected > 0
                and 1 / tolerance < value / expected < tolerance
            )

        def near_ax(value, expected):
            return near(value, expected, AX_RATIO_TOLERANCE)

        k_ay = s["ay_vr"] / s["vr2"] if s["n_vr"] and s["vr2"] > 0 else math.nan
        if s["n_vr"] and math.sqrt(s["vr2"] / s["n_vr"]) < MIN_LATERAL:
            k_ay = math.nan  # too little cornering to judge
        dv = (s["v1"] - s["v0"]) if s["v0"] is not None else math.nan
        k_ax = s["ax_dt"] / dv if math.isfinite(dv) and abs(dv) > MIN_SPEED_CHANGE else math.nan
        duration = (s["t1"] - s["t_first"]) if s["t1"] is not None else math.nan
        rate = (self.rows - 1) / duration if duration and duration > 0 else math.nan
        if math.isfinite(rate) and rate > MAX_SAMPLE_RATE:
            out.append(
                f"the log's {self.rows} rows span {duration:.3g} s ({rate:.3g} Hz): the times "
                "look squeezed; give t in seconds (a time in ms or us divided once too "
                "often?)."
            )
        elif near(k_ay, 1 / G) and (near_ax(k_ax, 1 / G) or not math.isfinite(k_ax)):
            out.append(
                f"ax and ay look {1 / k_ay:.1f}x too small (ay / (v r) = {k_ay:.3f}): given in "
                "g? Multiply them by 9.81 (m/s^2)."
            )
        elif near(k_ay, 1 / G):
            out.append(f"ay looks {1 / k_ay:.1f}x too small (ay / (v r) = {k_ay:.3f}): given in "
                       "g? Multiply it by 9.81 (m/s^2).")  # fmt: skip
        elif near_ax(k_ax, 1 / G) and not math.isfinite(k_ay):
            out.append(f"ax looks {1 / k_ax:.1f}x too small against the wheel speeds: given in "
                       "g? Multiply it by 9.81 (m/s^2).")  # fmt: skip
        elif near(k_ay, 1 / Rw):
            out.append(
                f"the wheel speeds look {k_ay:.2f}x too small against ay / r (factor "
                f"1/Rw = {1 / Rw:.2f}): given in m/s? Divide omega_f, omega_r by the wheel "
                f"radius Rw = {Rw} m (rad/s)."
            )
        elif near(k_ay, -1.0):
            out.append("ay and r have opposite signs where v r says they should agree: negate "
                       "ay or r (left is positive).")  # fmt: skip
        elif near_ax(k_ax, -1.0):
            out.append("ax has the opposite sign of the change of the wheel speeds: negate ax "
                       "(forward is positive).")  # fmt: skip
        moving = np.asarray(s["moving"], float)
        moves = bool(np.isfinite(moving).any()) and float(np.nanmedian(moving)) > MOVING_SPEED
        if s["zero_rows"] and moves:
            out.append(
                f"omega_f and omega_r are 0 in {s['zero_rows']} row(s) (rows {s['zero_first']}"
                f" to {s['zero_last']}) while the car moves: a sensor not live yet? Drop those "
                "rows (or leave the cells empty)."
            )
        if s["tb_brake"] and s["tb_neg_brake"] > 0.5 * s["tb_brake"] and s["ax_brake"] < 0:
            out.append(
                f"Tb is negative in {s['tb_neg_brake']} of the {s['tb_brake']} braking rows "
                "while the car decelerates: brake torque given with the opposite sign? Negate "
                "Tb (braking is positive)."
            )
        return tuple(out)

    def report(self, label: str = "the design model") -> FitReport:
        """The verdict on everything seen: `FitReport` with a one-line warning.

        Args:
            label: how the message names the model (e.g. "the nd design model").
        """
        causes = self.causes()
        order = np.argsort(-self.worst)
        worst = tuple((self.names[j], float(self.worst[j])) for j in order
                      if self.worst[j] > self.margin)  # fmt: skip
        ok = self.misfit == 0 and not causes
        if ok:
            return FitReport(True, self.rows, 0, None, (), self.worst_nis, (), "")
        parts = []
        if self.misfit:
            a, b = self.span
            signals = ", ".join(f"{n} ({math.sqrt(sc):.0f}x)" for n, sc in worst) or "jointly"
            parts.append(
                f"the log does not fit {label} from t = {a:.6g} s to {b:.6g} s "
                f"({self.misfit} of {self.rows} rows, fit_ok = 0): the innovations exceed their "
                f"chi-square bound, worst {signals} (RMS over the bound)"
            )
        else:
            parts.append(f"the log's data do not look like {label} expects")
        message = "; ".join(parts) + "; likely: " + " ".join(causes) if causes else parts[0]
        if not causes:
            # On a correct log this is the filter itself losing track (as the default nd did
            # on friction-step/ramp runs with the thesis' suspension prior: state errors
            # ~100 sigma where the r innovations were 15x over the bound).
            message += ("; no likely cause found in the data: check units, signs and the "
                        "vehicle parameters; if the log is right, the filter lost track of the "
                        "state in that span (e.g. it started in a wrong mode) and its estimates "
                        "there are not to be trusted.")  # fmt: skip
        return FitReport(False, self.rows, self.misfit, self.span, worst, self.worst_nis,
                         causes, message)  # fmt: skip


__all__ = [
    "FIT_MARGIN",
    "FIT_MARGINS",
    "FIT_MIN_DOF",
    "FIT_MIN_WINDOW",
    "FIT_WINDOW_S",
    "FitMonitor",
    "FitReport",
    "chi2_quantile",
    "default_fit_margin",
    "divergence_reason",
]
