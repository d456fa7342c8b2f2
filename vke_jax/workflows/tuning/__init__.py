"""Gradient-based tuning through the whole filter (optax), batched over noise seeds.

The user says which leaves are trainable with `Trainable(name, where, transform)`: `where`
picks the leaf out of the parameters (as in `eqx.tree_at`; the presets use an
`AttributePath`, which fits and processes can share programs by), `transform` maps an
unconstrained array to the leaf's value (positivity by `exp`/`softplus`, a covariance by its
log-diagonal or a Cholesky factor). `fit` runs an optax optimiser on the unconstrained
values, records a history (loss, gradient norm, values per step), rejects a step whose loss
or gradient is not finite (and stops, keeping the last good parameters), and can stop early.

Losses are pure functions of (parameters, batch) built by `make_loss(kind, estimator)` (a
`Loss` Module, so that its settings key the kept gradient program):
the parameters are the estimator's design model, the loss runs
`estimator.replace(model=model).run_record(...)` on every record of the batch.
- "rmse": supervised, against the simulator's truth. The loss is the mean over the chosen
  quantities of (RMSE_q / scale_q)^2, where scale_q is the error a user would call "one
  unit" (`DEFAULT_SCALES`: 0.1 m/s for vx and vy, 0.01 rad/s for r, 100 N for a force), so
  quantities of different units weigh alike and the loss is dimensionless.
- "nll": the negative log-likelihood of the innovations per sample over the window (needs
  no truth: works on logged data; the window leaves out the start, where the P0 = 1e6 prior
  dominates the likelihood). `dof=` makes it a Student-t likelihood (robust to the few
  samples no model explains), `wheel_speed_smoothing=` runs a filter whose wheel speeds
  are inputs (ND) on averaged wheel speeds (against the bias that input noise gives the
  likelihood); `ROBUST_ND_NLL` is the setting that recovers the Burckhardt shape.
- "nees": a consistency loss, (mean normalised error squared / k - 1)^2 over the k reported
  quantities with their filter standard deviations (the diagonal NEES), which pushes the
  filter's covariance to match its actual errors.
- "anees": the consistency of the whole state, log(ANEES / n)^2 with the ANEES over the n
  states that have a truth (`nees_states`, with their full covariance: what `vke
  montecarlo` reports), over the window and the seeds. The log weighs a filter twice too
  confident like one twice too cautious, so that on several manoeuvres at once (stacked
  batches, `stack_batches`; the loss is the mean over them) those on either side of
  consistency pull alike.
- "consistency": the ANEES and the ANIS (the innovations' NEES over the m measured
  signals) together, each log-ratio in units of its target's tolerance:
  (log(ANEES / n) / log 2)^2 + (log(ANIS / m) / 0.013)^2, the ANEES within a factor 2, the
  ANIS near enough that >= 90% of 1,000 runs' samples are inside its 95% band
  (`ANEES_LOG_TOLERANCE`, `ANIS_LOG_TOLERANCE`).
  The state NEES alone does not see the innovations, which a walk set for a manoeuvre's
  jumps makes too wide wherever nothing jumps.

Gradients flow through the `lax.scan` of the filter, whose step is `jax.checkpoint`ed
(`FilterOptions(checkpoint=True)`, the default), so the reverse pass stores one carry per
sample instead of every intermediate.

Modules: `transforms` (Trainable and the transforms), `losses` (make_loss, student_t_nll,
ROBUST_ND_NLL), `fitting` (fit, fit_in_background, FitResult), `batches` (TuningBatch,
stack_batches, tuning_batches, held_out_runs, held_out_rmse, format_rmse_table), `presets`
(the targets, starting models and NLL settings of `vke tune`, by the model's capabilities)
and `session` (`run_tuning`, the whole `vke tune` workflow, and its report). Every public
name is re-exported here.
"""

from .batches import (
    TuningBatch,
    format_rmse_table,
    held_out_rmse,
    held_out_runs,
    stack_batches,
    tuning_batches,
)
from .fitting import FitResult, fit, fit_in_background, value_and_grad_of
from .losses import (
    ANEES_LOG_TOLERANCE,
    ANIS_LOG_TOLERANCE,
    DEFAULT_SCALES,
    LOSS_KINDS,
    ROBUST_ND_NLL,
    Loss,
    make_loss,
    smoothing_width,
    student_t_nll,
    tunable_estimator,
    wheel_speed_smoothing_problem,
)
from .presets import (
    INIT_KEYS,
    TUNE_TARGETS,
    entry_keys,
    has_tire,
    held_entries,
    initial_model,
    lambda_index,
    nll_settings,
    preset_trainables,
    scale_tire_to_unit_c1,
)
from .session import TuningOutcome, run_tuning, tire_coefficients, tuning_report
from .transforms import (
    AttributePath,
    Trainable,
    Transform,
    apply_unconstrained,
    float_leaves_as_arrays,
    initial_unconstrained,
)

__all__ = [
    "ANEES_LOG_TOLERANCE",
    "ANIS_LOG_TOLERANCE",
    "DEFAULT_SCALES",
    "INIT_KEYS",
    "LOSS_KINDS",
    "ROBUST_ND_NLL",
    "TUNE_TARGETS",
    "AttributePath",
    "FitResult",
    "Loss",
    "Trainable",
    "Transform",
    "TuningBatch",
    "TuningOutcome",
    "apply_unconstrained",
    "fit",
    "fit_in_background",
    "float_leaves_as_arrays",
    "format_rmse_table",
    "has_tire",
    "held_out_rmse",
    "held_out_runs",
    "entry_keys",
    "held_entries",
    "initial_model",
    "initial_unconstrained",
    "lambda_index",
    "make_loss",
    "nll_settings",
    "preset_trainables",
    "run_tuning",
    "scale_tire_to_unit_c1",
    "smoothing_width",
    "stack_batches",
    "student_t_nll",
    "tire_coefficients",
    "tunable_estimator",
    "tuning_batches",
    "tuning_report",
    "value_and_grad_of",
    "wheel_speed_smoothing_problem",
]
