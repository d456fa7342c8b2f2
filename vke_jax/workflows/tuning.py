"""Gradient-based tuning through the whole filter (optax), batched over noise seeds.

The user says which leaves are trainable with `Trainable(name, where, transform)`: `where`
picks the leaf out of the parameters (as in `eqx.tree_at`), `transform` maps an
unconstrained array to the leaf's value (positivity by `exp`/`softplus`, a covariance by its
log-diagonal or a Cholesky factor). `fit` runs an optax optimiser on the unconstrained
values, records a history (loss, gradient norm, values per step), rejects a step whose loss
or gradient is not finite (and stops, keeping the last good parameters), and can stop early.

Losses are pure functions of (parameters, batch) built by `make_loss`:
- "rmse": supervised, against the simulator's truth. The loss is the mean over the chosen
  quantities of (RMSE_q / scale_q)^2, where scale_q is the error a user would call "one
  unit" (`DEFAULT_SCALES`: 0.1 m/s for vx and vy, 0.01 rad/s for r, 100 N for a force), so
  quantities of different units weigh alike and the loss is dimensionless.
- "nll": the negative log-likelihood of the innovations per sample over the window (needs
  no truth: works on logged data; the window leaves out the start, where the P0 = 1e6 prior
  dominates the likelihood). `dof=` makes it a Student-t likelihood (robust to the few
  samples no model explains), `wheel_speed_smoothing=` runs the ND filter on averaged wheel
  speeds (against the bias that input noise gives the likelihood); `ROBUST_ND_NLL` is the
  setting that recovers the Burckhardt shape.
- "nees": a consistency loss, (mean normalised error squared / k - 1)^2 over the k reported
  quantities with their filter standard deviations (the diagonal NEES), which pushes the
  filter's covariance to match its actual errors.

Gradients flow through the `lax.scan` of the filter, whose step is `jax.checkpoint`ed
(`FilterOptions(checkpoint=True)`, the default), so the reverse pass stores one carry per
sample instead of every intermediate.
"""

import concurrent.futures
import inspect
from collections.abc import Callable, Sequence
from typing import Literal

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from .._constants import ESTIMATE_NAMES
from .._types import Array, Float
from ..estimators import run_ls, run_nd, truth_of
from ..evaluation.metrics import window_mask
from ..filters.ekf import FilterOptions
from ..vehicle.plant import Trajectory
from ..vehicle.sensors import check_smoothing_width, smooth_wheel_speeds

Transform = Literal["exp", "softplus", "identity", "diag_exp", "cholesky"]
DEFAULT_SCALES = {"vx": 0.1, "vy": 0.1, "r": 0.01, "Fxf": 100.0, "Fyf": 100.0, "Fxr": 100.0,
                  "Fyr": 100.0}  # fmt: skip


def _forward(transform: str, theta):
    if transform == "exp":
        return jnp.exp(theta)
    if transform == "softplus":
        return jax.nn.softplus(theta)
    if transform == "identity":
        return theta
    if transform == "diag_exp":
        return jnp.diag(jnp.exp(theta))
    if transform == "cholesky":
        n = int(round((np.sqrt(8 * theta.shape[0] + 1) - 1) / 2))
        rows, cols = np.tril_indices(n)
        L = jnp.zeros((n, n), theta.dtype).at[rows, cols].set(theta)
        L = L.at[np.arange(n), np.arange(n)].set(jnp.exp(jnp.diagonal(L)))
        return L @ L.T
    raise ValueError(
        f"unknown transform {transform!r}; use exp, softplus, identity, diag_exp or cholesky."
    )


def _inverse(transform: str, value):
    value = jnp.asarray(value, float)
    if transform == "exp":
        return jnp.log(value)
    if transform == "softplus":
        return value + jnp.log(-jnp.expm1(-value))
    if transform == "identity":
        return value
    if transform == "diag_exp":
        return jnp.log(jnp.diagonal(value))
    if transform == "cholesky":
        L = jnp.linalg.cholesky(value)
        L = L.at[np.arange(L.shape[0]), np.arange(L.shape[0])].set(jnp.log(jnp.diagonal(L)))
        return L[np.tril_indices(L.shape[0])]
    return _forward(transform, value)  # raises the unknown-transform error


class Trainable(eqx.Module):
    """One trainable leaf: a name for reports, where it sits, how it is constrained.

    Attributes:
        name: label in the history and reports (e.g. "c2", "Q_diag").
        where: function from the parameters to the leaf, as for `eqx.tree_at`.
        transform: "exp" or "softplus" (positive scalar/array), "identity", "diag_exp"
            (a diagonal covariance from its log-diagonal) or "cholesky" (a full covariance
            from a Cholesky factor with log-diagonal).
        index: train only this entry of the leaf array (e.g. (7, 7) for the lambda noise
            in the ND model's Q); None trains the whole leaf.

    Example:
        >>> Trainable("c2", lambda m: m.tire.c2, "exp")  # doctest: +SKIP
    """

    name: str = eqx.field(static=True)
    where: Callable = eqx.field(static=True)
    transform: str = eqx.field(static=True, default="exp")
    index: tuple[int, ...] | None = eqx.field(static=True, default=None)

    def get(self, params):
        """The constrained value this trainable controls."""
        value = self.where(params)
        return value if self.index is None else jnp.asarray(value)[self.index]

    def set(self, params, value):
        """`params` with this trainable's value replaced by `value`."""
        if self.index is not None:
            value = jnp.asarray(self.where(params)).at[self.index].set(value)
        return eqx.tree_at(self.where, params, value)


def initial_unconstrained(params, trainables: Sequence[Trainable]) -> dict[str, Array]:
    """The unconstrained starting values of the trainable leaves of `params`.

    Raises:
        ValueError: a trainable leaf does not exist in `params`, or its value is outside the
            transform's range (e.g. a non-positive value under "exp").
    """
    theta = {}
    for t in trainables:
        try:
            value = t.get(params)
        except (AttributeError, IndexError, KeyError, TypeError) as err:
            raise ValueError(
                f"trainable {t.name!r} does not exist in the parameters: {err}."
            ) from None
        value = jnp.asarray(value, float)
        u = _inverse(t.transform, value)
        if not bool(jnp.all(jnp.isfinite(u))):
            raise ValueError(
                f"trainable {t.name!r} has a starting value {np.asarray(value).tolist()} "
                f"outside the range of its transform {t.transform!r}."
            )
        theta[t.name] = u
    return theta


def apply_unconstrained(params, trainables: Sequence[Trainable], theta: dict[str, Array]):
    """`params` with each trainable leaf replaced by transform(theta[name])."""
    for t in trainables:
        params = t.set(params, _forward(t.transform, theta[t.name]))
    return params


def float_leaves_as_arrays(tree):
    """`tree` with its Python-float leaves as float64 arrays.

    `eqx.tree_at(..., 0.8)` leaves a Python float, which traces as a weak type: two models
    that differ only in that would compile separate programs.
    """
    return jax.tree.map(lambda a: jnp.asarray(a, float) if isinstance(a, float) else a, tree)


def value_and_grad_of(f: Callable, gradient: str = "reverse") -> Callable:
    """theta -> (f(theta), df/dtheta) for a scalar f of a pytree theta.

    Args:
        f: theta -> scalar.
        gradient: "reverse" (`jax.value_and_grad`) or "forward" (`jax.jacfwd`, one
            tangent per scalar of theta; the gradient has theta's structure either way).
    """
    if gradient == "reverse":
        return jax.value_and_grad(f)

    def forward(theta):
        flat, unravel = jax.flatten_util.ravel_pytree(theta)

        def of_flat(v):
            value = f(unravel(v))
            return value, value

        grad, value = jax.jacfwd(of_flat, has_aux=True)(flat)
        return value, unravel(grad)

    return forward


@eqx.filter_jit
def _value_and_grad(theta, params, batch, loss, trainables, gradient):
    # Module level, with `loss`, `trainables` and `gradient` static: fits with the same
    # ones (another start, other frozen leaves) reuse one traced, compiled program.
    def of_theta(th):
        return loss(apply_unconstrained(params, trainables, th), batch)

    return value_and_grad_of(of_theta, gradient)(theta)


class TuningBatch(eqx.Module):
    """Data to tune on: one true trajectory and S noisy sensor records with offsets.

    Attributes:
        traj: the true trajectory (its truth is used only by supervised losses).
        z: (S, T, 5) sensor records.
        e: (S,) initial offsets of the filters.
    """

    traj: Trajectory
    z: Float[Array, "S T 5"]
    e: Float[Array, " S"]


def make_loss(
    kind: str,
    filter_kind: str,
    *,
    quantities: Sequence[str] = ESTIMATE_NAMES,
    scales: dict[str, float] | None = None,
    window: tuple[float, float] = (0.5, 3.0),
    options: FilterOptions | None = None,
    dof: float | None = None,
    wheel_speed_smoothing: int = 1,
) -> Callable:
    """A loss `loss(model, batch) -> scalar` that runs the filter over every seed.

    Args:
        kind: "rmse", "nll" or "nees" (see the module docstring).
        filter_kind: "ls" (`run_ls`) or "nd" (`run_nd`, robust default start).
        quantities: which of [vx, vy, r, Fxf, Fyf, Fxr, Fyr] the rmse/nees losses use.
        scales: RMSE scale per quantity (defaults `DEFAULT_SCALES`), in its SI unit.
        window: time window [s] of the losses.
        options: filter options (ND default: its robust start).
        dof: "nll" only: None for the Gaussian likelihood of the innovations, or the
            degrees of freedom nu > 0 of a Student-t likelihood with scale matrix S (robust:
            a few samples the model cannot explain, e.g. just after a friction jump, pull
            the optimum much less).
        wheel_speed_smoothing: ND only: an odd width > 1 runs the filter on wheel speeds
            averaged over that many samples (`sensors.smooth_wheel_speeds`) with the
            model's wheel-speed noise divided by the width. Against the input-noise bias of
            the likelihood when tuning the tire curve; the tuned parameters are for raw
            data (the division happens inside the loss only).
    """
    if kind not in ("rmse", "nll", "nees"):
        raise ValueError(f"loss must be 'rmse', 'nll' or 'nees', got {kind!r}.")
    if filter_kind not in ("ls", "nd"):
        raise ValueError(f"filter must be 'ls' or 'nd', got {filter_kind!r}.")
    if dof is not None and (kind != "nll" or not np.isfinite(dof) or dof <= 0):
        raise ValueError(f"dof is for the 'nll' loss and must be finite and > 0, got {dof!r}.")
    if wheel_speed_smoothing != 1:
        if filter_kind != "nd":
            raise ValueError(
                "wheel_speed_smoothing is for the ND filter (its wheel speeds are "
                f"inputs); the {filter_kind.upper()} filter measures them."
            )
        check_smoothing_width(wheel_speed_smoothing)
    unknown = [q for q in quantities if q not in ESTIMATE_NAMES]
    if unknown:
        raise ValueError(f"unknown quantities {unknown}; choose from {list(ESTIMATE_NAMES)}.")
    scales = {**DEFAULT_SCALES, **(scales or {})}
    idx = jnp.array([ESTIMATE_NAMES.index(q) for q in quantities])
    scale = jnp.array([scales[q] for q in quantities])
    runner = run_ls if filter_kind == "ls" else run_nd

    def one(model, traj, z, e):
        if wheel_speed_smoothing != 1:
            z = smooth_wheel_speeds(z, wheel_speed_smoothing)
            if model.wheel_speed_noise is not None:
                model = eqx.tree_at(
                    lambda m: m.wheel_speed_noise,
                    model,
                    model.wheel_speed_noise / wheel_speed_smoothing,
                )
        run = runner(traj, z, e, model=model, options=options)
        mask = window_mask(traj.ts, window).astype(float)
        if kind == "nll":
            # Over the window: the first samples are dominated by the P0 = 1e6 prior.
            nll = -run.result.loglik if dof is None else student_t_nll(run.result, dof)
            return jnp.sum(mask * nll) / jnp.sum(mask)
        err = (run.estimate - truth_of(traj))[:, idx]
        if kind == "rmse":
            return jnp.sum(mask[:, None] * err**2, axis=0) / jnp.sum(mask)
        nees = jnp.sum((err / run.std[:, idx]) ** 2, axis=-1)
        return jnp.sum(mask * nees) / jnp.sum(mask)

    def loss(model, batch: TuningBatch):
        per_seed = jax.vmap(one, in_axes=(None, None, 0, 0))(model, batch.traj, batch.z, batch.e)
        if kind == "nll":
            return jnp.mean(per_seed)
        if kind == "rmse":
            mse = jnp.mean(per_seed, axis=0)  # (k,) mean square error over seeds
            return jnp.mean(mse / scale**2)
        return (jnp.mean(per_seed) / len(quantities) - 1.0) ** 2

    return loss


# The NLL settings that recover the Burckhardt shape with the ND filter (measured on the
# thesis manoeuvre, 250 Hz, 4 seeds, true c1: the Gaussian NLL on raw wheel speeds is lowest
# near c2 = 38, this one near c2 = 26-28). The averaging width is in seconds: 36 ms is
# 9 samples at 250 Hz, 37 at 1 kHz.
ROBUST_ND_NLL = {"dof": 5.0, "wheel_speed_smoothing_s": 0.036}


def scale_tire_to_unit_c1(model):
    """The ND design model with its tire curve scaled to c1 = 1 (`with_unit_c1`).

    The start of a Burckhardt fit: c1 and lambda trade off, so the scale is fixed at c1 = 1
    and the filter's lambda carries the friction level.
    """
    return eqx.tree_at(lambda m: m.tire, model, model.tire.with_unit_c1())


def smoothing_width(seconds: float, rate: float) -> int:
    """The odd number of samples closest to `seconds` at `rate` [Hz] (1 for seconds <= 0)."""
    if not (np.isfinite(seconds) and np.isfinite(rate) and rate > 0):
        raise ValueError(f"need a finite time and a positive rate, got {seconds!r}, {rate!r}.")
    return 2 * int(round(max(seconds, 0.0) * rate / 2.0)) + 1


def student_t_nll(result, dof: float) -> Float[Array, " T"]:
    """Per-sample negative log-likelihood of the innovations under a Student-t.

    The innovation y_k (m_k measured entries) is taken as multivariate t with `dof` degrees
    of freedom and scale matrix S_k (the filter's innovation covariance): the Gaussian's
    log det S_k stays, its quadratic NIS/2 becomes (nu + m)/2 log(1 + NIS/nu), which grows
    only logarithmically for outliers. Tends to the Gaussian NLL as nu -> inf.

    Args:
        result: a `FilterResult` (uses loglik, nis, num_measured).
        dof: degrees of freedom nu > 0.

    Returns:
        (T,) NLL per sample [nats]; 0 where nothing was measured.
    """
    m = result.num_measured.astype(result.nis.dtype)
    logdet = -2.0 * result.loglik - result.nis - m * jnp.log(2.0 * jnp.pi)
    norm = (jax.scipy.special.gammaln((dof + m) / 2) - jax.scipy.special.gammaln(dof / 2)
            - 0.5 * m * jnp.log(dof * jnp.pi))  # fmt: skip
    return 0.5 * logdet + 0.5 * (dof + m) * jnp.log1p(result.nis / dof) - norm


class FitResult(eqx.Module):
    """Outcome of `fit`.

    Attributes:
        params: the parameters after the last accepted step (the last good ones).
        history: {"loss": (K,), "grad_norm": (K,), name: (K, ...) constrained values} for the
            K accepted steps (value before each step; the final loss is `final_loss`).
        final_loss: loss at `params`.
        steps: accepted steps. message: why the run stopped.
        ok: False when it stopped on a non-finite loss or gradient.
    """

    params: object
    history: dict
    final_loss: float
    steps: int
    message: str
    ok: bool


def _check_fit_arguments(trainables, batch, learning_rate, steps, frozen, gradient) -> None:
    if not learning_rate > 0:
        raise ValueError(f"the learning rate must be > 0, got {learning_rate}.")
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}.")
    if not trainables:
        raise ValueError("give at least one trainable leaf.")
    names = [t.name for t in trainables]
    if len(set(names)) != len(names):
        raise ValueError(f"trainable names must be unique, got {names}.")
    z = getattr(batch, "z", None)
    if z is not None and np.shape(z)[0] == 0:
        raise ValueError("the training set is empty: give at least one seed.")
    unknown = [n for n in frozen if n not in names]
    if unknown:
        raise ValueError(f"frozen names {unknown} are not trainables; these are: {names}.")
    if set(frozen) == set(names):
        raise ValueError("every trainable is frozen: nothing to tune.")
    if gradient not in ("reverse", "forward"):
        raise ValueError(f"gradient must be 'reverse' or 'forward', got {gradient!r}.")


def fit(
    params,
    trainables: Sequence[Trainable],
    loss: Callable,
    batch,
    *,
    optimizer: optax.GradientTransformation | None = None,
    learning_rate: float = 0.05,
    steps: int = 100,
    patience: int | None = None,
    min_delta: float = 0.0,
    frozen: Sequence[str] = (),
    gradient: str = "reverse",
    progress: bool = True,
) -> FitResult:
    """Minimise `loss(params, batch)` over the trainable leaves by gradient descent.

    Args:
        params: any pytree of parameters (e.g. a design model).
        trainables: which leaves to tune and how they are constrained.
        loss: a pure function (params, batch) -> scalar (see `make_loss`).
        batch: the training data (e.g. a `TuningBatch`).
        optimizer: an optax transformation; default `optax.adam(learning_rate)`.
        learning_rate: used by the default optimiser, > 0.
        steps: maximum number of steps, >= 1.
        patience: stop when the loss has not improved by `min_delta` for this many steps.
        frozen: names of trainables held at their start (their updates are zeroed): e.g.
            fits of different leaves with one trainables list share one compiled program.
        gradient: "reverse" (one backward pass through the checkpointed scan, for many
            trainable scalars) or "forward" (one forward-mode pass per trainable scalar,
            frozen ones included). For a few scalars, e.g. c2, c3 and q_lambda of the ND
            filter, the program compiles ~3x faster and a step costs about the same (2
            seeds, 200 Hz: 19 s to the first result instead of 54 s, 0.47 s against 0.50 s
            a step) or a little more (c2, c3 at 64 seeds, 1 kHz: 17.6 s against 15.2 s).
        progress: show a tqdm progress bar with the current loss.

    Returns:
        A `FitResult`.

    Example:
        >>> result = fit(model, [Trainable("Q", lambda m: m.Q, "diag_exp")],
        ...              make_loss("rmse", "ls"), batch, steps=50)  # doctest: +SKIP
    """
    _check_fit_arguments(trainables, batch, learning_rate, steps, frozen, gradient)
    names = [t.name for t in trainables]
    optimizer = optax.adam(learning_rate) if optimizer is None else optimizer
    if frozen:
        labels = {n: "frozen" if n in frozen else "tuned" for n in names}
        optimizer = optax.multi_transform(
            {"tuned": optimizer, "frozen": optax.set_to_zero()}, labels
        )
    trainables = tuple(trainables)
    params = float_leaves_as_arrays(params)
    theta = initial_unconstrained(params, trainables)

    def value_and_grad(theta, params, batch):
        return _value_and_grad(theta, params, batch, loss, trainables, gradient)

    # optax mixes int32 step counts with floats; allow that even when the caller runs JAX
    # with strict dtype promotion.
    @eqx.filter_jit
    def apply_update(theta, opt_state, grads):
        with jax.numpy_dtype_promotion("standard"):
            updates, opt_state = optimizer.update(grads, opt_state, theta)
            return optax.apply_updates(theta, updates), opt_state

    with jax.numpy_dtype_promotion("standard"):
        opt_state = optimizer.init(theta)
    history = {"loss": [], "grad_norm": [], **{n: [] for n in names}}
    best, since_best, message, ok = np.inf, 0, f"finished {steps} steps", True
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, desc="tuning", leave=False)
    accepted = 0
    last_good, last_good_loss = theta, float("nan")
    for step in range(steps):
        value, grads = value_and_grad(theta, params, batch)
        value = float(value)
        gnorm = float(optax.tree.norm(grads))
        if not (np.isfinite(value) and np.isfinite(gnorm)):
            message = (
                f"stopped at step {step}: the loss or its gradient is not finite "
                f"(loss {value}, |grad| {gnorm}); kept the last good parameters"
            )
            ok, theta = False, last_good  # fmt: skip
            break
        current = apply_unconstrained(params, trainables, theta)
        history["loss"].append(value)
        history["grad_norm"].append(gnorm)
        for t in trainables:
            history[t.name].append(np.asarray(t.get(current)))
        last_good, last_good_loss = theta, value
        theta, opt_state = apply_update(theta, opt_state, grads)
        accepted += 1
        if bar is not None:
            bar.set_postfix(loss=f"{value:.4g}")
            bar.update(1)
        if value < best - min_delta:
            best, since_best = value, 0
        else:
            since_best += 1
            if patience is not None and since_best >= patience:
                message = f"stopped early at step {step + 1}: no improvement for {patience} steps"
                break
    if bar is not None:
        bar.close()
    final_loss = last_good_loss
    if ok:
        # The compiled value_and_grad, not a fresh compile of the loss alone (which costs as
        # much as several steps for the ND filter).
        final_loss = float(value_and_grad(theta, params, batch)[0])
        if not np.isfinite(final_loss):
            ok, message = (
                False,
                "the last step gave a non-finite loss; kept the previous parameters",
            )
            theta, final_loss = last_good, last_good_loss
    final = apply_unconstrained(params, trainables, theta)
    hist = {k: np.asarray(v) for k, v in history.items()}
    return FitResult(final, hist, final_loss, accepted, message, ok)


def fit_in_background(
    params,
    trainables: Sequence[Trainable],
    loss: Callable,
    batch,
    **kwargs,
) -> concurrent.futures.Future:
    """Start `fit` in a worker thread and return at once; `.result()` gives its `FitResult`.

    JAX traces in Python but compiles and runs with the GIL released, so on a multi-core
    machine a fit that is still compiling (tens of seconds for an ND gradient, mostly
    on one core) overlaps with whatever runs meanwhile, e.g. another fit. The
    arguments are those of `fit` and are checked here, before the thread starts; the
    progress bar is off unless asked for.

    Returns:
        A `concurrent.futures.Future` of the `FitResult` (`.result()` re-raises an error of
        the fit).

    Example:
        >>> job = fit_in_background(nd_model, nd_trainables, nll, batch, steps=16)  # doctest: +SKIP
        >>> ls_result = fit(ls_model, ls_trainables, rmse, batch)  # doctest: +SKIP
        >>> nd_result = job.result()  # doctest: +SKIP
    """
    kwargs.setdefault("progress", False)
    # Binding also rejects an unknown keyword here rather than in the thread.
    bound = inspect.signature(fit).bind(params, trainables, loss, batch, **kwargs)
    bound.apply_defaults()
    a = bound.arguments
    _check_fit_arguments(
        a["trainables"], a["batch"], a["learning_rate"], a["steps"], a["frozen"], a["gradient"]
    )
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="vke-fit")
    job = pool.submit(fit, params, trainables, loss, batch, **kwargs)
    pool.shutdown(wait=False)
    return job


TUNE_TARGETS = ("q", "r", "burckhardt", "lambda-noise")


def preset_trainables(filter_kind: str, targets: Sequence[str]) -> list[Trainable]:
    """The trainables behind `vke tune --tune ...` for the LS or ND design model.

    - "q": the diagonal of Q (log-parametrised); "r": the diagonal of R.
    - "burckhardt" (ND only): c2 and c3 of the filter's tire model. c1 is frozen: c1 and
      the estimated lambda only appear as their product (which sets the friction peak), so
      the identifiable quantities are the shape, c2 and c3/c1, which the report gives.
      `vke tune` first rescales the start to c1 = 1 (`BurckhardtParams.with_unit_c1`):
      the filter's lambda prior, bounds and random walk are set for lambda ~ 1 on the
      nominal road, and the true shape with c1 = 0.8 gives a 66% larger vx error than
      with c1 = 1 (the trade-off is exact in the force model, not in the filter). Tune it
      with the robust NLL (`ROBUST_ND_NLL`): the plain Gaussian NLL of this filter is
      lowest at a stiffer, flatter curve (c2 ~ 38), pulled by the wheel-speed noise in
      the inputs and by the samples right after the friction drop.
    - "lambda-noise" (ND only): the random-walk intensity Q[7, 7] of lambda.
    """
    out = []
    for target in targets:
        if target not in TUNE_TARGETS:
            raise ValueError(f"unknown tuning target {target!r}; choose from {TUNE_TARGETS}.")
        if target in ("burckhardt", "lambda-noise") and filter_kind != "nd":
            raise ValueError(f"--tune {target} needs the ND filter (--filter nd).")
        if target == "q":
            out.append(Trainable("Q", lambda m: m.Q, "diag_exp"))
        elif target == "r":
            out.append(Trainable("R", lambda m: m.R, "diag_exp"))
        elif target == "burckhardt":
            out.append(Trainable("c2", lambda m: m.tire.c2, "exp"))
            out.append(Trainable("c3", lambda m: m.tire.c3, "exp"))
        else:
            out.append(Trainable("q_lambda", lambda m: m.Q, "exp", index=(7, 7)))
    return out
