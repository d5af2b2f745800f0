"""`mobody data`: build, import, list, inspect and validate datasets."""

from __future__ import annotations

import dataclasses
import json
from typing import Annotated, Union

import numpy as np
import tyro
from rich.console import Console
from rich.table import Table
from rich.text import Text

from mobody.checks import MAX_EPISODES, check_seed
from mobody.cli.common import console, err_console, fmt, subcommand
from mobody.errors import MobodyError


@dataclasses.dataclass(frozen=True)
class DataMake:
    """Build a task's source and target datasets locally: train SAC behaviour policies, collect."""

    task: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="TASK")]
    """The task, e.g. hopper-friction-0.5 (`mobody envs list`)."""
    preset: str = "medium"
    """medium (1M source / 5k target, policies at D4RL/ODRL medium level), demo (medium policies,
    50k source rows), quick (small, minutes) or smoke (random behaviour, for tests)."""
    seed: int = 0
    """Seed of training and collection: same seed, same dataset."""
    source_size: int | None = None
    """Source transitions (default: the preset's)."""
    target_size: int | None = None
    """Target transitions (default: the preset's)."""
    source_steps: int | None = None
    """Step budget of the source behaviour policy's training (default: the preset's)."""
    target_steps: int | None = None
    """Step budget of the target behaviour policy's training (default: the preset's)."""
    source_continue_steps: int | None = None
    """Train a source behaviour policy that ended its budget outside its band on for up to this
    many more env steps toward the band: its training goes on from the checkpoint kept beside
    it, as if its budget had been that much larger (resumable; the policy and data get names of
    their own)."""
    target_continue_steps: int | None = None
    """The same for the target behaviour policy."""
    source_eval_every: int | None = None
    """Evaluate the source behaviour policy every this many env steps, a multiple of 1,000
    (default: the preset's, 5,000): more often catches a policy that jumps across its band
    between two evaluations. The policy and data get names of their own."""
    target_eval_every: int | None = None
    """The same for the target behaviour policy."""
    confirm_episodes: int | None = None
    """Episodes of the confirmation that a behaviour policy's evaluation reaching its band gets
    before it is chosen (both domains; default: the preset's, 100; 0: none, as mobody chose its
    policies before 2026-12-22, when a lucky 5-episode evaluation of a noisy policy could stop its
    training far below the band). Another value names other policies and data."""
    warm_start: bool | None = None
    """Start the target behaviour policy from the source one (default: the preset's; medium and
    quick do, smoke does not)."""
    force: bool = False
    """Rebuild even if the datasets or policies are in the store."""

    def make_config(self):
        """The preset's MakeConfig with the options given here (validated before anything runs)."""
        from mobody.data.make import PRESETS

        if self.preset not in PRESETS:
            raise MobodyError(f"unknown preset {self.preset!r}; choose from {', '.join(PRESETS)}")
        config = PRESETS[self.preset]
        counts = ("source_size", "target_size", "source_steps", "target_steps")
        counts += ("source_continue_steps", "target_continue_steps", "source_eval_every", "target_eval_every")
        given = {name: getattr(self, name) for name in counts if getattr(self, name) is not None}
        bad = [f"--{name.replace('_', '-')} {value}" for name, value in given.items() if value < 1]
        if bad:
            raise MobodyError(f"sizes and step budgets must be at least 1 ({', '.join(bad)})")
        if self.confirm_episodes is not None and not 0 <= self.confirm_episodes <= MAX_EPISODES:
            raise MobodyError(
                f"--confirm-episodes must be in [0, {MAX_EPISODES:,}], not {self.confirm_episodes}"
            )
        for domain in ("source", "target"):
            every, chunk = getattr(self, f"{domain}_eval_every"), getattr(config, f"{domain}_training").chunk
            if every is not None and every % chunk:
                raise MobodyError(
                    f"--{domain}-eval-every {every}: give a multiple of {chunk} (an update chunk's steps)"
                )
        overrides = {}
        for name in ("source_size", "target_size"):
            if getattr(self, name) is not None:
                overrides[name] = getattr(self, name)
        for domain in ("source", "target"):
            training = getattr(config, f"{domain}_training")
            changes = {"max_env_steps": getattr(self, f"{domain}_steps")}
            changes["eval_every"] = getattr(self, f"{domain}_eval_every")
            changes["continue_steps"] = getattr(self, f"{domain}_continue_steps")
            changes["confirm_episodes"] = self.confirm_episodes
            changes = {key: value for key, value in changes.items() if value is not None}
            if changes:
                overrides[f"{domain}_training"] = dataclasses.replace(training, **changes)
        if self.warm_start is not None:
            overrides["warm_start"] = self.warm_start
        return dataclasses.replace(config, **overrides)

    def run(self) -> int:
        from mobody import envs
        from mobody.data.make import make_datasets
        from mobody.data.store import pair_name
        from mobody.data.summary import LEVEL_SE, behaviour_level, data_level, level_text
        from mobody.progress import phase_bars

        check_seed(self.seed)
        task = envs.get_task(self.task)
        config = self.make_config()
        with phase_bars(err_console) as reporter:
            made = make_datasets(
                task.name, self.preset, self.seed, config=config, force=self.force, reporter=reporter
            )
        for domain, path, dataset in (
            ("source", made.source_path, made.source),
            ("target", made.target_path, made.target),
        ):
            behavior = dataset.metadata.get("behavior", {})
            console.print(
                f"{domain}: {len(dataset)} transitions -> {path}\n"
                f"  behaviour policy return {behavior.get('return', float('nan')):.1f}"
                f" (normalized {behavior.get('normalized_score', float('nan')):.1f},"
                f" {'in' if behavior.get('in_band') else 'outside'} the medium band),"
                f" trained {behavior.get('trained_env_steps', 0)} env steps"
                f" in {behavior.get('training_seconds', 0):.0f} s",
                highlight=False,
            )
            level = data_level(dataset)
            if "data_at_level" in level:
                console.print(f"  the data: {level_text(level)}", highlight=False)
                if not level["data_at_level"]:
                    low, high = level["band"]
                    err_console.print(
                        f"[bold yellow]warning:[/] the {domain} data's episodes are not at the level"
                        f" asked for: {level_text(level)}, more than {LEVEL_SE:g} standard errors from the"
                        f" band [{low:.1f}, {high:.1f}] its behaviour policy was chosen for (an"
                        " evaluation of a few episodes of a noisy policy can be lucky: a larger"
                        " --confirm-episodes, or --force to rebuild)",
                        highlight=False,
                        markup=True,
                    )
            if behavior and not behavior.get("in_band", True):
                err_console.print(
                    f"[bold yellow]warning:[/] the {domain} data's {behaviour_level(dataset.metadata)};"
                    " it is not the level asked for (the closest checkpoint was kept)."
                    f" --{domain}-continue-steps N trains this policy on toward the band (resumable; the"
                    f" data gets a name of its own), from its training{_kept_training(behavior)}.",
                    highlight=False,
                    markup=True,
                )
        console.print(f"built: {', '.join(made.built) or 'nothing (all in the store; --force rebuilds)'}")
        name = pair_name(made.target_path)
        if name != f"{self.preset}-s{self.seed}":
            console.print(
                f"dataset pair {name} (not the preset's own settings): train on it with --data {name}",
                highlight=False,
            )
        return 0


def _kept_training(behavior: dict) -> str:
    """Where the SAC training of a policy outside its band is kept, and its size (a continued
    policy's may be the one of the policy it continues); '' when none is."""
    from mobody.data.store import data_dir
    from mobody.model_files import Checkpoint

    policies = data_dir() / "policies"
    for name in (behavior.get("policy_file"), behavior.get("continued_from")):
        for kept in (Checkpoint.beside(policies / name), policies / f"{name}.fresh.partial") if name else ():
            if kept.is_file():
                return f" kept at {kept} ({kept.stat().st_size / 1e6:.0f} MB: delete it to free the space)"
    return ": none is kept, so from the policy with a fresh replay buffer"


@dataclasses.dataclass(frozen=True)
class DataImport:
    """Import a D4RL or ODRL HDF5 file, or a Minari dataset, into the store (validated, boundaries
    repaired, report shown)."""

    file: Annotated[tyro.conf.Positional[str | None], tyro.conf.arg(metavar="FILE")] = None
    """The HDF5 file (or give --minari)."""
    task: str = ""
    """Task the data is for (checks dims; names the store entry)."""
    domain: str = ""
    """source or target."""
    layout: str = "auto"
    """auto, d4rl (has next_observations), odrl (no next_observations) or mobody."""
    name: str = "imported"
    """Name of the store entry."""
    max_episode_steps: int | None = None
    """Episode length used to infer time limits when the file has no timeouts; by default the
    task's D4RL/ODRL episode length (pen 100, door 200, locomotion 1000)."""
    force: bool = False
    """Replace a store entry of this name that an earlier import wrote."""
    minari: str | None = None
    """A Minari dataset id to import instead of a file (local, or downloaded where Minari can;
    needs the minari extra)."""
    clip_actions: bool = False
    """Clip actions into [-1, 1] instead of refusing rows outside (D4RL's unclipped Adroit files,
    e.g. pen-cloned, go beyond them); the report says how many rows changed."""

    def run(self) -> int:
        import json

        from mobody import envs
        from mobody.data import load_hdf5, load_minari, save_hdf5, store

        if (self.file is None) == (self.minari is None):
            raise MobodyError("give a FILE or --minari DATASET_ID (one of them)")
        if not self.task or not self.domain:
            raise MobodyError("--task and --domain are required")
        task = envs.get_task(self.task)
        if self.domain not in envs.DOMAINS:
            raise MobodyError(f"--domain must be source or target, not {self.domain!r}")
        if self.max_episode_steps is not None:
            if self.minari is not None:
                raise MobodyError("--max-episode-steps is for HDF5 files; a Minari dataset marks its ends")
            if self.max_episode_steps < 1:
                raise MobodyError(f"--max-episode-steps must be at least 1, not {self.max_episode_steps}")
        store.check_name(self.name)
        if store.MADE_NAME_PATTERN.fullmatch(self.name):
            raise MobodyError(
                f"--name {self.name}: names of the form PRESET-sSEED are those `mobody data make` gives;"
                " choose another name"
            )
        path = store.dataset_path(task.name, task.robot, self.domain, self.name)
        self._check_replaceable(path)  # before the (long) load: a refused import reads nothing
        if self.minari is not None:
            dataset = load_minari(self.minari, task.name, self.domain, self.clip_actions)
        else:
            dataset = load_hdf5(
                self.file,
                self.layout,
                task=task.name,
                domain=self.domain,
                max_episode_steps=self.max_episode_steps,
                clip_actions=self.clip_actions,
            )
        if len(dataset) < MIN_IMPORT_ROWS:
            raise MobodyError(
                f"{self.file or self.minari}: {len(dataset)} transition(s); a dataset a run trains on"
                f" needs at least {MIN_IMPORT_ROWS}"
            )
        dataset.metadata["dataset_name"] = self.name
        with store.entry_lock(path):
            self._check_replaceable(path)
            save_hdf5(dataset, path)
        console.print(f"imported {len(dataset)} transitions -> {path}", highlight=False)
        console.print(json.dumps(dataset.metadata.get("import", {}), indent=2))
        return 0

    def _check_replaceable(self, path) -> None:
        if not path.exists():
            return
        if not self.force:
            raise MobodyError(f"{path} exists; pass --force to replace it, or choose another --name")
        if _origin(path) not in ("imported", "minari"):
            raise MobodyError(
                f"{path} was not written by `mobody data import`; --force only replaces imports"
            )


MIN_IMPORT_ROWS = 10
"""The fewest transitions an import may hold (`mobody.train.datasets.MIN_DRAW_ROWS`: a run draws
its batches from them)."""


@dataclasses.dataclass(frozen=True)
class DataExport:
    """Export a dataset of the store (or a mobody HDF5 file) as a local Minari dataset."""

    dataset: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="DATASET")]
    """A store name (`mobody data list`: medium-s0, imported, ...) or a mobody HDF5 file."""
    task: str
    """Task of the dataset."""
    domain: str
    """source or target."""
    minari: str
    """The Minari dataset id to write, e.g. mobody/hopper-friction-medium-v0 (an id that exists
    locally is refused; Minari ids take no '.' in their name)."""
    description: str | None = None
    """The Minari dataset's description."""

    def run(self) -> int:
        from pathlib import Path

        from mobody import envs
        from mobody.data import load_hdf5, store
        from mobody.data.minari import save_minari

        task = envs.get_task(self.task)
        if self.domain not in envs.DOMAINS:
            raise MobodyError(f"--domain must be source or target, not {self.domain!r}")
        path = Path(self.dataset)
        if not path.is_file():
            path = store.dataset_path(task.name, task.robot, self.domain, store.check_name(self.dataset))
            if not path.is_file():
                raise MobodyError(
                    f"no {self.domain} dataset {self.dataset!r} for {task.name} (`mobody data list`)"
                )
        dataset = load_hdf5(path, "mobody", task=task.name, domain=self.domain)
        written = save_minari(dataset, self.minari, task.name, self.domain, self.description)
        console.print(
            f"exported {len(dataset)} transitions ({written.total_episodes} episodes) of {path}"
            f" as the Minari dataset {self.minari}",
            highlight=False,
        )
        return 0


def _origin(path) -> str | None:
    """The `origin` a store file's metadata records (made, imported), or None if unreadable."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return json.loads(f.attrs.get("mobody_metadata", "{}")).get("origin")
    except (OSError, ValueError, AttributeError):
        return None


@dataclasses.dataclass(frozen=True)
class DataList:
    """List the datasets in the store ($MOBODY_DATA, default ~/.cache/mobody)."""

    def run(self) -> int:
        import h5py

        from mobody.data import store
        from mobody.data.stored import collected_in_order

        root = store.data_dir() / "datasets"
        files = sorted(root.glob("*/*.hdf5")) if root.exists() else []
        if not files:
            console.print(f"no datasets in {root}; build some with `mobody data make TASK --preset quick`")
            return 0
        table = Table(title=f"datasets in {root}")
        columns = ("owner", "file", "size", "origin", "behaviour return", "normalized", "band", "the data")
        for column in columns:
            table.add_column(column, no_wrap=column != "the data")
        for path in files:
            try:
                with h5py.File(path, "r") as f:
                    meta = json.loads(f.attrs.get("mobody_metadata", "{}"))
            except OSError:
                meta = {"origin": "unreadable"}
            behavior = meta.get("behavior", {})
            origin = meta.get("origin", "?")
            if not collected_in_order(meta):
                origin = "[bold yellow]made, old episode order[/]"  # `data make` collects it again
            table.add_row(
                path.parent.name,
                path.name,
                str(meta.get("size", "?")),
                origin,
                f"{behavior['return']:.1f}" if "return" in behavior else "-",
                f"{behavior['normalized_score']:.1f}" if "normalized_score" in behavior else "-",
                ("in" if behavior["in_band"] else "[bold yellow]MISSED[/]") if "in_band" in behavior else "-",
                _data_level_cell(meta.get("data_level")),
            )
        Console(width=max(console.width, 160)).print(table)
        return 0


def _data_level_cell(level) -> str:
    """`data list`'s cell for the level a build recorded of its own rows ('-' for data made
    before it was recorded, or imported)."""
    from mobody.data.summary import level_text

    if not (isinstance(level, dict) and "data_at_level" in level):
        return "-"
    text = level_text(level, short=True)
    return text if level["data_at_level"] else f"[bold yellow]{text}, NOT at level[/]"


@dataclasses.dataclass(frozen=True)
class DataInspect:
    """Sizes, episode returns, observation/action ranges and boundary counts of a dataset file."""

    file: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="FILE")]
    """The HDF5 file (D4RL, ODRL or mobody layout)."""
    layout: str = "auto"
    """auto, d4rl, odrl or mobody."""
    json: bool = False
    """Print the summary as JSON."""
    max_episode_steps: int | None = None
    """Episode length used to infer time limits when the file has no timeouts; by default 1000
    (give 100 for D4RL's pen files, 200 for door)."""

    def run(self) -> int:
        from mobody.data import load_hdf5, summarize
        from mobody.data.stored import collected_in_order
        from mobody.data.summary import LEVEL_SE, behaviour_level, data_level, level_text

        dataset = load_hdf5(self.file, self.layout, max_episode_steps=self.max_episode_steps)
        summary = summarize(dataset)
        if self.json:
            print(json.dumps({"summary": summary, "metadata": dataset.metadata}, default=str))
            return 0
        r, n = summary["episode_return"], summary["episode_length"]
        console.print(Text(self.file, style="bold"), highlight=False)
        console.print(
            f"{summary['size']} transitions, obs {summary['obs_dim']}, act {summary['act_dim']};"
            f" {summary['episodes']} episodes (length mean {n['mean']:.0f}, min {n['min']}, max {n['max']})\n"
            f"episode return mean {r['mean']:.1f} +- {r['std']:.1f}"
            f" (min {r['min']:.1f}, max {r['max']:.1f})\n"
            f"boundaries: {summary['terminals']} terminals, {summary['timeouts']} timeouts,"
            f" {summary['next_observation_missing']} terminal rows without next observation",
            highlight=False,
        )
        table = Table(title="ranges")
        for column in ("array", "min", "max"):
            table.add_column(column)
        table.add_row("observations", fmt(np.array(summary["obs_min"])), fmt(np.array(summary["obs_max"])))
        table.add_row("actions", fmt(np.array(summary["action_min"])), fmt(np.array(summary["action_max"])))
        table.add_row("rewards", f"{summary['reward']['min']:.4g}", f"{summary['reward']['max']:.4g}")
        console.print(table)
        for key in ("task", "domain", "origin", "checksum"):
            if key in dataset.metadata:
                console.print(f"{key}: {dataset.metadata[key]}", highlight=False)
        if not collected_in_order(dataset.metadata):
            console.print(
                "collected in the order its episodes finished (mobody before 2026-12-24), which favours"
                " short episodes: `mobody data make` collects it again from the same policy",
                style="bold yellow",
                highlight=False,
            )
        level = behaviour_level(dataset.metadata)
        if level is not None:
            console.print(level, style=None if "MISSED" not in level else "bold yellow", highlight=False)
        own = data_level(dataset)
        if "data_at_level" in own:
            far = f"more than {LEVEL_SE:g} standard errors from the band"
            verdict = "" if own["data_at_level"] else f": NOT at that level ({far})"
            style = None if not verdict else "bold yellow"
            console.print(f"the data: {level_text(own)}{verdict}", style=style, highlight=False)
        return 0


@dataclasses.dataclass(frozen=True)
class DataValidate:
    """Check a dataset file against a task: keys, shapes, dims, finiteness, bounds, boundaries."""

    file: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="FILE")]
    """The HDF5 file to check."""
    task: str
    """Task whose dims and bounds the data must match (and, in a mobody file, its robot)."""
    domain: str | None = None
    """source or target: also check that a mobody file's metadata says this domain (and, for
    target data, this task)."""
    layout: str = "auto"
    """auto, d4rl, odrl or mobody."""
    max_episode_steps: int | None = None
    """Episode length used to infer time limits when the file has no timeouts; by default the
    task's D4RL/ODRL episode length (pen 100, door 200, locomotion 1000)."""

    def run(self) -> int:
        from mobody import envs
        from mobody.data import load_hdf5, validate

        task = envs.get_task(self.task)
        dataset = load_hdf5(
            self.file,
            self.layout,
            task=task.name,
            domain=self.domain,
            max_episode_steps=self.max_episode_steps,
        )
        validate(dataset, task.name, source=self.file, domain=self.domain)
        console.print(f"{self.file}: valid for {task.name} ({len(dataset)} transitions)", highlight=False)
        return 0


@dataclasses.dataclass(frozen=True)
class Data:
    """Offline datasets: build locally, import D4RL/ODRL files, inspect, validate."""

    command: Union[
        subcommand(DataMake, "make"),
        subcommand(DataImport, "import"),
        subcommand(DataExport, "export"),
        subcommand(DataList, "list"),
        subcommand(DataInspect, "inspect"),
        subcommand(DataValidate, "validate"),
    ]

    def run(self) -> int:
        return self.command.run()
