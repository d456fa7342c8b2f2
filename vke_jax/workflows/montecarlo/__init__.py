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
  collectives: each device reduces its own runs and the host pools the per-device means.

The package by job: `batch` (the batch description, its checks, the dispersion draws),
`program` (the per-device program and its bounded compile cache), `executor` (the chunk
loop, `monte_carlo`), `result` (`MonteCarloResult`, its reductions and `summary()`).

Devices. On CPU, JAX exposes one device unless told otherwise *before it initialises its
backend*: `jax.config.update("jax_num_cpu_devices", K)` at the start of the program (or
`XLA_FLAGS=--xla_force_host_platform_device_count=K`); `vke montecarlo --devices K` does
this for you. A GPU machine shows its GPUs as devices.

Multi-host recipe (a cluster of hosts, each with its local accelerators): start the same
script on every host and call, before anything else touches JAX,

    jax.distributed.initialize(coordinator_address="host0:1234", num_processes=H,
                               process_id=i)

(on SLURM or Cloud TPU the arguments are found automatically: `jax.distributed.initialize()`).
`jax.devices()` then lists the devices of all hosts, and `monte_carlo(..., devices=None)`
builds its mesh over all of them. Every process must call `monte_carlo` with the same batch
(same offsets, seeds and key): each places its local part of every chunk and runs the same
program; per-run results are gathered to every host by `jax.device_get` of the outputs
(with `jax.experimental.multihost_utils.process_allgather` where arrays are not fully
addressable). Write the files from process 0 only (`jax.process_index() == 0`). The
single-host paths (1 device, 2 CPU devices, 1 GPU) are what the tests check.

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
