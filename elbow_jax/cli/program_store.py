"""A store of exported training programs, so that a second ``train.py`` start skips the trace (issue 22).

JAX's persistent compilation cache skips XLA's compile of a program it has seen, not the Python trace and the
lowering that come before it, which are most of a warm start (0.9-4.2 s of 1.2-5.2 s, benchmarks/README.md). This
module keeps the lowered programs themselves: a learner's ``init(key, hparams)`` and its chunked
``run(state, hparams, first_episode, n_episodes)`` (one program per chunk length ``n_episodes``) are exported with
:func:`jax.export.export` and serialized to ``<cache_dir>/exported/<sha256>.jaxexp``; a later start with the same
key deserializes them and compiles :meth:`jax.export.Exported.call`, whose XLA compile then hits the persistent
cache. The learner is never traced on such a start (``make_train`` is not even called).

- **Flat programs.** ``jax.export`` serializes only pytree nodes registered for it, and the learners' states and
  hyperparameters are flax dataclasses and named tuples. So the exported functions take and return flat lists of
  leaves, and the entry keeps the input and output :class:`~jax.tree_util.PyTreeDef` itself (pickled: they refer
  to the classes by import path). The hyperparameters' treedef of the entry must equal the caller's.
- **The key** (:func:`program_key`) is everything that determines the program: the learner's name, ``repr`` of
  its ``Config``, the hyperparameters' treedef (static fields included) and every leaf's type (shape, dtype, weak
  type), the PRNG key's type, which program (``init`` or ``run`` and its chunk length), the jax and jaxlib versions,
  the backend and device kind, ``XLA_FLAGS``, the jax settings that change a trace (x64, the PRNG, the matmul
  precision, the promotion rules) and a hash of every file of the ``elbow_jax`` package, so that an edited
  checkout never loads a stale program. The entry stores the full key text too and is used only when it matches.
- **Determinism.** A start that misses exports, writes, then deserializes the bytes it wrote and compiles those,
  exactly as a later start that hits does: the first run and the second run execute the same program. (The
  exported program also gave the same bits as ``jax.jit`` of the learner's functions, the cache-off path: DQN and
  APG base, and train.py's APG rehab run, params and history byte-equal; tests/test_program_store.py checks it on a
  toy learner and train.py's tiny DQN.)
- **Failures.** An entry that is missing, unreadable, corrupt, of another format or whose key text differs is a
  miss (the entry is rebuilt and rewritten); a program that cannot be exported or written (say, a host callback in
  it, a read-only folder) is compiled the usual way, ``jax.jit`` of the learner's functions, with one line saying
  why. ``ELBOW_JAX_CACHE_DIR=''`` (the cache off) turns the store off: :func:`open_programs` returns ``None``;
  ``ELBOW_JAX_PROGRAM_STORE=0`` turns the store alone off (the compilation cache stays on).

Entries are written atomically (a temporary file in the same folder, then :func:`os.replace`) and never pruned;
tens to hundreds of kB a program (train.py's tiny test DQN, ``init`` + one ``run`` chunk: 94 kB; APG exo: 273 kB).
What a warm start still pays: reading the XLA executables back from the persistent cache (most of it, and growing
with the program), the lowering of ``Exported.call`` (parsing the stored module; on CPU it also triggers jax's
one-off LAPACK registration, which imports scipy: 0.17 CPU s) and the source hash (tens of ms).
"""

from __future__ import annotations

import concurrent.futures
import functools
import hashlib
import json
import os
import pickle
import tempfile
from pathlib import Path

FORMAT = 1
STORE_FOLDER = "exported"
SUFFIX = ".jaxexp"
STORE_SWITCH = "ELBOW_JAX_PROGRAM_STORE"  # "0": the store off, the compilation cache on
PACKAGE_ROOT = Path(__file__).resolve().parents[1]  # the elbow_jax folder
_TRACE_SETTINGS = ("jax_enable_x64", "jax_default_prng_impl", "jax_threefry_partitionable",
                   "jax_default_matmul_precision", "jax_numpy_dtype_promotion", "jax_numpy_rank_promotion")


@functools.lru_cache(maxsize=1)
def source_hash() -> str:
    """sha256 of every file of the ``elbow_jax`` package (relative path and bytes, sorted; caches left out)."""
    root = PACKAGE_ROOT
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts
                       and p.suffix not in (".pyc", ".pyo")):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


def _environment() -> dict:
    import jax
    import jaxlib

    device = jax.devices()[0]
    return {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "backend": jax.default_backend(),
            "device_kind": device.device_kind, "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "settings": {name: str(getattr(jax.config, name, None)) for name in _TRACE_SETTINGS},
            "source_sha256": source_hash()}


def program_key(learner_name: str, config, hp, key, program: str) -> str:
    """The key text of one program (``"init"`` or ``"run/<n_episodes>"``) of ``learner_name`` under ``config`` and
    hyperparameters shaped like ``hp`` for a PRNG key shaped like ``key``: a JSON string (its sha256 names the
    entry's file)."""
    import jax

    leaves, treedef = jax.tree.flatten(hp)
    return json.dumps({"format": FORMAT, "learner": learner_name, "config": repr(config), "program": program,
                       "hparams_tree": str(treedef), "hparams_leaves": [str(jax.typeof(x)) for x in leaves],
                       "key": str(jax.typeof(key)), **_environment()}, sort_keys=True)


def store_dir(cache_dir: str | os.PathLike) -> Path:
    """The store's folder beside the compilation cache: ``<cache_dir>/exported``."""
    return Path(cache_dir) / STORE_FOLDER


def entry_path(cache_dir, key_text: str) -> Path:
    return store_dir(cache_dir) / (hashlib.sha256(key_text.encode()).hexdigest() + SUFFIX)


def write_entry(path: Path, key_text: str, blob: bytes, in_tree, out_tree, out_avals) -> None:
    """Write one entry atomically (``OSError`` if the folder cannot be written). ``out_avals``: the outputs'
    ``(shape, dtype name, weak type)``, kept here because a deserialized ``Exported`` drops the weak types."""
    payload = pickle.dumps({"format": FORMAT, "key": key_text, "exported": blob, "in_tree": in_tree,
                            "out_tree": out_tree, "out_avals": out_avals}, protocol=pickle.HIGHEST_PROTOCOL)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            os.fchmod(fh.fileno(), 0o644)  # mkstemp's 0o600 would hide a shared cache's entries
            fh.write(payload)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_entry(path: Path, key_text: str) -> dict | None:
    """The entry at ``path`` (``exported``, ``in_tree``, ``out_tree``, ``out_avals``) if it is readable and made
    for ``key_text``, else ``None``: missing, corrupt, another format or another key, every one a miss."""
    try:
        with open(path, "rb") as fh:
            entry = pickle.load(fh)
        if entry["format"] != FORMAT or entry["key"] != key_text:
            return None
        return {k: entry[k] for k in ("exported", "in_tree", "out_tree", "out_avals")}
    except Exception:  # noqa: BLE001 -- a damaged or foreign file is a miss, whatever pickle makes of it
        return None


class Compiled:
    """One compiled program on flat leaves, called with pytrees and returning one: ``out_tree`` and ``out_avals``
    (``jax.ShapeDtypeStruct`` of each output leaf, weak types included) describe what it returns."""

    def __init__(self, compiled, out_tree, out_avals):
        self.compiled, self.out_tree, self.out_avals = compiled, out_tree, out_avals

    def __call__(self, *trees):
        import jax

        return jax.tree.unflatten(self.out_tree, self.compiled(*[x for t in trees for x in jax.tree.leaves(t)]))


_MEMO: dict = {}  # key text -> Compiled: a second run in one process reuses the compiled programs
_MEMO_SIZE = 16


def _avals(records) -> list:
    import jax
    import numpy as np

    return [jax.ShapeDtypeStruct(tuple(shape), np.dtype(dtype), weak_type=weak) for shape, dtype, weak in records]


class Programs:
    """The ``init`` and ``run`` programs of one learner, configuration and hyperparameter shapes, loaded from the
    store or exported into it (the module docstring). :meth:`init` and :meth:`run` return compiled callables with
    the signatures of ``jax.jit(init).lower(key, hp).compile()`` and of ``jax.jit(run, static_argnums=3)``'s for
    one chunk length (its first three arguments). ``hits``/``misses`` count the programs loaded and exported;
    ``notes`` holds the one-line reason of each program compiled the usual way instead."""

    def __init__(self, learner, config, hp, key, cache_dir):
        import jax

        self.learner, self.config, self.hp, self.key, self.cache_dir = learner, config, hp, key, cache_dir
        self.hp_leaves, self.hp_tree = jax.tree.flatten(hp)
        self.hits, self.misses, self.notes = 0, 0, []
        self._made = None
        self._init = None          # Compiled (or the jit path's executable) of init
        self._state = None         # (state treedef, state leaves' ShapeDtypeStructs)
        self._pending = None       # init's (key text, Exported, out_tree, out_avals), not compiled yet

    def _make_train(self):
        if self._made is None:
            self._made = self.learner.make_train(self.config)
        return self._made

    def _exported(self, program: str, key_text: str, fn, args):
        """``(Exported, out_tree, out_avals)`` of ``fn`` on flat ``args``: the store's entry, else exported, written
        and read back (a start that misses runs the bytes a later start loads)."""
        import jax
        from jax import export

        path = entry_path(self.cache_dir, key_text)
        entry = read_entry(path, key_text)
        if entry is not None and entry["in_tree"] == self.hp_tree:
            try:
                exported = export.deserialize(bytearray(entry["exported"]))
                out_avals = _avals(entry["out_avals"])
                if len(out_avals) == len(exported.out_avals) == entry["out_tree"].num_leaves:
                    self.hits += 1
                    return exported, entry["out_tree"], out_avals
            except Exception:  # noqa: BLE001 -- bytes jax cannot read back: rebuilt below
                pass
        box = {}

        def flat(*leaves):
            out_leaves, box["tree"] = jax.tree.flatten(fn(*leaves))
            box["avals"] = [(tuple(a.shape), a.dtype.name, bool(a.weak_type)) for a in map(jax.typeof, out_leaves)]
            return out_leaves

        blob = export.export(jax.jit(flat))(*args).serialize()
        write_entry(path, key_text, blob, self.hp_tree, box["tree"], box["avals"])
        self.misses += 1
        return export.deserialize(bytearray(blob)), box["tree"], _avals(box["avals"])

    def _prepare(self, program: str, fn, args):
        """``(key text, Compiled)`` from this process's memo, ``(key text, (Exported, out_tree, out_avals))`` to
        compile, or ``(key text, None)`` where the program cannot be exported or written (``notes`` says why)."""
        key_text = program_key(self.learner.name, self.config, self.hp, self.key, program)
        if key_text in _MEMO:
            return key_text, _MEMO[key_text]
        try:
            return key_text, self._exported(program, key_text, fn, args)
        except Exception as exc:  # noqa: BLE001 -- not exportable or not writable: the usual compile
            reason = (str(exc).splitlines() or [""])[0][:120]
            self.notes.append(f"{program}: {type(exc).__name__}: {reason}")
            return key_text, None

    def _finish(self, program: str, key_text: str, prepared, args, fallback):
        """``prepared`` compiled (``Exported.call``, its XLA compile a persistent-cache hit on a warm start);
        ``fallback()`` where that fails (``notes`` says why)."""
        import jax

        if isinstance(prepared, Compiled):
            return prepared
        exported, out_tree, out_avals = prepared
        try:
            compiled = Compiled(jax.jit(exported.call).lower(*args).compile(), out_tree, out_avals)
        except Exception as exc:  # noqa: BLE001 -- an exported program XLA refuses: the usual compile
            self.notes.append(f"{program}: {type(exc).__name__}: {(str(exc).splitlines() or [''])[0][:120]}")
            return fallback()
        if len(_MEMO) >= _MEMO_SIZE:
            _MEMO.pop(next(iter(_MEMO)))
        _MEMO[key_text] = compiled
        return compiled

    def _init_args(self):
        return (self.key, *self.hp_leaves)

    def _prepare_init(self):
        """Know the state's treedef and leaf shapes; keep init's program ready to compile (or compile the jit
        path's, where init cannot go through the store)."""
        import jax

        if self._state is not None:
            return
        hp_tree = self.hp_tree

        def init_flat(key, *leaves):
            return self._make_train()[1](key, jax.tree.unflatten(hp_tree, leaves))

        key_text, prepared = self._prepare("init", init_flat, self._init_args())
        if prepared is None:
            self._init = self._jit_init()
            avals, tree = jax.tree.flatten(jax.eval_shape(self._make_train()[1], self.key, self.hp))
            self._state = (tree, avals)
            return
        self._state = (prepared.out_tree, prepared.out_avals) if isinstance(prepared, Compiled) else prepared[1:]
        self._pending = (key_text, prepared)

    def _jit_init(self):
        import jax

        return jax.jit(self._make_train()[1]).lower(self.key, self.hp).compile()

    def _compile_init(self):
        if self._init is None:
            key_text, prepared = self._pending
            self._init = self._finish("init", key_text, prepared, self._init_args(), self._jit_init)
        return self._init

    def init(self):
        """``init`` compiled: ``init_c(key, hp) -> state``."""
        self._prepare_init()
        return self._compile_init()

    def run(self, n_episodes: int):
        """``run`` compiled for chunks of ``n_episodes``: ``run_c(state, hp, first_episode) -> (state, history)``."""
        import jax
        import jax.numpy as jnp

        self._prepare_init()
        state_tree, state_avals = self._state
        hp_tree, n_state = self.hp_tree, len(state_avals)

        def run_flat(*leaves):
            state = jax.tree.unflatten(state_tree, leaves[:n_state])
            return self._make_train()[2](state, jax.tree.unflatten(hp_tree, leaves[n_state:-1]), leaves[-1],
                                         n_episodes)

        def fallback():
            state = jax.tree.unflatten(state_tree, state_avals)
            return jax.jit(self._make_train()[2], static_argnums=3).lower(state, self.hp, jnp.int32(0),
                                                                       n_episodes).compile()

        args = (*state_avals, *self.hp_leaves, jnp.int32(0))
        key_text, prepared = self._prepare(f"run/{n_episodes}", run_flat, args)
        if prepared is None:
            return fallback()
        return self._finish(f"run/{n_episodes}", key_text, prepared, args, fallback)

    def compile_all(self, sizes=()):
        """``(init compiled, {n: run compiled})`` for the chunk lengths ``sizes``: ``init``'s XLA compile runs in a
        thread (XLA releases the GIL) while the ``run`` programs are loaded or exported and compiled (what
        ``train.py`` did before the store, and the same executables as one after the other)."""
        self._prepare_init()
        if not sizes:
            return self._compile_init(), {}
        with concurrent.futures.ThreadPoolExecutor(1) as pool:
            init_future = pool.submit(self._compile_init)
            compiled = {n: self.run(n) for n in sorted(set(sizes))}
            return init_future.result(), compiled


def open_programs(learner, config, hp, key, cache_dir) -> Programs | None:
    """The store's :class:`Programs` for this run, or ``None`` when the compilation cache is off (``cache_dir``
    ``None`` or empty: ``ELBOW_JAX_CACHE_DIR=''``) or the store alone is (``ELBOW_JAX_PROGRAM_STORE=0``)."""
    if not cache_dir or os.environ.get(STORE_SWITCH, "1") == "0":
        return None
    return Programs(learner, config, hp, key, cache_dir)


def describe(programs: Programs | None) -> str:
    """A few words for train.py's "compiled in" line: the store off, or its programs loaded and exported, and
    those compiled the usual way with the reason."""
    if programs is None:
        return "program store off"
    words = f"programs {programs.hits} loaded, {programs.misses} exported"
    if programs.notes:
        words += f"; compiled the usual way: {'; '.join(programs.notes)[:200]}"
    return words


__all__ = ["FORMAT", "Compiled", "Programs", "describe", "open_programs", "program_key", "read_entry",
           "source_hash", "store_dir", "write_entry"]
