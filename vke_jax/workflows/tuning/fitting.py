"""The optimiser loop: `fit` (optax, with history, rejection of non-finite steps, early
stopping, frozen leaves) and `fit_in_background`."""

import concurrent.futures
import inspect
from collections.abc import Callable, Mapping, Sequence

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from ...exported_programs import persistent_program
from .transforms import (
    Trainable,
    apply_unconstrained,
    float_leaves_as_arrays,
    initial_unconstrained,
)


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


def _loss_value_and_grad(theta, params, batch, loss, trainables, gradient):
    def of_theta(th):
        return loss(apply_unconstrained(params, trainables, th), batch)

    return value_and_grad_of(of_theta, gradient)(theta)


# Module level, with `loss`, `trainables` and `gradient` as arguments: fits with the same
# ones (another start, other frozen leaves) reuse one traced, compiled program, and with a
# `make_loss` loss and preset trainables (`AttributePath`s) a later process its traced
# program (`persistent_program`; a lambda or a closure of the user's is jitted as usual).
_value_and_grad = persistent_program(_loss_value_and_grad)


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


def _held_masks(held, theta) -> dict[str, np.ndarray]:
    masks = {}
    for name, mask in (held or {}).items():
        if name not in theta:
            raise ValueError(f"held entries of {name!r}, which is not a trainable; these are: "
                             f"{list(theta)}.")  # fmt: skip
        mask = np.asarray(mask, bool)
        if mask.shape != np.shape(theta[name]):
            raise ValueError(f"the held mask of {name!r} has shape {mask.shape}, its "
                             f"unconstrained value {np.shape(theta[name])}.")  # fmt: skip
        masks[name] = mask
    return masks


def _hold(masks: Mapping[str, np.ndarray]) -> optax.GradientTransformation:
    # Zeroes the held entries of the gradients or updates it is given.
    def zero_held(updates, params=None):
        del params
        return {k: jnp.where(masks[k], 0.0, u) if k in masks else u for k, u in updates.items()}

    return optax.stateless(zero_held)


def _optimizer(optimizer, learning_rate, frozen, names, masks) -> optax.GradientTransformation:
    # Frozen trainables get zero updates: the gradient program stays the one of all leaves.
    optimizer = optax.adam(learning_rate) if optimizer is None else optimizer
    if masks:
        # Before the optimiser, so that held entries stay out of its statistics (moments,
        # global norms); after it too, so that a caller's optimiser whose update does not
        # vanish with the gradient (weight decay) leaves them exactly where they started.
        optimizer = optax.chain(_hold(masks), optimizer, _hold(masks))
    if not frozen:
        return optimizer
    labels = {n: "frozen" if n in frozen else "tuned" for n in names}
    return optax.multi_transform({"tuned": optimizer, "frozen": optax.set_to_zero()}, labels)


def _progress_bar(steps: int):
    from tqdm.auto import tqdm

    return tqdm(total=steps, desc="tuning", leave=False)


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
    held: Mapping[str, np.ndarray] | None = None,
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
        held: {trainable name: bool mask of its unconstrained value's shape}: the entries
            where the mask is True stay at their start while the others are tuned (e.g. the
            torques' entries of a "diag_exp" Q: `held_entries`).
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
    trainables = tuple(trainables)
    params = float_leaves_as_arrays(params)
    theta = initial_unconstrained(params, trainables)
    optimizer = _optimizer(optimizer, learning_rate, frozen, names, _held_masks(held, theta))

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
    bar = _progress_bar(steps) if progress else None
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
