"""Which dataset pair a training run trains on: one rule, for `mobody train`, the grid
(`mobody bench run`) and `mobody dynamics`.

The rule (`training_pair`): a run trains on the pair `--data NAME` names; without a name, on the
task's imported pair when the store has one, else on its data preset's pair of data seed
`DATA_SEED` (0): `<preset>-s0`, built when missing. A run's seed changes its initialisation,
sampling and evaluation, never its data, so the seeds of one task share one dataset, as the paper's
protocol does (3 seeds on the same D4RL / ODRL files). Data made with another seed
(`mobody data make TASK --preset P --seed S`) is trained on by its name (`--data P-sS`).

A resumed run trains on the pair its own config.json names (`datasets_named`).
"""

from __future__ import annotations

import logging
from pathlib import Path

from mobody.data import store
from mobody.data.dataset import Dataset
from mobody.data.hdf5 import load_hdf5
from mobody.data.make import PRESETS, Reporter, make_datasets
from mobody.data.stored import collected_in_order
from mobody.envs import get_task
from mobody.errors import MobodyError

DATA_SEED = 0
"""The seed of the data every run trains on unless it names a pair: a run's own seed is not it."""


log = logging.getLogger(__name__)


def training_pair(
    task: str, data_preset: str = "medium", *, name: str | None = None, reporter: Reporter | None = None
) -> dict[str, Dataset]:
    """The source and target datasets a fresh training run of `task` trains on, whatever its
    seed: the pair `name` from the store if given (e.g. "imported", "medium-s3"), else the
    task's imported pair if present, else `data_preset`'s pair of `DATA_SEED` (built when
    missing)."""
    if name is not None:
        return _stored(task, name)
    for candidate in ("imported", f"{data_preset}-s{DATA_SEED}"):
        if _in_store(task, candidate):
            return _stored(task, candidate)
    return _build(task, data_preset, DATA_SEED, reporter)


def datasets_named(task: str, name: str, reporter: Reporter | None = None) -> dict[str, Dataset]:
    """The dataset pair `name` of `task` (what a run recorded): from the store, or, for a local
    build's name (`<preset>-s<seed>`) missing here (a fresh Ray worker), built again: the build
    is deterministic, so the checksums a resumed run checks still match."""
    preset, _, seed = name.rpartition("-s")
    if preset in PRESETS and seed.isdigit() and not _paths(task, name)[1].exists():
        return _build(task, preset, int(seed), reporter)
    return _stored(task, name)


def _paths(task: str, name: str) -> tuple[Path, Path]:
    spec = get_task(task)
    source = store.dataset_path(spec.name, spec.robot, "source", name)
    return source, store.dataset_path(spec.name, spec.robot, "target", name)


def _in_store(task: str, name: str) -> bool:
    return all(path.exists() for path in _paths(task, name))


def _stored(task: str, name: str) -> dict[str, Dataset]:
    spec = get_task(task)
    if not _in_store(task, name):
        raise MobodyError(
            f"no dataset pair named {name!r} for {spec.name} in the store"
            " (`mobody data list` shows what is there)"
        )
    source_path, target_path = _paths(task, name)
    source = load_hdf5(source_path, task=spec.name, domain="source")
    target = load_hdf5(target_path, task=spec.name, domain="target")
    for domain, dataset in (("source", source), ("target", target)):
        if not collected_in_order(dataset.metadata):
            log.warning(
                "the %s data of pair %r of %s was collected in the order its episodes finished"
                " (mobody before 2026-12-24), which favours short episodes, so its level is low:"
                " `mobody data make` collects it again from the same behaviour policy",
                domain, name, spec.name,
            )  # fmt: skip
    return _with_paths(source, source_path, target, target_path)


def _build(task: str, preset: str, seed: int, reporter: Reporter | None) -> dict[str, Dataset]:
    made = make_datasets(get_task(task).name, preset, seed, reporter=reporter)
    return _with_paths(made.source, made.source_path, made.target, made.target_path)


def _with_paths(source: Dataset, source_path: Path, target: Dataset, target_path: Path) -> dict[str, Dataset]:
    source.metadata["path"], target.metadata["path"] = str(source_path), str(target_path)
    return {"source": source, "target": target}
