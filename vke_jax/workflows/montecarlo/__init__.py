"""Monte-Carlo batches: simulate, sample sensors, run the estimators, reduce to metrics.

`monte_carlo` takes a batch described as data (offsets e, noise seeds, a manoeuvre whose
numeric leaves may carry a batch axis, vehicle/tire/initial-speed dispersions drawn from a
key) and the estimators to run (objects or registry names), and runs it as one compiled
program per chunk shape:

- the program simulates the plant (once per chunk and device when nothing about the plant
  varies between runs, per run otherwise), samples the sensors with `jax.random.key(seed)`,
  runs the estimators and reduces every run to a few numbers (RMSE per quantity over a
  window, time-averaged NEES and NIS, convergence and lambda-recovery times, a divergence
  flag) plus per-sample means over the chunk's good runs (for ANEES/ANIS and error
  envelopes). Full trajectories come back only when `keep > 0`, and the host keeps only
  the first `keep` runs;
- a large batch is cut into chunks of `chunk_size` runs (the last one padded by repeating
  the last run and masking it out); every chunk goes through the same compiled executable,
  so peak memory is set by the chunk size, not by the number of chunks; a tqdm bar counts
  chunks;
- each chunk is sharded over the devices along the batch axis: a 1-D `jax.sharding.Mesh`
  named "batch", the runs' inputs placed with `NamedSharding(mesh, P("batch"))`, the data
  all runs share (the estimators' design models, a common plant) baked into the executable
  as constants, the per-device work written with `jax.shard_map`. There are no
  collectives inside the program: each device reduces its own runs and the host pools the
  per-device means (with several processes, an all-gather brings them to every host).

The package by job: `batch` (the batch description, its checks, the dispersion draws),
`program` (the per-device program and its bounded compile cache), `executor` (the chunk
loop, `monte_carlo`), `result` (`MonteCarloResult`, its reductions and `summary()`),
`distributed` (joining other processes, placing and gathering across them).

Devices. On CPU, JAX exposes one device unless told otherwise *before it initialises its
backend*: `jax.config.update("jax_num_cpu_devices", K)` at the start of the program (or
`XLA_FLAGS=--xla_force_host_platform_device_count=K`); `vke montecarlo --devices K` does
this for you. A GPU machine shows its GPUs as devices.

Many hosts (`distributed`): one process per host joins JAX's distributed runtime and all
of them run one batch. Each process calls, with its own index I,

    monte_carlo(..., coordinator="host0:1234", num_processes=N, process_id=I)

(or `vke montecarlo --coordinator host0:1234 --num-processes N --process-id I`); on SLURM,
`coordinator="auto"` (`--coordinator auto`) calls `jax.distributed.initialize()` without
arguments, which reads the coordinator, count and index from the job. A script that calls
`jax.distributed.initialize(...)` itself, before any other JAX work, needs no keywords. The
mesh then spans the devices of every process (`devices=None`); each process places its own
devices' share of every chunk, runs the same program, and gets every run's results back by
an all-gather (gloo over TCP on CPU), so every process returns the whole
`MonteCarloResult`; process 0 writes the files (`vke montecarlo` does; others write
nothing). Identical in every process: the batch (offsets, seeds, dispersion key, manoeuvre,
vehicle, tire), the estimators and their settings, rate, duration, window, chunk size,
solver settings, the per-process device count, and the package, JAX and diffrax versions
(the same program must compile everywhere). `tests/test_multiprocess.py` checks that two
processes on 127.0.0.1 write the metrics.json and runs.csv of one process (to 1e-12).

Failures inside the program are result flags, not host callbacks (which would keep the
executable out of JAX's persistent compilation cache): a failed plant solve comes back
per run and the host raises diffrax's reason after the chunk.

Example:
    >>> import numpy as np
    >>> from vke_jax.workflows.montecarlo import monte_carlo
    >>> res = monte_carlo(np.linspace(0, 1, 16), estimators=("nd",))  # doctest: +SKIP
    >>> res.summary()["nd"]["rmse_mean"]["vx"]  # doctest: +SKIP
    >>> res.per_run["nd"].rmse.shape  # doctest: +SKIP
    (16, 7)
"""

from ..._constants import WINDOW
from .batch import CONVERGE_BAND, DEFAULT_CHUNK, Batch, Dispersion
from .executor import monte_carlo
from .program import CACHE_SIZE, ProgramConfig
from .result import (
    BlockMeans,
    KeptRun,
    KeptRuns,
    MonteCarloResult,
    RunMetrics,
    StepMetrics,
    pool_blocks,
)

__all__ = [
    "CACHE_SIZE",
    "CONVERGE_BAND",
    "DEFAULT_CHUNK",
    "WINDOW",
    "Batch",
    "BlockMeans",
    "Dispersion",
    "KeptRun",
    "KeptRuns",
    "MonteCarloResult",
    "ProgramConfig",
    "RunMetrics",
    "StepMetrics",
    "monte_carlo",
    "pool_blocks",
]
