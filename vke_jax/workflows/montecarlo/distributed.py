"""Many processes, one batch: JAX's distributed runtime for `monte_carlo`.

One process runs per host (or per accelerator group); they join through a coordinator with
`jax.distributed.initialize`, and from then on `jax.devices()` lists the devices of every
process. `monte_carlo` builds its 1-D "batch" mesh over all of them: every process builds
the same batch, places its own devices' part of each chunk (`place`), runs the same
compiled program, and reads the per-run results of every process back with a collective
all-gather (`gather`); process 0 writes the files (`is_writer`). On CPU the collectives are
gloo's (`jax_cpu_collectives_implementation = "gloo"`), over TCP.

Everything here must run before JAX initialises its backend (the first array, device query
or compile of the process): `initialize` says so when it is too late.

Example (one process: nothing to join; with two, each would call
`initialize("10.0.0.1:1234", num_processes=2, process_id=i)` first):
    >>> from vke_jax.workflows.montecarlo import distributed
    >>> distributed.initialize()
    False
"""

import jax
import numpy as np
from jax.experimental import multihost_utils

# `coordinator=AUTO`: `jax.distributed.initialize()` without arguments, which finds the
# coordinator, process count and index itself on SLURM, Open MPI and Cloud TPU.
AUTO = "auto"


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> bool:
    """Join (or check) JAX's distributed runtime; True when several processes take part.

    With no arguments nothing is started: the result says whether the caller already
    called `jax.distributed.initialize` for more than one process. Calling it again with
    the arguments the runtime was started with is a no-op.

    Args:
        coordinator: "HOST:PORT" of process 0's coordinator service (the same string in
            every process), or "auto" for `jax.distributed.initialize()` (SLURM, Open MPI,
            Cloud TPU find everything themselves).
        num_processes: the number of processes N >= 1 (with "HOST:PORT").
        process_id: this process's index in [0, N) (with "HOST:PORT").

    Returns:
        Whether more than one process takes part.

    Raises:
        ValueError: a malformed coordinator, a missing or out-of-range count or index, a
            runtime already started with other arguments, or JAX's backend already
            initialised in this process (too late to join).
    """
    if coordinator is None:
        if num_processes is not None or process_id is not None:
            raise ValueError(
                "num_processes/process_id need a coordinator: give coordinator='HOST:PORT' "
                "(process 0's address, the same in every process), or 'auto' on SLURM."
            )
        return jax.process_count() > 1
    kwargs = _check(coordinator, num_processes, process_id)
    if jax.distributed.is_initialized():
        if kwargs and (jax.process_count(), jax.process_index()) != (
            kwargs["num_processes"],
            kwargs["process_id"],
        ):
            raise ValueError(
                f"jax.distributed is already initialised as process {jax.process_index()} of "
                f"{jax.process_count()}, not {process_id} of {num_processes}; start a fresh "
                "process."
            )
        return jax.process_count() > 1
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise ValueError(
            "too late to join the distributed runtime: JAX's backend is already initialised "
            "in this process. Pass coordinator=... to the first JAX call of the process "
            "(monte_carlo or `vke montecarlo --coordinator`), or call "
            "jax.distributed.initialize(...) at the start of the script."
        )
    # CPU devices talk over gloo (TCP); GPUs and TPUs bring their own collectives.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**kwargs)
    return jax.process_count() > 1


def _check(coordinator: str, num_processes, process_id) -> dict:
    """The keyword arguments of `jax.distributed.initialize` (empty for "auto")."""
    if coordinator == AUTO:
        if num_processes is not None or process_id is not None:
            raise ValueError(
                "coordinator='auto' finds the process count and index itself; leave "
                "num_processes and process_id out (or give coordinator='HOST:PORT')."
            )
        return {}
    host, _, port = str(coordinator).rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(
            f"coordinator must be HOST:PORT (process 0's address and a free port, e.g. "
            f"10.0.0.1:1234) or 'auto', got {coordinator!r}."
        )
    if not (isinstance(num_processes, int | np.integer) and num_processes >= 1):
        raise ValueError(
            f"num_processes must be an int >= 1 with a coordinator, got {num_processes!r}."
        )
    if not (isinstance(process_id, int | np.integer) and 0 <= process_id < num_processes):
        raise ValueError(
            f"process_id must be an int in [0, {num_processes}) (this process's index), "
            f"got {process_id!r}."
        )
    return {
        "coordinator_address": str(coordinator),
        "num_processes": int(num_processes),
        "process_id": int(process_id),
    }


def is_writer() -> bool:
    """Whether this process writes the files (process 0; always True in one process)."""
    return jax.process_index() == 0


def check_devices(devices: list) -> None:
    """With several processes, every process must own a device of the mesh.

    Raises:
        ValueError: a process without a device among `devices`.
    """
    owners = {d.process_index for d in devices}
    if jax.process_count() > 1 and len(owners) != jax.process_count():
        missing = sorted(set(range(jax.process_count())) - owners)
        raise ValueError(
            f"processes {missing} own none of the {len(devices)} devices chosen; with several "
            "processes use devices=None (all devices of all processes)."
        )


def place(tree, sharding: jax.sharding.NamedSharding):
    """Put a tree of host arrays (the same values in every process) on the mesh.

    One process: `jax.device_put`. Several: each process fills its own devices' shards
    from its copy of the global arrays (`jax.make_array_from_callback`).
    """
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def put(a):
        a = np.asarray(a)
        return jax.make_array_from_callback(a.shape, sharding, lambda index: a[index])

    return jax.tree.map(put, tree)


def gather(tree):
    """A tree of (possibly multi-process) arrays as NumPy arrays of their global values.

    One process: `jax.device_get`. Several: an all-gather to every process
    (`multihost_utils.process_allgather`), so every process calls it in the same order.
    """
    if jax.process_count() == 1:
        return jax.device_get(tree)
    return multihost_utils.process_allgather(tree, tiled=True)
