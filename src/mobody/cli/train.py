"""`mobody train`: one run of one algorithm on one task."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Literal

import tyro
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from mobody.algos.registry import ALGORITHMS
from mobody.cli.common import console, err_console, given_settings, settings_options
from mobody.errors import MobodyError
from mobody.train import PRESETS

AlgoName = Literal[tuple(ALGORITHMS)]
"""The registered algorithms (`mobody.algos.registry.ALGORITHMS`)."""


@dataclasses.dataclass(frozen=True)
class TrainOptions:
    """Train an offline algorithm on a task's source + target data; evaluate in the target domain."""

    algo: AlgoName | None = None
    """Algorithm."""
    task: str | None = None
    """Task (see `mobody envs list`)."""
    out: str | None = None
    """Run directory (default runs/<algo>-<task>-s<seed>)."""
    preset: Literal[tuple(PRESETS)] = "default"
    """default: the paper's configuration; smoke: tiny networks, data and budget (tests)."""
    data: str | None = None
    """Dataset pair in the store, e.g. medium-s3 (default: imported if present, else the preset's of data
    seed 0, built if missing)."""
    seeds: str | None = None
    """Train these seeds (comma-separated, e.g. 0,1,2) as one program, the chunk vmapped over them
    (one compilation; what fills a GPU): one run directory per seed, OUT/s<seed> (default
    runs/<algo>-<task>-s<seed>), each as a separate run writes it (scores equal to float rounding)."""
    resume: tuple[str, ...] = ()
    """Continue the interrupted run in this directory (its config.json gives the algorithm, task, options
    and datasets; `--data` may name another copy of the same data); several directories of one
    `--seeds` run continue as one group."""
    overwrite: bool = False
    """Replace an existing run directory."""

    # the training settings (`--steps`, `--seed`, ...) are TrainConfig's fields, added below

    @property
    def run_seed(self) -> int:
        return getattr(self, "seed", None) or 0

    def run(self) -> int:
        if self.seeds is not None and (self.resume or getattr(self, "seed", None) is not None):
            raise MobodyError("--seeds names every seed: no --seed or --resume with it")
        from mobody.train import check_logger

        if not self.resume and self.algo is not None:  # --resume refuses every option it would ignore
            self.refuse_other_algorithms()
        check_logger(self.settings_given().get("logger", "none"))
        if self.resume:
            ignored = self.options_given(besides=("resume", "data"))
            if ignored:
                shown = ", ".join(f"--{name.replace('_', '-')}" for name in ignored)
                raise MobodyError(
                    f"--resume continues the run as its config.json says: no {shown} with it"
                    " (a new run with other options needs another --out)"
                )
            runs = [self.resumed_run(directory) for directory in self.resume]
            for run in runs:
                check_logger(run.train_config.logger)
        elif self.seeds is not None:
            runs = self.fresh_runs(_parse_seeds(self.seeds))
        else:
            runs = [self.fresh_run()]
        if len(runs) == 1:
            return self._train(runs[0], runs)
        from mobody.train import SeedGroup

        return self._train(SeedGroup(runs), runs)

    def _train(self, trainer, runs) -> int:
        """Train (one run, or a `SeedGroup` of `runs`) with a progress bar; print each result."""
        run = runs[0]
        seeds = "" if len(runs) == 1 else f" seeds {','.join(str(r.train_config.seed) for r in runs)}"
        columns = (
            TextColumn(f"{run.algo_name} {run.task}{seeds}"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total} steps"),
            TextColumn("{task.fields[speed]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            TextColumn("{task.fields[score]}"),
        )
        with Progress(*columns, console=err_console) as progress:
            bar = progress.add_task("train", total=run.train_config.steps, speed="", score="")
            started = {"time": None, "step": None}

            def on_chunk(step, total, evaluation):
                import time

                now = time.perf_counter()
                if evaluation.get("resumed"):  # where a resumed run starts; as for a fresh run, the
                    speed = ""  # clock starts after the first chunk, so compiling is not counted
                elif started["time"] is None:
                    started["time"], started["step"] = now, step
                    speed = ""
                else:
                    speed = f"{(step - started['step']) / max(now - started['time'], 1e-9):.0f} steps/s"
                score = f"score {evaluation['eval_score']:.1f}"
                progress.update(bar, completed=step, speed=speed, score=score)
                if not err_console.is_terminal:
                    err_console.print(f"step {step}/{total} {speed} {score}", highlight=False)

            try:
                results = trainer.run(progress=on_chunk)
            except KeyboardInterrupt:
                progress.stop()
                directories = " ".join(str(r.run_dir) for r in runs)
                err_console.print(
                    f"mobody: interrupted; continue with: mobody train --resume {directories}",
                    highlight=False,
                    soft_wrap=True,
                )
                return 130
        for result in results if isinstance(results, list) else [results]:
            console.print(
                f"{run.algo_name} on {run.task}: final normalized score {result.final_score:.1f}"
                f" ({len(result.final_returns)} episodes),"
                f" mean of the last 5 evaluations {result.last5_score:.1f}\n"
                f"run directory: {result.run_dir}",
                highlight=False,
            )
        return 0

    def refuse_other_algorithms(self) -> None:
        """Refuse an option of an algorithm other than `--algo`'s (it would be dropped)."""
        given = []
        for name, algo in ALGORITHMS.items():
            config, default = getattr(self, name, None), algo.Config()
            if name != self.algo and config is not None and config != default:
                given += [
                    f"--{name}.{field.name.replace('_', '-')}"
                    for field in dataclasses.fields(config)
                    if getattr(config, field.name) != getattr(default, field.name)
                ]
        if given:
            raise MobodyError(f"{', '.join(given)}: an option of another algorithm than --algo {self.algo}'s")

    def settings_given(self) -> dict:
        """The TrainConfig fields these options give (the rest are the preset's)."""
        from mobody.train import TrainConfig

        return given_settings(self, TrainConfig)

    def options_given(self, besides: tuple[str, ...]) -> list[str]:
        """The options that differ from their defaults, other than `besides` (dataclass fields)."""
        return [
            field.name
            for field in dataclasses.fields(self)
            if field.name not in besides and getattr(self, field.name) != field.default
        ]

    def resumed_run(self, directory: str):
        from mobody.data.pairs import datasets_named
        from mobody.train import Run, read_run_config

        saved = read_run_config(directory)
        name = self.data or data_pair_name(saved, directory)
        datasets = datasets_named(saved["task"], name)
        return Run.resume(Path(directory), datasets, artifact_progress=self.artifact_progress)

    def fresh_runs(self, seeds: list[int]) -> list:
        """One fresh run per seed (`--seeds`), every directory checked before any data is built."""
        base = None if self.out is None else Path(self.out)
        if base is not None and (base / "config.json").exists():
            raise MobodyError(
                f"{base} is a run directory: --seeds puts its runs in OUT/s<seed>, choose another --out"
            )
        outs = [
            str(base / f"s{seed}") if base is not None else None
            for seed in seeds
        ]  # fmt: skip
        options = [
            dataclasses.replace(self, seed=seed, seeds=None, out=out)
            for seed, out in zip(seeds, outs, strict=True)
        ]
        for option in options:  # refused before anything is built or written
            option._out_dir(check_only=True)
        loaded: dict = {}  # seeds that train on the same dataset pair share one copy of it
        runs = [option.new_run(loaded) for option in options]  # all checked before any is written
        return [option.claim(run) for option, run in zip(options, runs, strict=True)]

    def fresh_run(self, loaded: dict | None = None):
        """A fresh run of these options, its directory made (or a previous run there removed, with
        --overwrite) only once the run and its data have passed every check."""
        return self.claim(self.new_run(loaded))

    def claim(self, run):
        from mobody.train import fresh_run_dir

        made = not Path(run.run_dir).exists()
        fresh_run_dir(run.run_dir, self.overwrite)
        run.made_dir = made
        return run

    def new_run(self, loaded: dict | None = None):
        """The `Run` of these options (`loaded`: datasets already loaded, by what names them);
        writes nothing but the datasets a run builds in the store."""
        from mobody.data.pairs import training_pair
        from mobody.envs import get_task
        from mobody.train import PRESETS, Run

        if self.algo is None or self.task is None:
            raise MobodyError("--algo and --task are required (or --resume RUN_DIR)")
        preset = PRESETS[self.preset]
        task = get_task(self.task)
        train_config = preset.train_config(**self.settings_given())
        algo_config = preset.algo_config(ALGORITHMS[self.algo], getattr(self, self.algo))
        out = self._out_dir(check_only=True)  # refused before any dataset is built
        which = (task.name, preset.data, self.data)  # not the seed: seeds of a task share their data
        loaded = {} if loaded is None else loaded
        if which not in loaded:
            loaded[which] = training_pair(task.name, preset.data, name=self.data)
        datasets = loaded[which]
        # refuses data a pretrained model cannot train on; writes nothing
        return Run(
            out, self.algo, task.name, algo_config, train_config, datasets, None, self.artifact_progress
        )

    def _out_dir(self, check_only: bool = False) -> Path:
        """The run directory; `check_only`: refuse one that holds something else, write nothing."""
        from mobody.envs import get_task
        from mobody.train import check_run_dir

        if self.task is None or self.algo is None:
            raise MobodyError("--algo and --task are required (or --resume RUN_DIR)")
        out = Path(self.out or f"runs/{self.algo}-{get_task(self.task).name}-s{self.run_seed}")
        if check_only:
            check_run_dir(out, self.overwrite)
        return out

    @staticmethod
    def artifact_progress(label: str):
        from mobody.progress import epoch_lines

        return epoch_lines(err_console, label)


def _parse_seeds(text: str) -> list[int]:
    from mobody.bench.grid import parse_seeds

    return parse_seeds(text)


def data_pair_name(saved: dict, run_dir: str) -> str:
    """The store name of the dataset pair a run was trained on (from its config.json)."""
    from mobody.data.store import pair_name

    path = saved.get("data", {}).get("target", {}).get("path")
    if not path:
        raise MobodyError(f"{run_dir}: config.json does not say which datasets it used; pass --data NAME")
    return pair_name(path)


def _algorithm_options() -> list[tuple]:
    """One `--<name>.*` option group per registered algorithm, from its Config."""
    return [
        (
            name,
            Annotated[algo.Config, tyro.conf.arg(help=f"{name}: {_summary(algo)}")],
            dataclasses.field(default=algo.Config()),
        )
        for name, algo in ALGORITHMS.items()
    ]


def _summary(algo) -> str:
    doc = (algo.module.__doc__ or "").strip().splitlines()
    return doc[0] if doc else "options"


def _train_settings() -> list[tuple]:
    from mobody.train import TrainConfig

    return settings_options(TrainConfig, PRESETS)


Train = dataclasses.make_dataclass(
    "Train", _train_settings() + _algorithm_options(), bases=(TrainOptions,), frozen=True
)
Train.__doc__ = TrainOptions.__doc__
Train.__module__ = __name__
