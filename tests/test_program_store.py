"""elbow_jax.cli.program_store: exported init/run programs round trip bit-equal, a changed key misses, a damaged
entry is rebuilt without an error, a program that cannot be exported compiles the usual way, and the cache off
turns the store off.

Most tests use a toy learner (a few ops: they compile in well under a second); one runs train.py's tiny DQN
through the store, cold then warm, against the jit path.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.cli import program_store, training
from elbow_jax.cli import train as train_cli


@pytest.fixture(autouse=True)
def _store_on(monkeypatch):
    """This module tests the store: on, whatever the session's default (tests/conftest.py turns it off)."""
    monkeypatch.setenv(program_store.STORE_SWITCH, "1")


class ToyHParams(NamedTuple):
    lr: float
    scale: jax.Array


class ToyState(NamedTuple):
    w: jax.Array
    steps: jax.Array


@dataclasses.dataclass(frozen=True)
class ToyConfig:
    width: int = 3


class ToyLearner:
    """The learner contract's ``name`` and ``make_train`` on a few ops; ``callback`` puts a host callback in ``init``
    (which ``jax.export`` refuses)."""

    def __init__(self, name="toy", callback=False):
        self.name, self.callback, self.made = name, callback, 0

    def make_train(self, config):
        self.made += 1

        def init(key, hp):
            w = jax.random.normal(key, (config.width,)) * hp.scale
            if self.callback:
                w = jax.pure_callback(lambda x: x, jax.ShapeDtypeStruct(w.shape, w.dtype), w)
            return ToyState(w, jnp.int32(0))

        def run(state, hp, first_episode, n_episodes):
            def body(s, i):
                w = s.w - hp.lr * jnp.sin(s.w) * (first_episode + i + 1)
                return ToyState(w, s.steps + 1), {"mste": jnp.mean(w ** 2), "episode": first_episode + i}

            return jax.lax.scan(body, state, jnp.arange(n_episodes))

        return None, init, run


HP = ToyHParams(0.1, jnp.float32(0.5))
KEY = jax.random.PRNGKey(3)


@pytest.fixture(autouse=True)
def _fresh_memo():
    program_store._MEMO.clear()  # each test reads the files it means to read, not this process's memo
    yield
    program_store._MEMO.clear()


def _leaves_equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        np.asarray(x).dtype == np.asarray(y).dtype and np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
        for x, y in zip(la, lb))


def _train_two_chunks(programs):
    init_c, runs = programs.compile_all([2])
    state = init_c(KEY, HP)
    out = []
    for first in (0, 2):
        state, history = runs[2](state, HP, jnp.int32(first))
        out.append((state, history))
    return out


def _jit_two_chunks(learner, config):
    _, init, run = learner.make_train(config)
    state = jax.jit(init)(KEY, HP)
    run_jit = jax.jit(run, static_argnums=3)
    out = []
    for first in (0, 2):
        state, history = run_jit(state, HP, jnp.int32(first), 2)
        out.append((state, history))
    return out


def test_round_trip_is_bit_equal_to_the_jit_path_and_skips_the_trace(tmp_path):
    learner, config = ToyLearner(), ToyConfig()
    cold = program_store.open_programs(learner, config, HP, KEY, str(tmp_path))
    cold_out = _train_two_chunks(cold)
    assert (cold.hits, cold.misses, cold.notes) == (0, 2, [])
    assert len(list(program_store.store_dir(tmp_path).glob("*" + program_store.SUFFIX))) == 2
    program_store._MEMO.clear()
    made = learner.made
    warm = program_store.open_programs(learner, config, HP, KEY, str(tmp_path))
    warm_out = _train_two_chunks(warm)
    assert (warm.hits, warm.misses) == (2, 0)
    assert learner.made == made  # a warm start never builds (let alone traces) the learner
    assert isinstance(warm_out[0][0], ToyState) and set(warm_out[0][1]) == {"mste", "episode"}
    assert _leaves_equal(cold_out, warm_out)
    assert _leaves_equal(cold_out, _jit_two_chunks(learner, config))


def test_a_changed_key_misses(tmp_path, monkeypatch):
    learner = ToyLearner()
    _train_two_chunks(program_store.open_programs(learner, ToyConfig(), HP, KEY, str(tmp_path)))
    base = program_store.program_key("toy", ToyConfig(), HP, KEY, "run/2")
    changed = [program_store.program_key("toy", ToyConfig(width=4), HP, KEY, "run/2"),
               program_store.program_key("other", ToyConfig(), HP, KEY, "run/2"),
               program_store.program_key("toy", ToyConfig(), HP, KEY, "run/3"),
               program_store.program_key("toy", ToyConfig(), HP._replace(scale=jnp.zeros(2)), KEY, "run/2"),
               program_store.program_key("toy", ToyConfig(), HP._replace(lr=1), KEY, "run/2")]  # int, not float
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    changed.append(program_store.program_key("toy", ToyConfig(), HP, KEY, "run/2"))
    monkeypatch.delenv("XLA_FLAGS")
    monkeypatch.setattr(program_store, "source_hash", lambda: "an edited checkout")
    changed.append(program_store.program_key("toy", ToyConfig(), HP, KEY, "run/2"))
    monkeypatch.undo()
    assert program_store.program_key("toy", ToyConfig(), HP._replace(lr=0.7), KEY, "run/2") == base  # values: no
    assert len({base, *changed}) == len(changed) + 1
    program_store._MEMO.clear()
    wider = program_store.open_programs(learner, ToyConfig(width=4), HP, KEY, str(tmp_path))
    _train_two_chunks(wider)
    assert (wider.hits, wider.misses) == (0, 2)


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty", "other key"])
def test_a_damaged_entry_is_rebuilt_without_an_error(tmp_path, damage):
    learner, config = ToyLearner(), ToyConfig()
    first = _train_two_chunks(program_store.open_programs(learner, config, HP, KEY, str(tmp_path)))
    entries = sorted(program_store.store_dir(tmp_path).glob("*" + program_store.SUFFIX))
    for path in entries:
        data = path.read_bytes()
        if damage == "other key":  # a hash collision or a file copied over: the key text inside differs
            entry = program_store.read_entry(path, program_store.program_key("toy", config, HP, KEY, "init"))
            entry = entry or program_store.read_entry(path, program_store.program_key("toy", config, HP, KEY,
                                                                                      "run/2"))
            program_store.write_entry(path, "another key", entry["exported"], entry["in_tree"], entry["out_tree"],
                                      entry["out_avals"])
        else:
            path.write_bytes({"garbage": b"\x80\x04not a pickle" * 9, "truncated": data[: len(data) // 2],
                              "empty": b""}[damage])
    program_store._MEMO.clear()
    again = program_store.open_programs(learner, config, HP, KEY, str(tmp_path))
    second = _train_two_chunks(again)
    assert (again.hits, again.misses, again.notes) == (0, 2, [])
    assert _leaves_equal(first, second)
    program_store._MEMO.clear()
    third = program_store.open_programs(learner, config, HP, KEY, str(tmp_path))
    _train_two_chunks(third)
    assert third.hits == 2  # the rebuilt entries load


def test_a_program_that_cannot_be_exported_compiles_the_usual_way(tmp_path):
    learner, config = ToyLearner(callback=True), ToyConfig()
    programs = program_store.open_programs(learner, config, HP, KEY, str(tmp_path))
    out = _train_two_chunks(programs)
    assert programs.notes and programs.notes[0].startswith("init: ")
    assert "compiled the usual way: init: " in program_store.describe(programs)
    assert _leaves_equal(out, _jit_two_chunks(learner, config))


def test_an_unwritable_store_compiles_the_usual_way(tmp_path):
    (tmp_path / program_store.STORE_FOLDER).write_text("a file where the folder goes")
    learner, config = ToyLearner(), ToyConfig()
    programs = program_store.open_programs(learner, config, HP, KEY, str(tmp_path))
    out = _train_two_chunks(programs)
    assert programs.misses == 0 and len(programs.notes) == 2
    assert _leaves_equal(out, _jit_two_chunks(learner, config))


def test_the_cache_off_turns_the_store_off(monkeypatch):
    assert program_store.open_programs(ToyLearner(), ToyConfig(), HP, KEY, "") is None
    assert program_store.open_programs(ToyLearner(), ToyConfig(), HP, KEY, None) is None
    assert program_store.describe(None) == "program store off"
    monkeypatch.setenv(program_store.STORE_SWITCH, "0")  # the store alone off, the cache on
    assert program_store.open_programs(ToyLearner(), ToyConfig(), HP, KEY, "/a/cache") is None
    monkeypatch.setenv(program_store.STORE_SWITCH, "1")
    assert program_store.open_programs(ToyLearner(), ToyConfig(), HP, KEY, "/a/cache") is not None
    monkeypatch.setenv("ELBOW_JAX_CACHE_DIR", "")
    assert training.enable_compilation_cache() is None  # what train.py hands to open_programs


TINY_DQN = ["--agent", "dqn", "--episodes", "4", "--steps", "20", "--buffer-size", "64", "--batch-size", "16",
            "--learning-starts", "16", "--target-update", "7", "--hidden", "16,16", "--dt", "0.05",
            "--n-actions", "3", "--seed", "3", "--eval-every", "2", "--no-plots", "--no-compare"]


@pytest.mark.slow  # DQN's init and run, exported and compiled twice: 37 s at load 12
def test_train_py_dqn_through_the_store_cold_and_warm_equals_the_jit_path(tmp_path):
    """The learner's own state and hyperparameters (flax dataclasses, static fields) round trip; the bits of two
    chunks equal those of ``training``'s jit path (train.py with the cache off)."""
    spec = train_cli.resolve(train_cli.parse_args(TINY_DQN))
    learner, config, hp = spec["learner"], spec["config"], spec["hparams"]
    key = jax.random.PRNGKey(3)
    init_jit, run_jit = training._programs(learner, config)
    init_c, runs = training.compile_programs(init_jit, run_jit, key, hp, [2])
    results = []
    for _ in ("cold", "warm"):
        program_store._MEMO.clear()
        programs = program_store.open_programs(learner, config, hp, key, str(tmp_path))
        results.append(programs.compile_all([2]))
        assert programs.notes == []
    assert (programs.hits, programs.misses) == (2, 0)
    for got_init, got_runs in results:
        state, want = got_init(key, hp), init_c(key, hp)
        assert _leaves_equal(state, want)
        for first in (0, 2):
            state, h = got_runs[2](state, hp, jnp.int32(first))
            want, h_want = runs[2](want, hp, jnp.int32(first))
            assert _leaves_equal((state, h), (want, h_want))
