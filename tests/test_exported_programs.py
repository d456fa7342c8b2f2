"""Traced programs kept on disk: a later process loads the reproduction's programs (and the
plant's solve), the log runner's and a fit's gradient program instead of tracing them, with
the same numbers; the key covers what tracing depends on, and arguments it cannot cover are
jitted as usual."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import programs_compiled, small_log

from vke_jax import (
    AttributePath,
    BurckhardtParams,
    ThesisManeuver,
    Trainable,
    TuningBatch,
    VehicleParams,
    exported_programs,
    fit,
    make_loss,
    preset_trainables,
    sample_sensors,
    simulate,
)
from vke_jax.estimators import for_forward_runs, get_estimator
from vke_jax.exported_programs import PersistentProgram, program_key
from vke_jax.vehicle import plant
from vke_jax.workflows import logs, reproduction
from vke_jax.workflows.reproduction import reproduce
from vke_jax.workflows.tuning import batches, fitting, session
from vke_jax.workflows.tuning.transforms import initial_unconstrained

TINY = dict(estimators=("kinematic",), seeds=2, offsets=(0.5,), rate=100.0, duration=0.3)


@pytest.fixture
def kept_in(tmp_path):
    """Traced programs kept in tmp_path for the test (and fresh in-process programs)."""
    before = exported_programs.directory()
    exported_programs.set_directory(tmp_path)
    yield tmp_path
    exported_programs.set_directory(before)


def _fresh_programs(monkeypatch):
    """New `PersistentProgram`s for the reproduction, as in a new process (nothing in
    memory), and a count of the traces of the estimators and of the plant's solve."""
    traced = {"estimators": 0, "plant": 0}
    monkeypatch.setattr(reproduction, "_program", PersistentProgram(reproduction._estimate_grid))
    monkeypatch.setattr(plant, "_kept_solution", PersistentProgram(plant.plant_solution))

    def counted(name, fn):
        def call(*args, **kwargs):
            traced[name] += 1
            return fn(*args, **kwargs)

        return call

    # Called while tracing only: once per trace of the estimators, a few times (diffrax's
    # own traces) per trace of the plant's solve.
    monkeypatch.setattr(reproduction, "_estimate_all",
                        counted("estimators", reproduction._estimate_all))  # fmt: skip
    monkeypatch.setattr(plant, "plant_vector_field", counted("plant", plant.plant_vector_field))
    return traced


def _same(a, b) -> bool:
    pairs = zip(jax.tree.leaves((a.traj, a.runs)), jax.tree.leaves((b.traj, b.runs)), strict=True)
    return all(np.array_equal(x, y, equal_nan=True) for x, y in pairs)


def test_a_later_process_loads_the_reproduction_instead_of_tracing_it(kept_in, monkeypatch):
    exported_programs.set_directory(None)
    plain = reproduce(**TINY)  # jax.jit, as without a cache folder

    exported_programs.set_directory(kept_in)
    traced = _fresh_programs(monkeypatch)
    first = reproduce(**TINY)
    assert traced["estimators"] == 1 and traced["plant"] > 0
    assert reproduction._program.stats["traced"] == 1
    files = sorted(p.name for p in kept_in.iterdir())
    assert [f.split("-")[0] for f in files] == ["_estimate_grid", "plant_solution"], files

    traced = _fresh_programs(monkeypatch)  # a new process: only the files
    second = reproduce(**TINY)
    assert traced == {"estimators": 0, "plant": 0}  # loaded, not traced
    assert reproduction._program.stats == {"traced": 0, "loaded": 1, "reused": 0, "plain": 0}
    again = reproduce(**TINY)
    assert reproduction._program.stats["reused"] == 1
    for rep in (first, second, again):
        assert _same(rep, plain)  # the numbers of jax.jit, bit for bit

    # A damaged file is traced again and rewritten whole.
    for path in kept_in.iterdir():
        path.write_bytes(b"not a program")
    traced = _fresh_programs(monkeypatch)
    assert _same(reproduce(**TINY), plain)
    assert traced["estimators"] == 1 and traced["plant"] > 0
    assert sorted(p.name for p in kept_in.iterdir()) == files  # no temporary file left
    assert all(reproduction._program._load(path) is not None for path in kept_in.iterdir())


class _UserModule(eqx.Module):
    """A type defined outside the package: its code is not in the key."""

    gain: float = 1.0


def test_the_key_covers_shapes_and_static_fields_and_refuses_what_it_cannot_hash():
    fn = reproduction._estimate_grid
    ls = get_estimator("ls")
    key = program_key(fn, (ls, jnp.ones(3)))
    assert key == program_key(fn, (ls, jnp.zeros(3)))  # values are the program's inputs
    assert key != program_key(fn, (ls, jnp.ones(4)))  # shape
    assert key != program_key(fn, (ls, jnp.ones(3, jnp.int32)))  # dtype
    assert key != program_key(fn, (for_forward_runs(ls), jnp.ones(3)))  # a static field
    assert key != program_key(fn, (get_estimator("nd"), jnp.ones(3)))  # another estimator
    assert key != program_key(plant.plant_solution, (ls, jnp.ones(3)))  # function
    flagged = program_key(fn, ((ls, jnp.ones(3)), {"moments": True}))  # a keyword's value
    assert flagged != program_key(fn, ((ls, jnp.ones(3)), {"moments": False}))
    assert program_key(fn, (_UserModule(),)) is None  # a user's type: its code is unknown
    assert program_key(fn, (ls, lambda x: x)) is None  # a function as a leaf
    assert program_key(_fresh_programs, (ls,)) is None  # not a package function


def test_a_program_the_key_cannot_cover_is_jitted_as_usual(kept_in):
    program = PersistentProgram(lambda x, scale: x * scale)  # not a package function
    assert float(program(jnp.ones(2), 3.0)[0]) == 3.0
    assert program.stats["plain"] == 1 and not any(kept_in.iterdir())


def test_a_kept_log_program_compiles_once_and_gives_the_numbers_of_jax_jit(kept_in, monkeypatch):
    # Two pieces: the second is fed the first's filter state, an output of the kept
    # program (committed to the device), which must not compile the program again.
    rows = small_log(logs.PIECE + 300)
    exported_programs.set_directory(None)
    plain = logs.estimate(rows, estimator="ls")
    exported_programs.set_directory(kept_in)
    monkeypatch.setattr(logs, "_chunk_program", PersistentProgram(logs._run_chunk))
    with programs_compiled("_run_chunk") as compiled:
        kept = logs.estimate(rows, estimator="ls")
    assert len(compiled) == 1, compiled
    assert logs._chunk_program.stats == {"traced": 1, "loaded": 0, "reused": 1, "plain": 0}
    assert np.array_equal(plain.table, kept.table, equal_nan=True)


def _tiny_batch():
    traj = simulate(VehicleParams(), BurckhardtParams(), ThesisManeuver(), rate=100.0,
                    duration=0.3)  # fmt: skip
    z = sample_sensors(traj, key=jax.random.key(3))
    return TuningBatch(traj, z[None], jnp.full((1,), 0.5))


def test_the_key_covers_a_fit_of_make_loss_and_preset_trainables():
    batch = _tiny_batch()
    ls = get_estimator("ls")
    fn = fitting._loss_value_and_grad

    def key_of(loss, trainables, gradient="reverse"):
        theta = initial_unconstrained(ls.model, trainables)
        return program_key(fn, (theta, ls.model, batch, loss, tuple(trainables), gradient))

    q = preset_trainables(ls, ["q"])
    key = key_of(make_loss("rmse", ls), q)
    assert key is not None and key == key_of(make_loss("rmse", "ls"), preset_trainables(ls, ["q"]))
    assert key != key_of(make_loss("nll", ls), q)  # the loss kind
    assert key != key_of(make_loss("rmse", ls, quantities=("vx", "vy")), q)
    assert key != key_of(make_loss("rmse", ls, scales={"vy": 0.05}), q)
    assert key != key_of(make_loss("rmse", ls, window=(0.1, 0.3)), q)
    assert key != key_of(make_loss("rmse", ls), preset_trainables(ls, ["q", "r"]))
    assert key != key_of(make_loss("rmse", ls), q, gradient="forward")
    # The loss before and after tuning and the held-out runs are kept too.
    assert program_key(session._loss_value, (make_loss("rmse", ls), ls.model, batch))
    held = (for_forward_runs(ls), (0.5, 3.0), batch.traj, batch.z, batch.e)
    assert program_key(batches._run_held_out, held) is not None
    own = [Trainable("Q", lambda m: m.Q, "diag_exp")]  # a lambda: traced as usual
    assert key_of(make_loss("rmse", ls), own) is None
    assert AttributePath("Q") == AttributePath("Q") != AttributePath("R")
    with pytest.raises(ValueError, match="needs attribute names"):
        AttributePath("tire.c2")


def test_a_later_process_loads_a_fit_s_gradient_program_with_the_numbers_of_jax_jit(
    kept_in, monkeypatch
):
    batch = _tiny_batch()
    ls = get_estimator("ls")
    loss = make_loss("rmse", ls, quantities=("r", "Fyf"), window=(0.0, 0.3))

    def tune():  # forward mode: 5 tangents, a program that compiles faster than reverse's
        return fit(ls.model, preset_trainables(ls, ["r"]), loss, batch, steps=2,
                   gradient="forward", progress=False)  # fmt: skip

    exported_programs.set_directory(None)
    plain = tune()  # jax.jit, as without a cache folder
    exported_programs.set_directory(kept_in)
    monkeypatch.setattr(fitting, "_value_and_grad",
                        PersistentProgram(fitting._loss_value_and_grad))  # fmt: skip
    first = tune()
    assert fitting._value_and_grad.stats == {"traced": 1, "loaded": 0, "reused": 2, "plain": 0}
    # A new process: only the file.
    monkeypatch.setattr(fitting, "_value_and_grad",
                        PersistentProgram(fitting._loss_value_and_grad))  # fmt: skip
    second = tune()
    assert fitting._value_and_grad.stats == {"traced": 0, "loaded": 1, "reused": 2, "plain": 0}
    assert plain.ok and np.isfinite(plain.final_loss) and plain.steps == 2
    for result in (first, second):
        assert result.final_loss == plain.final_loss and result.steps == 2
        for name, values in plain.history.items():
            np.testing.assert_array_equal(result.history[name], values)
        np.testing.assert_array_equal(result.params.R, plain.params.R)
