"""A hyperparameter grid of runs of any learner as one compiled, vmapped, sharded call per batch.

    python sweep.py --alpha 1,10 --n-actions 11,21 --seeds 4
    python sweep.py --agent sac --alpha 1,10 --lr 3e-4,1e-3 --episodes 100
    python sweep.py --resume runs/sweep-...        # complete an interrupted sweep
    python sweep.py --ray auto --alpha 1,10,100    # the same grid on a Ray cluster

The steps of a sweep, one module each:

- :mod:`.grid`: the learner's sweepable (traced) settings, the Cartesian grid
  times seeds, each run's ``HParams``, and :class:`SweepSpec`;
- :mod:`.plan`: memory per run, the memory budget, batches and padding;
- :mod:`.execute`: the compiled programs (vmapped over the ``HParams`` leaves
  the grid varies), sharding over devices, chunks of episodes, checkpoints;
- backends: :mod:`.local` (:func:`run_sweep`, this process's devices),
  :mod:`.processes` (a worker process per core, ``--workers N``) and
  :mod:`.ray_backend` (one Ray task per batch on a cluster), the last two
  training each batch with :mod:`.worker`;
- :mod:`.results`: a row per run, the summary per setting, files and figures;
- :mod:`.flags` (the learner's settings as flags, parsed into a
  :class:`SweepSpec`) and :mod:`.cli`: the command line (its docstring
  documents flags, the run folder and starting a Ray cluster).
"""

from elbow_jax.cli.sweep.grid import (DEFAULT_LEARNER, SETTINGS, SweepSpec, default_chunk, default_settings,  # noqa: F401
                                  expand_grid, full_grid, grid_points, point_hparams, run_config, settings,
                                  stack_hparams, varied_settings)
from elbow_jax.cli.sweep.plan import memory_budget, memory_per_run, n_params, padded_size, plan_batches  # noqa: F401
from elbow_jax.cli.sweep.results import (BEST_METRICS, FINAL_METRICS, HISTORY_KEYS, METRICS, SweepResult,  # noqa: F401
                                     best_point, format_table, param_arrays, read_csv, summarize, write_outputs,
                                     write_results_csv)
from elbow_jax.cli.sweep.execute import MESH_AXIS, CompileCounter, HParamsSplit, _programs, grid_split  # noqa: F401
from elbow_jax.cli.sweep.local import run_sweep  # noqa: F401
from elbow_jax.cli.sweep.cli import FORMAT, UsageError, build_parser, enable_compilation_cache, main  # noqa: F401

__all__ = ["SETTINGS", "METRICS", "FINAL_METRICS", "BEST_METRICS", "HISTORY_KEYS", "SweepSpec", "SweepResult",
           "CompileCounter", "settings", "default_settings", "HParamsSplit", "grid_split", "full_grid", "grid_points",
           "expand_grid", "varied_settings", "stack_hparams", "memory_per_run", "memory_budget", "plan_batches",
           "padded_size", "default_chunk", "run_sweep", "enable_compilation_cache", "summarize", "best_point",
           "format_table", "write_outputs", "read_csv", "main"]
