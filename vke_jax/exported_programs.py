"""Traced programs kept on disk (`jax.export`), beside the persistent compilation cache.

The persistent compilation cache keeps XLA's compiled executables, but a new process still
traces and lowers the program before it can look one up: 5-8 s of Python for the thesis
reproduction's four estimators, against 1 s to load their executables. A
`PersistentProgram` keeps the lowered program itself, serialised by `jax.export`, so a later
process with the same configuration skips tracing: it deserialises the program and compiles
it, which the persistent cache turns into a load. The package keeps this way the plant's
solve (`simulate` called eagerly), `reproduce`'s programs, the log runner's, `fit`'s
gradient program (for a `make_loss` loss and trainables whose `where` is an
`AttributePath`, as the presets' are) and `vke tune`'s loss and held-out programs.

What the key covers, so that a stored program is only ever reused where tracing would give
the same one:

- the function (module and name) and the source of every module of the package (a hash of
  the `vke_jax` folder's .py files): any change to the code is a new key;
- the versions of Python, jax, jaxlib, equinox, diffrax and numpy, JAX's configuration
  values (float64, matmul precision, ...) and the backend;
- the arguments' tree: every node's type and static data (equinox's static fields), every
  non-array leaf's value, every array's shape and dtype (the arrays' values are the
  program's inputs, so a tuned model with new numbers reuses the program).

Arguments the key cannot cover are traced as usual (`jax.jit`): a node type defined outside
the package and the libraries it is built on (a user's own estimator or design model, whose
code the package cannot hash), a non-array leaf that is not a plain number or string (a
function, an object), or a repr that shows an object's address. So are programs that
`jax.export` refuses. Either way the numbers are the same: the stored program is the one
`jax.jit` would lower and compile.

It is on where the persistent cache is on (`enable_compilation_cache`, the `vke` CLI by
default), in the folder `traced/` inside the cache folder; `--no-compile-cache` and
`VKE_JAX_NO_CACHE=1` turn both off. The files are Python pickles: keep the cache folder as
private as your home folder. As in JAX's cache, old entries stay (a new package version or
configuration writes new ones, of 0.2-1 MB each): delete the folder to reclaim the space.
"""

import contextlib
import functools
import hashlib
import inspect
import logging
import os
import pickle
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import equinox as eqx
import jax
import numpy as np
from jax._src.lax.lax import _convert_element_type

from ._checks import is_key_array

_log = logging.getLogger(__name__)
_FORMAT = 1  # the file layout below; a change makes earlier files misses
# Packages whose types may appear in a cached program's arguments: the package's own source
# is hashed, the others' versions are in the key.
_TRUSTED_MODULES = ("vke_jax", "equinox", "diffrax", "lineax", "optimistix", "optax", "jax",
                    "jaxlib", "numpy", "builtins", "collections")  # fmt: skip
_PLAIN_LEAVES = (type(None), bool, int, float, complex, str, bytes, np.generic)
_DIRECTORY: list[Path | None] = [None]


def set_directory(directory: str | os.PathLike | None) -> Path | None:
    """Keep traced programs in `directory` from now on (created), or stop with None.

    `enable_compilation_cache` calls it with `<cache folder>/traced`.

    Returns:
        The folder, or None.
    """
    folder = None if directory is None else Path(directory)
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
    _DIRECTORY[0] = folder
    return folder


def directory() -> Path | None:
    """The folder traced programs are kept in, or None while they are not kept."""
    return _DIRECTORY[0]


@functools.cache
def _package_source_hash() -> str:
    root = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


@functools.cache
def _versions() -> str:
    import diffrax
    import jaxlib

    return repr((sys.version_info[:2], jax.__version__, jaxlib.__version__, eqx.__version__,
                 diffrax.__version__, np.__version__))  # fmt: skip


def _config() -> str:
    values = sorted((k, v) for k, v in jax.config.values.items() if isinstance(v, _PLAIN_LEAVES))
    return repr((values, jax.default_backend()))


def _trusted(kind: type) -> bool:
    return kind.__module__.split(".")[0] in _TRUSTED_MODULES and "<locals>" not in kind.__qualname__


def _describe_nodes(treedef) -> str | None:
    """Every node's type and static data, or None where one is not covered by the key."""
    parts = []
    stack = [treedef]
    while stack:
        node = stack.pop()
        data = node.node_data()
        if data is not None:
            kind, static = data
            text = repr(static)
            if not _trusted(kind) or " at 0x" in text:
                return None
            parts.append(f"{kind.__module__}.{kind.__qualname__}:{text}")
        stack.extend(node.children())
    return "|".join(parts)


def _aval(leaf) -> jax.ShapeDtypeStruct:
    """The traced input an array leaf becomes (PRNG keys travel as their raw data)."""
    if is_key_array(leaf):
        leaf = jax.random.key_data(leaf)
    weak = bool(getattr(leaf, "weak_type", False))
    return jax.ShapeDtypeStruct(np.shape(leaf), leaf.dtype, weak_type=weak)


def program_key(fn: Callable, args) -> str | None:
    """The hex key of `fn`'s traced program for `args`, or None where the key cannot cover it.

    Args:
        fn: a module-level function of the package.
        args: its arguments, any pytree of them (`PersistentProgram` gives (positional
            args, keyword args) with the defaults filled in).

    Returns:
        A sha256 hex digest, or None (then the program is traced as usual).

    Example:
        >>> import jax.numpy as jnp
        >>> from vke_jax.vehicle.params import VehicleParams
        >>> key = program_key(set_directory, (VehicleParams(), jnp.ones(3)))
        >>> key == program_key(set_directory, (VehicleParams(), jnp.zeros(3)))
        True
        >>> key == program_key(set_directory, (VehicleParams(), jnp.ones(4)))
        False
        >>> program_key(set_directory, (lambda x: x,)) is None
        True
    """
    if fn.__module__.split(".")[0] != "vke_jax" or "<locals>" in fn.__qualname__:
        return None
    leaves, treedef = jax.tree.flatten(args)
    nodes = _describe_nodes(treedef)
    if nodes is None:
        return None
    described = []
    for leaf in leaves:
        if eqx.is_array(leaf):
            kind = str(leaf.dtype) if is_key_array(leaf) else ""
            described.append(f"array{kind}{_aval(leaf)}")
        elif isinstance(leaf, _PLAIN_LEAVES):
            described.append(f"{type(leaf).__name__}:{leaf!r}")
        else:
            return None
    material = (_FORMAT, f"{fn.__module__}.{fn.__qualname__}", _package_source_hash(),
                _versions(), _config(), str(treedef), nodes, described)  # fmt: skip
    return hashlib.sha256(repr(material).encode()).hexdigest()


class _Slot(NamedTuple):
    """Where the output's array number `index` goes in its stored template."""

    index: int
    weak: bool  # a weakly typed array under `jax.jit`: the exported call returns it strong


def _as_traced(leaf, slot: _Slot):
    # Restores the weak type `jax.jit` gives the array (an int step count, say), which
    # decides later promotions; jax has no public way (jax is pinned below 0.11).
    return _convert_element_type(leaf, weak_type=True) if slot.weak else leaf


class _Stored(NamedTuple):
    """A deserialised program and the template its flat outputs are put back into."""

    call: Callable  # jit of the Exported's call: (raw array leaves) -> output array leaves
    template: object  # the output with a `_Slot` for each array (pickled with the program)

    def output(self, leaves):
        return jax.tree.map(
            lambda x: _as_traced(leaves[x.index], x) if isinstance(x, _Slot) else x,
            self.template,
            is_leaf=lambda x: isinstance(x, _Slot),
        )


def _export(fn, dynamic, static, treedef) -> tuple[bytearray, object]:
    keys = [is_key_array(leaf) for leaf in dynamic]
    impls = [jax.random.key_impl(x) if k else None for x, k in zip(dynamic, keys, strict=True)]
    template = []

    def flat(*raw):
        leaves = [jax.random.wrap_key_data(r, impl=i) if k else r
                  for r, k, i in zip(raw, keys, impls, strict=True)]  # fmt: skip
        args, kwargs = eqx.combine(jax.tree.unflatten(treedef, leaves), static)
        out = fn(*args, **kwargs)
        arrays, out_static = eqx.partition(out, eqx.is_array)
        out_leaves, out_treedef = jax.tree.flatten(arrays)
        slots = [_Slot(i, jax.typeof(x).weak_type) for i, x in enumerate(out_leaves)]
        slots = jax.tree.unflatten(out_treedef, slots)
        template.append(eqx.combine(slots, out_static, is_leaf=lambda x: isinstance(x, _Slot)))
        return out_leaves

    exported = jax.export.export(jax.jit(flat))(*[_aval(leaf) for leaf in dynamic])
    return exported.serialize(), template[0]


def _jitted_call(exported, name: str) -> Callable:
    # Named after the function, so the compiled module is "jit_<name>" as under jax.jit
    # (the cache's log and `jax.log_compiles` name it).
    def call(*raw):
        return exported.call(*raw)

    call.__name__ = call.__qualname__ = name
    return jax.jit(call)


class PersistentProgram:
    """`eqx.filter_jit(fn)`, whose traced program is kept on disk while `directory()` is set.

    Called with the same configuration (see the module docstring) in a later process, it
    loads the program instead of tracing `fn`; the results are the same numbers. Without a
    folder, or for arguments the key cannot cover, it is `eqx.filter_jit(fn)`.

    Attributes:
        fn: the function (module-level, in the package). jitted: `eqx.filter_jit(fn)`.
        stats: counts of "traced" (exported and stored), "loaded" (from disk), "reused"
            (loaded or exported earlier in this process) and "plain" (jitted as usual).
    """

    def __init__(self, fn: Callable):
        self.fn = fn
        self.jitted = eqx.filter_jit(fn)
        self._signature = inspect.signature(fn)
        self._programs: dict[str, _Stored] = {}
        self.stats = {"traced": 0, "loaded": 0, "reused": 0, "plain": 0}
        functools.update_wrapper(self, fn)

    def lower(self, *args, **kwargs):
        """`eqx.filter_jit(fn).lower(...)`: the program as `jax.jit` traces it."""
        return self.jitted.lower(*args, **kwargs)

    def __call__(self, *args, **kwargs):
        # Keywords and defaults made positional: f(x) and f(x, flag=False) are one program.
        bound = self._signature.bind(*args, **kwargs)
        bound.apply_defaults()
        call = (bound.args, bound.kwargs)
        folder = directory()
        key = None if folder is None else program_key(self.fn, call)
        stored = None if key is None else self._program(folder, key, call)
        if stored is None:
            self.stats["plain"] += 1
            return self.jitted(*bound.args, **bound.kwargs)
        arrays, _ = eqx.partition(call, eqx.is_array)
        # The exported call's outputs are committed to the device; inputs committed too, so
        # that feeding an output back (a log's filter state, piece after piece) is the
        # same compiled program and not a second compile for another input placement.
        device = jax.devices()[0]
        raw = [jax.device_put(jax.random.key_data(x) if is_key_array(x) else x, device)
               for x in jax.tree.leaves(arrays)]  # fmt: skip
        return stored.output(stored.call(*raw))

    def _program(self, folder: Path, key: str, call) -> _Stored | None:
        if key in self._programs:
            self.stats["reused"] += 1
            return self._programs[key]
        path = folder / f"{self.fn.__name__}-{key[:40]}.jaxexport"
        stored = self._load(path)
        if stored is not None:
            self.stats["loaded"] += 1
        else:
            stored = self._trace(path, call)
            if stored is None:
                return None
            self.stats["traced"] += 1
        self._programs[key] = stored
        return stored

    def _load(self, path: Path) -> _Stored | None:
        try:
            with open(path, "rb") as f:
                entry = pickle.load(f)
            exported = jax.export.deserialize(bytearray(entry["exported"]))
            return _Stored(_jitted_call(exported, self.fn.__name__), entry["template"])
        except FileNotFoundError:
            return None
        except Exception as err:  # a damaged or foreign file: trace again, overwrite it
            _log.info("traced program %s unreadable (%.300s); tracing again", path.name, err)
            return None

    def _trace(self, path: Path, call) -> _Stored | None:
        arrays, static = eqx.partition(call, eqx.is_array)
        dynamic, treedef = jax.tree.flatten(arrays)
        try:
            blob, template = _export(self.fn, dynamic, static, treedef)
            entry = pickle.dumps({"exported": blob, "template": template})
        except Exception as err:  # a program jax.export refuses is jitted as usual
            _log.info("%s not exported (%.300s); jitting it as usual", self.fn.__name__, err)
            return None
        temporary = None
        try:  # written whole or not at all: a reader never sees half a file
            with tempfile.NamedTemporaryFile(dir=path.parent, delete=False, suffix=".tmp") as f:
                temporary = f.name
                f.write(entry)
            os.replace(temporary, path)
        except OSError as err:  # a full disk, a read-only folder: the program still runs
            _log.info("traced program %s not written (%s)", path.name, err)
            if temporary is not None:
                with contextlib.suppress(OSError):
                    os.remove(temporary)
        exported = jax.export.deserialize(bytearray(blob))
        return _Stored(_jitted_call(exported, self.fn.__name__), template)


def persistent_program(fn: Callable) -> PersistentProgram:
    """Decorate a module-level package function like `eqx.filter_jit`, keeping its traced
    program on disk while traced programs are kept (`enable_compilation_cache`)."""
    return PersistentProgram(fn)
