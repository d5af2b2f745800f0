"""How a grid trains its cells: the options every cell shares (`GridOptions`), and each cell's
resolved configs: its algorithm's Config (the grid's `--set` items and the cell's sweep point,
read by `mobody.bench.settings`, then the preset, the task's defaults and the per-seed model
seeds) and its TrainConfig.
"""

from __future__ import annotations

import dataclasses

from mobody.algos.registry import ALGORITHMS
from mobody.bench.grid import Cell
from mobody.bench.settings import parse_settings
from mobody.errors import MobodyError
from mobody.train import PRESETS, TrainConfig, has_latent_model


@dataclasses.dataclass(frozen=True)
class GridOptions:
    """How every cell of a grid is trained (the parts of `mobody train` a grid fixes)."""

    preset: str = "default"
    """Training preset of `mobody train` (default or smoke)."""
    data_preset: str = "medium"
    """Datasets built for a task that has none (medium, quick or smoke)."""
    data: str | None = None
    """Dataset pair in the store: `NAME` for every task, or `TASK=NAME` items (and at most one
    bare `NAME` for the other tasks), comma-separated (`data_for`); a task with none reads its
    imported pair if present, else data_preset's. Kept in a canonical spelling. A task the grid
    does not run may be named (a campaign runs one task at a time with one grid's options)."""
    settings: tuple[str, ...] = ()
    """`algo.option=value` items for that algorithm's cells (`parse_settings`)."""
    per_seed_models: bool = False
    """Each seed trains its own pretrained models (dynamics, CVAEs, critics): every `*_seed`
    field of a cell's config is set to its seed (the paper's protocol); else all seeds of a task
    share one."""
    train: tuple[tuple[str, object], ...] | dict = ()
    """The TrainConfig fields every cell sets over its preset's (`mobody bench run --steps ...`;
    a dict is stored as its sorted items), checked by TrainConfig's own rules. A cell's seed and
    target rows are its own; `LATENT_MODEL_FIELDS` apply to the cells with MOBODY's latent model
    only."""

    def __post_init__(self) -> None:
        given = dict(self.train)
        fields = {f.name for f in dataclasses.fields(TrainConfig)} - set(CELL_TRAIN_FIELDS)
        unknown = sorted(set(given) - fields)
        if unknown:
            shown = ", ".join(sorted(fields))
            raise MobodyError(f"a grid does not set {', '.join(unknown)} for every cell (it sets {shown})")
        if self.preset not in PRESETS:
            raise MobodyError(f"unknown preset {self.preset!r}; choose from {', '.join(PRESETS)}")
        PRESETS[self.preset].train_config(**given)  # its checks, once for every cell
        object.__setattr__(self, "train", tuple(sorted(given.items())))
        if self.data is not None:
            object.__setattr__(self, "data", _canonical_data(self.data))

    def data_for(self, task: str) -> str | None:
        """The dataset pair name `data` gives `task` (None: the default pair)."""
        default, named = _parse_data(self.data) if self.data is not None else (None, {})
        return named.get(task, default)


def _parse_data(data: str) -> tuple[str | None, dict[str, str]]:
    """(the name for every other task, {task: name}) of a `--data` value, each checked."""
    from mobody.data.store import check_name
    from mobody.envs import get_task

    default, named = None, {}
    items = [item.strip() for item in data.split(",")]
    if not all(items):
        raise MobodyError(f"--data {data!r}: an empty item; give NAME or TASK=NAME items, comma-separated")
    for item in items:
        task, equals, name = item.rpartition("=")
        if equals and not task.strip():
            raise MobodyError(f"--data {data!r}: {item!r} names no task; give TASK=NAME")
        if not equals:
            if default is not None:
                raise MobodyError(f"--data {data!r}: two names for every task ({default}, {name}); give one")
            default = check_name(name)
            continue
        task = get_task(task.strip()).name
        if task in named:
            raise MobodyError(f"--data {data!r}: two names for {task}")
        named[task] = check_name(name.strip())
    return default, named


def _canonical_data(data: str) -> str:
    """One spelling per meaning (a single name stays as given): the bare name first, then the
    tasks' sorted by task name."""
    default, named = _parse_data(data)
    items = ([default] if default is not None else []) + [f"{t}={n}" for t, n in sorted(named.items())]
    return ",".join(items)


CELL_TRAIN_FIELDS = ("seed", "target_rows")
"""TrainConfig fields each cell sets itself (`Cell.seed`, `Cell.target_rows`)."""


def check_settings(settings: tuple[str, ...], algos: list[str]) -> None:
    """Refuse an item given twice, or naming no algorithm, or an option its algorithm's Config
    lacks. An algorithm the grid does not run may be named: its items are checked and unused (a
    campaign runs its algorithms in several calls with one grid's options, which grid.json keeps)."""
    seen: dict[str, str] = {}
    for item in settings:
        key = item.partition("=")[0]
        option = key.replace("_", "-")
        if option in seen:
            raise MobodyError(f"--set gives {key} twice ({seen[option]!r} and {item!r}): keep one")
        seen[option] = item
        head = key.split(".", 1)[0]
        if "." not in key or head not in ALGORITHMS:
            raise MobodyError(
                f"--set {item!r}: expected ALGO.OPTION=VALUE with ALGO an algorithm (this grid runs"
                f" {', '.join(algos)}), e.g. mobody.dynamics.max-epochs=2"
            )
    for head in dict.fromkeys(item.split(".", 1)[0] for item in settings):
        if head not in algos:  # the grid's own are parsed where their configs are resolved
            parse_settings(head, settings)


def cell_configs(algos: list[str], options: GridOptions) -> dict[str, object]:
    """Each algorithm's resolved Config for this grid (settings applied, then the preset)."""
    check_settings(options.settings, algos)
    preset = PRESETS[options.preset]
    return {a: preset.algo_config(ALGORITHMS[a], parse_settings(a, options.settings)) for a in algos}


def model_seeded(config, seed: int):
    """`config` with every `*_seed` field (the seed of a pretrained artifact: MOBODY's and MOPO's
    `dynamics_seed`, BOSA's `cvae_seed`, REAG's `returns_seed`) set to `seed`."""
    changes = {f.name: seed for f in dataclasses.fields(config) if f.name.endswith("_seed")}
    return dataclasses.replace(config, **changes)


def configs_of(cells: list[Cell], options: GridOptions):
    """cell -> its resolved Config: the grid's `--set` items and the cell's sweep point parsed on
    the algorithm's Config (every point validated here, before anything runs), then the preset,
    the task's defaults (`for_task`) and the per-seed model seeds. A sweep may not also `--set`
    the option it sweeps."""
    algos = list(dict.fromkeys(c.algo for c in cells))
    check_settings(options.settings, algos)
    preset = PRESETS[options.preset]
    resolved = {}
    for cell in cells:
        key = (cell.algo, cell.variant)
        if key in resolved:
            continue
        own = (i for i in options.settings if i.startswith(f"{cell.algo}."))
        fixed = {i.partition("=")[0].replace("_", "-") for i in own}
        swept = {i.partition("=")[0] for i in cell.settings()}
        if fixed & swept:
            raise MobodyError(f"--set and --sweep both give {', '.join(sorted(fixed & swept))}")
        settings = options.settings + cell.settings()
        resolved[key] = preset.algo_config(ALGORITHMS[cell.algo], parse_settings(cell.algo, settings))

    def config_of(cell: Cell):
        # the task's defaults too (REAG's episode length), as the run resolves them, so the
        # artifacts trained before the cells start have the keys the cells look up
        config = ALGORITHMS[cell.algo].for_task(resolved[(cell.algo, cell.variant)], cell.task)
        return model_seeded(config, cell.seed) if options.per_seed_models else config

    return config_of


LATENT_MODEL_FIELDS = ("model_mse_transitions", "model_value_horizon")
"""TrainConfig fields that measure MOBODY's latent model: a grid gives them to its cells that have one."""


def train_config(cell: Cell, options: GridOptions, config):
    """A cell's TrainConfig (`config`: its algorithm's resolved Config)."""
    given = dict(options.train)
    if not has_latent_model(ALGORITHMS[cell.algo], config):  # the MSE and value are of that model
        for name in LATENT_MODEL_FIELDS:
            given.pop(name, None)
    if cell.target_rows:
        given["target_rows"] = cell.target_rows
    return PRESETS[options.preset].train_config(seed=cell.seed, **given)
