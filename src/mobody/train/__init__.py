"""The training engine shared by every offline algorithm.

Source and target buffers live on device; every step samples the algorithm's `draws` (e.g. 128
source + 128 target rows) inside one jitted `lax.scan` over `chunk` steps (`mobody.chunks`), so a
chunk is one dispatch and one host sync. Between chunks: a finiteness check (NaN guard),
evaluation in the **target** domain (vectorised envs, jitted deterministic policy), a metrics line
and an orbax checkpoint.

Modules, each with one job:

- `config`: `TrainConfig`, the `--preset`s, configs to and from JSON;
- `datasets`: which rows a run trains on, what config.json records of them;
- `rundir`: the run directory's files, reading them back, `fresh_run_dir`;
- `owned`: what in a run directory mobody wrote, checked at every depth (`survey`, `remove_owned`);
- `loggers`: TensorBoard / W&B;
- `run`: `Run`, one run from start or checkpoint to `result.json`;
- `group`: `SeedGroup`, runs that differ in their seed as one vmapped program.
"""

from mobody.checks import from_dict  # its home is mobody.checks (layer 0); here for the run engine's users
from mobody.chunks import (
    BUFFER_FIELDS,
    all_finite,
    buffers_from,
    episode_policy,
    make_chunk,
    make_step,
    periodic_in_blocks,
    windows_at,
)
from mobody.train.config import PRESETS, Preset, TrainConfig, given_over, to_jsonable
from mobody.train.datasets import describe_datasets, has_latent_model, run_datasets
from mobody.train.group import SeedGroup
from mobody.train.loggers import check_logger
from mobody.train.run import Run, RunResult, TrainingDiverged
from mobody.train.rundir import (
    RUN_LOCK,
    check_run_dir,
    deferred_interrupt,
    fresh_run_dir,
    read_metrics,
    read_run_config,
    saved_run,
)

__all__ = [
    "BUFFER_FIELDS",
    "PRESETS",
    "RUN_LOCK",
    "Preset",
    "Run",
    "RunResult",
    "SeedGroup",
    "TrainConfig",
    "TrainingDiverged",
    "all_finite",
    "buffers_from",
    "check_logger",
    "check_run_dir",
    "deferred_interrupt",
    "describe_datasets",
    "episode_policy",
    "fresh_run_dir",
    "from_dict",
    "given_over",
    "has_latent_model",
    "make_chunk",
    "make_step",
    "periodic_in_blocks",
    "read_metrics",
    "read_run_config",
    "run_datasets",
    "saved_run",
    "to_jsonable",
    "windows_at",
]
