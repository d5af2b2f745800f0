"""The `mobody` command. Thin: parses arguments (tyro) and calls library functions."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Annotated, Literal, Union

import numpy as np
import tyro
from rich.console import Console
from rich.table import Table

from mobody.algos.dara import Config as DARAConfig
from mobody.algos.iql import Config as IQLConfig
from mobody.algos.mobody import Config as MOBODYConfig
from mobody.algos.mopo import Config as MOPOConfig
from mobody.algos.td3bc import Config as TD3BCConfig
from mobody.errors import MobodyError

console = Console()
err_console = Console(stderr=True)


def _fmt(values: np.ndarray) -> str:
    values = np.atleast_1d(values)
    return " ".join(f"{v:.6g}" for v in values)


@dataclasses.dataclass(frozen=True)
class EnvsList:
    """List every task: robot, shift, level and what changes."""

    robot: str | None = None
    """Only this robot's tasks (halfcheetah, hopper, walker2d, ant)."""
    shift: str | None = None
    """Only this shift (gravity, friction, kinematic, morph)."""
    markdown: bool = False
    """Print a Markdown table (for docs) instead of a terminal table."""

    def run(self) -> int:
        from mobody import envs

        if self.robot is not None and self.robot not in envs.robot_names():
            raise MobodyError(f"unknown robot {self.robot!r}; choose from {', '.join(envs.robot_names())}")
        selected = [
            envs.get_task(name)
            for name in envs.tasks()
            if (self.robot is None or envs.get_task(name).robot == self.robot)
            and (self.shift is None or envs.get_task(name).shift == self.shift)
        ]
        if not selected:
            raise MobodyError(
                f"no task has shift {self.shift!r}; choose gravity, friction, kinematic or morph"
            )
        if self.markdown:
            print("| task | robot | shift | level | what changes | random | expert |")
            print("|---|---|---|---|---|---:|---:|")
            for task in selected:
                changes = task.description + (f" ({task.note})" if task.note else "")
                print(
                    f"| `{task.name}` | {task.robot} | {task.shift_name} | {task.level} | {changes}"
                    f" | {task.ref_random:g} | {task.ref_expert:g} |"
                )
            return 0
        table = Table(title=f"{len(selected)} ODRL tasks (target = shifted robot, source = unchanged)")
        table.add_column("task", no_wrap=True)
        for column in ("robot", "shift", "level"):
            table.add_column(column, no_wrap=True)
        table.add_column("what changes", min_width=20)
        table.add_column("random", justify="right", no_wrap=True)
        table.add_column("expert", justify="right", no_wrap=True)
        for task in selected:
            changes = task.description + (
                " [yellow](= friction 0.5)[/]" if task.note and task.level == "0.1" else ""
            )
            table.add_row(
                task.name,
                task.robot,
                task.shift_name,
                task.level,
                changes,
                f"{task.ref_random:.1f}",
                f"{task.ref_expert:.1f}",
            )
        # wider than a default 80-column pipe, so every row stays on one line
        Console(width=max(console.width, 150)).print(table)
        return 0


@dataclasses.dataclass(frozen=True)
class EnvsShow:
    """Show the compiled model parameters of a task's target robot that differ from its source."""

    task: tyro.conf.Positional[str]
    xml: bool = False
    """Print the target robot's MJCF instead."""

    def run(self) -> int:
        from mobody import envs
        from mobody.envs.inspect import task_diff

        task = envs.get_task(self.task)
        if self.xml:
            print(envs.model_xml(task.name, "target"))
            return 0
        console.print(f"[bold]{task.name}[/]: {task.description}")
        if task.note:
            console.print(f"[yellow]note:[/] {task.note}")
        console.print(
            f"robot {task.robot} (obs {task.robot_spec.obs_dim}, act {task.robot_spec.act_dim});"
            f" reference returns: random {task.ref_random:g}, expert {task.ref_expert:g}"
        )
        diffs = task_diff(task.name)
        table = Table(title=f"{len(diffs)} compiled parameters differ from the source robot")
        for column in ("field", "element", "source", "target"):
            table.add_column(column)
        for d in diffs:
            source, target = _fmt(d.source), _fmt(d.target)
            if d.field == "jnt_range":  # compiled in radians; the XML files speak degrees too
                source += f"  ({_fmt(np.degrees(d.source))} deg)"
                target += f"  ({_fmt(np.degrees(d.target))} deg)"
            table.add_row(d.field, d.element, source, target)
        console.print(table)
        return 0


@dataclasses.dataclass(frozen=True)
class EnvsCheck:
    """Build and step every task, confirm each shift changes the compiled model, find no-op shifts."""

    tasks: tuple[str, ...] = ()
    """Tasks to check (default: all)."""
    steps: int = 100
    """Random-action steps per task."""

    def run(self) -> int:
        from rich.progress import Progress

        from mobody import envs
        from mobody.envs.inspect import check_tasks

        names = [envs.get_task(t).name for t in self.tasks] or envs.tasks()
        if self.steps < 1:
            raise MobodyError("--steps must be at least 1")
        with Progress(console=err_console, transient=True) as progress:
            bar = progress.add_task("checking tasks", total=len(names))
            report = check_tasks(names, steps=self.steps, progress=lambda _: progress.advance(bar))
        ok = len(names) - len(report.failures)
        console.print(
            f"{ok}/{len(names)} tasks built, stepped {self.steps} steps and changed the compiled model"
            f" ({report.seconds:.1f} s)"
        )
        for failure in report.failures:
            console.print(f"[red]FAIL[/] {failure.task}: {'; '.join(failure.problems)}")
        for group in report.identical_dynamics:
            console.print(
                f"[yellow]warning:[/] {' and '.join(group)} have the same dynamics"
                " (bit-identical rollouts); treat them as one task"
            )
        return 1 if report.failures else 0


def _cmd(cls, name: str):
    return Annotated[cls, tyro.conf.subcommand(name)]


@dataclasses.dataclass(frozen=True)
class Envs:
    """The ODRL off-dynamics tasks."""

    command: Union[_cmd(EnvsList, "list"), _cmd(EnvsShow, "show"), _cmd(EnvsCheck, "check")]  # noqa: UP007

    def run(self) -> int:
        return self.command.run()


@dataclasses.dataclass(frozen=True)
class DataMake:
    """Build a task's source and target datasets locally: train SAC behaviour policies, collect."""

    task: tyro.conf.Positional[str]
    preset: str = "medium"
    """medium (1M source / 5k target, policies at D4RL/ODRL medium level) or quick (small, minutes)."""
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
    warm_start: bool = True
    """Start the target behaviour policy from the source one."""
    force: bool = False
    """Rebuild even if the datasets or policies are in the store."""

    def run(self) -> int:
        from mobody import envs
        from mobody.data.make import PRESETS, make_datasets
        from mobody.progress import phase_bars

        task = envs.get_task(self.task)
        if self.preset not in PRESETS:
            raise MobodyError(f"unknown preset {self.preset!r}; choose from {', '.join(PRESETS)}")
        config = PRESETS[self.preset]
        overrides = {}
        for name in ("source_size", "target_size"):
            if getattr(self, name) is not None:
                overrides[name] = getattr(self, name)
        for name, field in (("source_steps", "source_training"), ("target_steps", "target_training")):
            if getattr(self, name) is not None:
                overrides[field] = dataclasses.replace(
                    getattr(config, field), max_env_steps=getattr(self, name)
                )
        if any(isinstance(v, int) and v < 1 for v in overrides.values()):
            raise MobodyError("sizes and step budgets must be at least 1")
        config = dataclasses.replace(config, warm_start=self.warm_start, **overrides)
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
        console.print(f"built: {', '.join(made.built) or 'nothing (all in the store; --force rebuilds)'}")
        return 0


@dataclasses.dataclass(frozen=True)
class DataImport:
    """Import a D4RL or ODRL HDF5 file into the store (validated, boundaries repaired, report shown)."""

    file: tyro.conf.Positional[str]
    task: str
    """Task the data is for (checks dims; names the store entry)."""
    domain: str
    """source or target."""
    layout: str = "auto"
    """auto, d4rl (has next_observations), odrl (no next_observations) or mobody."""
    name: str = "imported"
    """Name of the store entry."""
    max_episode_steps: int = 1000
    """Episode length used to infer time limits when the file has no timeouts."""

    def run(self) -> int:
        import json

        from mobody import envs
        from mobody.data import load_hdf5, save_hdf5, store

        task = envs.get_task(self.task)
        if self.domain not in envs.DOMAINS:
            raise MobodyError(f"--domain must be source or target, not {self.domain!r}")
        dataset = load_hdf5(
            self.file,
            self.layout,
            task=task.name,
            domain=self.domain,
            max_episode_steps=self.max_episode_steps,
        )
        dataset.metadata["dataset_name"] = self.name
        path = store.dataset_path(task.name, task.robot, self.domain, self.name)
        save_hdf5(dataset, path)
        console.print(f"imported {len(dataset)} transitions -> {path}", highlight=False)
        console.print(json.dumps(dataset.metadata.get("import", {}), indent=2))
        return 0


@dataclasses.dataclass(frozen=True)
class DataList:
    """List the datasets in the store ($MOBODY_DATA, default ~/.cache/mobody)."""

    def run(self) -> int:
        import h5py

        from mobody.data import store

        root = store.data_dir() / "datasets"
        files = sorted(root.glob("*/*.hdf5")) if root.exists() else []
        if not files:
            console.print(f"no datasets in {root}; build some with `mobody data make TASK --preset quick`")
            return 0
        table = Table(title=f"datasets in {root}")
        for column in ("owner", "file", "size", "origin", "behaviour return", "normalized"):
            table.add_column(column, no_wrap=True)
        for path in files:
            try:
                with h5py.File(path, "r") as f:
                    meta = json.loads(f.attrs.get("mobody_metadata", "{}"))
            except OSError:
                meta = {"origin": "unreadable"}
            behavior = meta.get("behavior", {})
            table.add_row(
                path.parent.name,
                path.name,
                str(meta.get("size", "?")),
                meta.get("origin", "?"),
                f"{behavior['return']:.1f}" if "return" in behavior else "-",
                f"{behavior['normalized_score']:.1f}" if "normalized_score" in behavior else "-",
            )
        Console(width=max(console.width, 130)).print(table)
        return 0


@dataclasses.dataclass(frozen=True)
class DataInspect:
    """Sizes, episode returns, observation/action ranges and boundary counts of a dataset file."""

    file: tyro.conf.Positional[str]
    layout: str = "auto"
    """auto, d4rl, odrl or mobody."""
    json: bool = False
    """Print the summary as JSON."""

    def run(self) -> int:
        from mobody.data import load_hdf5, summarize

        dataset = load_hdf5(self.file, self.layout)
        summary = summarize(dataset)
        if self.json:
            print(json.dumps({"summary": summary, "metadata": dataset.metadata}, default=str))
            return 0
        r, n = summary["episode_return"], summary["episode_length"]
        console.print(f"[bold]{self.file}[/]", highlight=False)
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
        table.add_row("observations", _fmt(np.array(summary["obs_min"])), _fmt(np.array(summary["obs_max"])))
        table.add_row("actions", _fmt(np.array(summary["action_min"])), _fmt(np.array(summary["action_max"])))
        table.add_row("rewards", f"{summary['reward']['min']:.4g}", f"{summary['reward']['max']:.4g}")
        console.print(table)
        for key in ("task", "domain", "origin", "checksum"):
            if key in dataset.metadata:
                console.print(f"{key}: {dataset.metadata[key]}", highlight=False)
        return 0


@dataclasses.dataclass(frozen=True)
class DataValidate:
    """Check a dataset file against a task: keys, shapes, dims, finiteness, bounds, boundaries."""

    file: tyro.conf.Positional[str]
    task: str
    """Task whose dims and bounds the data must match."""
    layout: str = "auto"
    """auto, d4rl, odrl or mobody."""

    def run(self) -> int:
        from mobody import envs
        from mobody.data import load_hdf5, validate

        task = envs.get_task(self.task)
        dataset = load_hdf5(self.file, self.layout, task=task.name)
        validate(dataset, task.name, source=self.file)
        console.print(f"{self.file}: valid for {task.name} ({len(dataset)} transitions)", highlight=False)
        return 0


@dataclasses.dataclass(frozen=True)
class Data:
    """Offline datasets: build locally, import D4RL/ODRL files, inspect, validate."""

    command: Union[  # noqa: UP007
        _cmd(DataMake, "make"),
        _cmd(DataImport, "import"),
        _cmd(DataList, "list"),
        _cmd(DataInspect, "inspect"),
        _cmd(DataValidate, "validate"),
    ]

    def run(self) -> int:
        return self.command.run()


@dataclasses.dataclass(frozen=True)
class Train:
    """Train an offline algorithm on a task's source + target data; evaluate in the target domain."""

    algo: Literal["td3bc", "iql", "dara", "mopo", "mobody"] | None = None
    """Algorithm."""
    task: str | None = None
    """Task (see `mobody envs list`)."""
    steps: int | None = None
    """Gradient steps (default: the preset's; 1M for default)."""
    seed: int = 0
    """Seed of initialisation, sampling and evaluation."""
    out: str | None = None
    """Run directory (default runs/<algo>-<task>-s<seed>)."""
    preset: Literal["default", "smoke"] = "default"
    """default: the paper's configuration; smoke: tiny networks, data and budget (tests)."""
    eval_every: int | None = None
    """Evaluate and checkpoint every this many steps (default 5,000)."""
    eval_episodes: int | None = None
    """Episodes per evaluation (default 10)."""
    final_eval_episodes: int | None = None
    """Episodes of the final evaluation (default 50)."""
    data: str | None = None
    """Dataset pair in the store (default: imported if present, else the preset's, built if missing)."""
    resume: str | None = None
    """Continue the interrupted run in this directory (other options are read from its config.json)."""
    overwrite: bool = False
    """Replace an existing run directory."""
    logger: Literal["none", "tensorboard", "wandb"] = "none"
    """Also log to TensorBoard or W&B."""
    td3bc: TD3BCConfig = TD3BCConfig()
    iql: IQLConfig = IQLConfig()
    dara: DARAConfig = DARAConfig()
    mopo: MOPOConfig = MOPOConfig()
    mobody: MOBODYConfig = MOBODYConfig()

    def run(self) -> int:
        from pathlib import Path

        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        from mobody.data.make import training_datasets
        from mobody.envs import get_task
        from mobody.train import PRESETS, Run, fresh_run_dir

        shrink, train_config, data_preset = PRESETS[self.preset]
        if self.resume is not None:
            saved = json.loads(_read_config(self.resume))
            datasets = training_datasets(saved["task"], data_preset, saved["seed"], self.data)
            run = Run.resume(Path(self.resume), datasets)
        else:
            if self.algo is None or self.task is None:
                raise MobodyError("--algo and --task are required (or --resume RUN_DIR)")
            task = get_task(self.task)
            overrides = {
                k: getattr(self, k)
                for k in ("steps", "eval_every", "eval_episodes", "final_eval_episodes")
                if getattr(self, k) is not None
            }
            if any(v < 1 for v in overrides.values()):
                raise MobodyError("steps, eval_every and episode counts must be at least 1")
            train_config = dataclasses.replace(train_config, seed=self.seed, logger=self.logger, **overrides)
            algo_config = shrink(getattr(self, self.algo))
            out = Path(self.out or f"runs/{self.algo}-{task.name}-s{self.seed}")
            datasets = training_datasets(
                task.name, data_preset, self.seed if self.preset == "smoke" else 0, self.data
            )
            run = Run(
                fresh_run_dir(out, self.overwrite), self.algo, task.name, algo_config, train_config, datasets
            )
        columns = (
            TextColumn(f"{run.algo_name} {run.task}"),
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
                if started["time"] is None:
                    started["time"], started["step"] = now, step
                    speed = ""
                else:
                    speed = f"{(step - started['step']) / max(now - started['time'], 1e-9):.0f} steps/s"
                score = f"score {evaluation['eval_score']:.1f}"
                progress.update(bar, completed=step, speed=speed, score=score)
                if not err_console.is_terminal:
                    err_console.print(f"step {step}/{total} {speed} {score}", highlight=False)

            result = run.run(progress=on_chunk)
        console.print(
            f"{run.algo_name} on {run.task}: final normalized score {result.final_score:.1f}"
            f" ({len(result.final_returns)} episodes),"
            f" mean of the last 5 evaluations {result.last5_score:.1f}\n"
            f"run directory: {result.run_dir}",
            highlight=False,
        )
        return 0


def _read_config(run_dir: str) -> str:
    from pathlib import Path

    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise MobodyError(f"{run_dir}: not a run directory (no config.json)")
    return path.read_text()


@dataclasses.dataclass(frozen=True)
class BenchSpeed:
    """Time an algorithm's compiled update loop alone on synthetic data of a task's dimensions."""

    algo: str | None = None
    """Algorithm (td3bc, iql, dara, mobody), or sac for the behaviour-policy learner."""
    task: str = "walker2d-friction-0.5"
    """Task whose observation/action dims are used."""
    steps: int = 5_000
    """Timed update steps (after compilation and a warm-up chunk)."""
    all: bool = False
    """Every algorithm, as a table."""
    json: bool = False
    """Print one JSON line per algorithm."""
    torch_script: str | None = None
    """The PyTorch-eager comparator (`shared/bench/torch_policy_step.py`): also time it, same dims."""
    torch_python: str | None = None
    """Python interpreter that has torch, for the comparator (default: this one)."""

    def run(self) -> int:
        from mobody.algos import ALGORITHMS
        from mobody.bench.speed import TORCH_ALGOS, measure, measure_sac, torch_comparator

        if self.steps < 1:
            raise MobodyError("--steps must be at least 1")
        if self.all:
            names = [*ALGORITHMS, "sac"]
        elif self.algo in ALGORITHMS or self.algo == "sac":
            names = [self.algo]
        else:
            choices = ", ".join([*ALGORITHMS, "sac"])
            raise MobodyError(f"--algo must be one of {choices} (or use --all), not {self.algo!r}")
        comparator = self.torch_script is not None
        if comparator and not Path(self.torch_script).is_file():
            raise MobodyError(f"--torch-script {self.torch_script}: no such file")
        results = []
        for name in names:
            result = (
                measure_sac(self.task, self.steps) if name == "sac" else measure(name, self.task, self.steps)
            )
            if comparator and name in TORCH_ALGOS:
                try:  # right after ours, on the same (quiet) machine: the ratio is only meaningful so
                    args = [name, result["obs_dim"], result["act_dim"], max(200, self.steps // 5)]
                    torch = torch_comparator(self.torch_script, self.torch_python or sys.executable, args)
                except RuntimeError as error:
                    raise MobodyError(str(error)) from None
                result["torch_steps_per_sec"] = torch["steps_per_sec"]
                result["ratio"] = result["steps_per_sec"] / torch["steps_per_sec"]
            results.append(result)
        if self.json:
            for result in results:
                print(json.dumps(result))
            return 0
        table = Table(title=f"update throughput on {results[0]['task']} dims ({jax_backend()})")
        columns = ["algo", "obs/act", "batch", "steps/s"] + (
            ["torch eager steps/s", "ratio"] if comparator else []
        )
        for column in columns:
            table.add_column(column)
        for r in results:
            row = [r["algo"], f"{r['obs_dim']}/{r['act_dim']}", str(r["batch"]), f"{r['steps_per_sec']:.0f}"]
            if comparator:
                has = "ratio" in r
                row += [
                    f"{r['torch_steps_per_sec']:.0f}" if has else "–",
                    f"{r['ratio']:.2f}x" if has else "–",
                ]
            table.add_row(*row)
        console.print(table)
        return 0


def jax_backend() -> str:
    import jax

    return jax.default_backend()


@dataclasses.dataclass(frozen=True)
class BenchDynamics:
    """Ensemble gradient steps/s of dynamics-model training (MOBODY's latent model or MOPO's Gaussian)."""

    model: Literal["latent", "gaussian"] = "latent"
    """latent: MOBODY's model (7 members, batch 256 each, all five losses); gaussian: MOPO's."""
    task: str = "walker2d-friction-0.5"
    """Task whose observation/action dims are used."""
    steps: int = 300
    """Timed gradient steps (one compiled pass, compilation excluded)."""
    torch_script: str | None = None
    """The PyTorch-eager comparator (`shared/bench/torch_dynamics_step.py`; latent model only)."""
    torch_python: str | None = None
    """Python interpreter that has torch, for the comparator (default: this one)."""
    json: bool = False
    """Print one JSON line."""

    def run(self) -> int:
        from mobody.bench.speed import measure_dynamics, torch_comparator

        if self.steps < 1:
            raise MobodyError("--steps must be at least 1")
        if self.torch_script is not None and (
            self.model != "latent" or not Path(self.torch_script).is_file()
        ):
            raise MobodyError("--torch-script needs --model latent and an existing file")
        result = measure_dynamics(self.model, self.task, self.steps)
        rate = result["steps_per_sec"]
        if self.torch_script is not None:
            args = [result["obs_dim"], result["act_dim"], max(20, self.steps // 3)]
            try:
                torch = torch_comparator(self.torch_script, self.torch_python or sys.executable, args)
            except RuntimeError as error:
                raise MobodyError(str(error)) from None
            result["torch_steps_per_sec"] = torch["steps_per_sec"]
            result["ratio"] = rate / result["torch_steps_per_sec"]
        if self.json:
            print(json.dumps(result))
            return 0
        text = f"{self.model} dynamics on {result['task']} dims: {rate:.1f} ensemble steps/s"
        if "ratio" in result:
            text += f"; torch eager {result['torch_steps_per_sec']:.1f} ({result['ratio']:.2f}x)"
        console.print(text, highlight=False)
        return 0


@dataclasses.dataclass(frozen=True)
class BenchCost:
    """Peak memory and evaluation share of a default run (1M-row synthetic source data)."""

    algo: Literal["td3bc", "iql", "dara", "mobody"] = "iql"
    """Algorithm."""
    task: str = "halfcheetah-gravity-0.5"
    """Task (HalfCheetah never terminates: every evaluation episode runs 1,000 steps)."""
    steps: int = 20_000
    """Training steps (evaluated every 5,000, as a default run)."""
    source_rows: int = 1_000_000
    """Size of the synthetic source dataset."""
    json: bool = False
    """Print one JSON line."""

    def run(self) -> int:
        from mobody.bench.speed import run_cost

        if self.steps < 1 or self.source_rows < 1:
            raise MobodyError("--steps and --source-rows must be at least 1")
        result = run_cost(self.algo, self.task, self.steps, self.source_rows)
        if self.json:
            print(json.dumps(result))
            return 0
        total = result["train_seconds"] + result["eval_seconds"]
        console.print(
            f"{result['algo']} on {result['task']}, {result['source_rows']} source rows,"
            f" {result['steps']} steps: peak memory {result['max_rss_mb']:.0f} MB;"
            f" evaluation {100 * result['eval_share']:.1f}% of train + eval time"
            f" ({result['eval_seconds']:.1f} s of {total:.1f} s)",
            highlight=False,
        )
        return 0


@dataclasses.dataclass(frozen=True)
class BenchCollect:
    """Env steps/s of dataset collection (vectorised envs, jitted policy)."""

    task: str = "halfcheetah-gravity-0.5"
    """Task whose source robot collects."""
    transitions: int = 50_000
    """Transitions to collect (after a warm-up)."""
    num_envs: int = 16
    """Envs stepped in lockstep."""
    json: bool = False
    """Print one JSON line."""

    def run(self) -> int:
        from mobody.bench.speed import measure_collection

        if self.transitions < 1 or self.num_envs < 1:
            raise MobodyError("--transitions and --num-envs must be at least 1")
        result = measure_collection(self.task, self.transitions, self.num_envs)
        if self.json:
            print(json.dumps(result))
        else:
            console.print(
                f"collection on {result['task']} with {result['num_envs']} envs:"
                f" {result['steps_per_sec']:.0f} env steps/s ({result['transitions']} transitions)",
                highlight=False,
            )
        return 0


def _grid_options(preset, data_preset, data, steps, eval_every, eval_episodes, final_eval_episodes, settings):
    from mobody.bench.runner import GridOptions

    counts = {"steps": steps, "eval_every": eval_every, "eval_episodes": eval_episodes}
    counts["final_eval_episodes"] = final_eval_episodes
    if any(v is not None and v < 1 for v in counts.values()):
        raise MobodyError("steps, eval_every and episode counts must be at least 1")
    return GridOptions(
        preset=preset,
        data_preset=data_preset or ("smoke" if preset == "smoke" else "medium"),
        data=data,
        settings=tuple(settings),
        **counts,
    )


def _print_outcomes(outcomes) -> int:
    table = Table(title="grid")
    for column in ("cell", "status", "final score", "last 5", "wall"):
        table.add_column(column)
    failed = []
    for outcome in outcomes:
        record = outcome.record
        if record is None and outcome.status == "done":
            table.add_row(outcome.cell.name, "done before", "", "", "")
            continue
        if record is None:
            failed.append(outcome)
            table.add_row(outcome.cell.name, "[red]failed[/]", "", "", f"{outcome.wall_seconds:.0f} s")
            continue
        table.add_row(
            outcome.cell.name,
            outcome.status,
            f"{record['final_score']:.1f}",
            f"{record['last5_score']:.1f}",
            f"{outcome.wall_seconds:.0f} s",
        )
    console.print(table)
    for outcome in failed:
        err_console.print(
            f"[red]{outcome.cell.name} failed[/]; end of its log:\n{outcome.log_tail}", highlight=False
        )
    return 1 if failed else 0


@dataclasses.dataclass(frozen=True)
class BenchRun:
    """Train a grid of algorithms x tasks x seeds, resumably (finished cells are skipped)."""

    algos: str = "mobody,mopo,dara,iql,td3bc"
    """Algorithms, comma-separated (default: MOBODY and the paper's baselines that mobody has)."""
    tasks: str | None = None
    """Tasks, comma-separated (and/or --grid)."""
    grid: Literal["paper-table1", "paper-large-shift", "kinematic-morph"] | None = None
    """A named task set: paper-table1 (the 32 gravity/friction tasks), paper-large-shift (their
    levels 0.1 and 5.0), kinematic-morph (the appendix shifts)."""
    seeds: str = "0,1,2"
    """Seeds, comma-separated."""
    out: str = "results"
    """Results directory (rerun with the same options to resume)."""
    steps: int | None = None
    """Gradient steps per cell (default: the preset's; 1M for default)."""
    eval_every: int | None = None
    """Evaluate and checkpoint every this many steps (default 5,000)."""
    eval_episodes: int | None = None
    """Episodes per evaluation (default 10)."""
    final_eval_episodes: int | None = None
    """Episodes of the final evaluation (default 50)."""
    preset: Literal["default", "smoke"] = "default"
    """Training preset of every cell (`mobody train --preset`)."""
    data_preset: Literal["medium", "quick", "smoke"] | None = None
    """Datasets built for tasks that have none (default: medium; smoke with --preset smoke)."""
    data: str | None = None
    """Dataset pair in the store for every task (default: imported if present, else data-preset's)."""
    settings: Annotated[tuple[str, ...], tyro.conf.arg(name="set")] = ()
    """ALGO.OPTION=VALUE items for that algorithm's cells, e.g. mobody.dynamics.max-epochs=2."""
    backend: Literal["local", "ray"] = "local"
    """local: subprocesses on this machine; ray: Ray tasks (pip install 'mobody[ray]')."""
    workers: int | None = None
    """Cells at once with the local backend (default: one per two CPU cores)."""
    address: str | None = None
    """Ray cluster address (default: start or join a local Ray instance)."""
    cpus_per_cell: float = 1.0
    """CPUs each Ray task reserves."""
    report: bool = True
    """Write the report (`mobody bench report`) when the grid is done."""

    def run(self) -> int:
        from mobody.bench.grid import expand, parse_names, parse_seeds, resolve_tasks
        from mobody.bench.runner import check_settings, run_grid

        if self.workers is not None and self.workers < 1:
            raise MobodyError("--workers must be at least 1")
        algos = parse_names(self.algos, "algos")
        cells = expand(algos, resolve_tasks(self.tasks, self.grid), parse_seeds(self.seeds))
        check_settings(self.settings, algos)
        options = _grid_options(
            self.preset, self.data_preset, self.data, self.steps, self.eval_every,
            self.eval_episodes, self.final_eval_episodes, self.settings,
        )  # fmt: skip
        outcomes = run_grid(
            self.out,
            cells,
            options,
            self.backend,
            self.workers,
            self.address,
            self.cpus_per_cell,
            err_console,
        )
        status = _print_outcomes(outcomes)
        if self.report and any(o.record is not None or o.status == "done" for o in outcomes):
            from mobody.bench.report import write_report

            written = write_report(self.out)
            console.print(f"report: {written['html']} ({written['markdown']})", highlight=False)
        return status


@dataclasses.dataclass(frozen=True)
class BenchReport:
    """Tables, figures and aggregate statistics of a results directory, as Markdown and HTML."""

    results: tyro.conf.Positional[str]
    """Results directory of `mobody bench run`."""
    out: str | None = None
    """Where to write the report (default RESULTS/report)."""
    metric: Literal["final", "last5"] = "final"
    """final: the final evaluation (50 episodes); last5: the mean of the last 5 evaluations."""
    reps: int = 2000
    """Bootstrap resamples of the confidence intervals."""

    def run(self) -> int:
        from mobody.bench.report import to_markdown, write_report

        if self.reps < 10:
            raise MobodyError("--reps must be at least 10")
        written = write_report(self.results, self.out, self.metric, self.reps)
        console.print(to_markdown(written["table"]), highlight=False, markup=False)
        console.print(f"report: {written['html']}\nmarkdown: {written['markdown']}", highlight=False)
        return 0


DEMO_TASK = "halfcheetah-gravity-5.0"


@dataclasses.dataclass(frozen=True)
class Demo:
    """Build quick datasets for one task, train MOBODY and a baseline at a small budget, compare them."""

    task: str = DEMO_TASK
    """Task (a large gravity shift by default)."""
    baseline: Literal["td3bc", "iql", "dara"] = "td3bc"
    """The baseline trained next to MOBODY."""
    steps: int = 20_000
    """Gradient steps per algorithm."""
    out: str = "mobody-demo"
    """Results directory (rerunning the demo reuses what is finished)."""
    dynamics_epochs: int = 20
    """Epochs of MOBODY's dynamics training (a cap; the full method trains to early stopping).
    20 took the target-holdout MSE from 3.2 (4 epochs) to 1.3 on the default task, in 5.6 min."""
    workers: int | None = None
    """Cells at once (default: one per two CPU cores)."""

    def run(self) -> int:
        import time

        from mobody.bench.grid import expand
        from mobody.bench.report import write_report
        from mobody.bench.runner import ResultsDir, run_grid
        from mobody.envs import get_task

        if self.steps < 1_000 or self.dynamics_epochs < 1:
            raise MobodyError("--steps must be at least 1,000 and --dynamics-epochs at least 1")
        start = time.perf_counter()
        task = get_task(self.task).name
        err_console.print(
            f"mobody demo: {self.baseline} and MOBODY on {task}, {self.steps} steps each, on quick datasets"
            " (50k source + 5k target transitions, built locally on the first run)",
            highlight=False,
        )
        options = _grid_options(
            "default", "quick", None, self.steps, max(1_000, self.steps // 4), 5, 10,
            (f"mobody.dynamics.max-epochs={self.dynamics_epochs}",),
        )  # fmt: skip
        outcomes = run_grid(
            self.out, expand([self.baseline, "mobody"], [task], [0]), options, "local", self.workers,
            console=err_console,
        )  # fmt: skip
        status = _print_outcomes(outcomes)
        if status:
            return status
        written = write_report(self.out, reps=200)
        results = ResultsDir(self.out)
        console.print(
            f"\nnormalized target score after {self.steps} steps (10 final episodes; the paper's 1M-step"
            " numbers for comparison):",
            highlight=False,
        )
        from mobody.bench.report import paper_table

        paper = paper_table()["cells"].get(task, {})
        table = Table()
        for column in ("algorithm", "final score", "last evaluations", "paper (1M steps)", "wall"):
            table.add_column(column)
        for outcome in outcomes:
            record = outcome.record or json.loads(results.record_path(outcome.cell).read_text())
            reference = paper.get(outcome.cell.algo)
            table.add_row(
                outcome.cell.algo,
                f"{record['final_score']:.1f}",
                f"{record['last5_score']:.1f}",
                f"{reference[0]:.1f} ± {reference[1]:.1f}" if reference else "–",
                f"{record['timings']['cell_wall_seconds']:.0f} s",
            )
        console.print(table)
        console.print(
            f"report: {written['html']}\ntotal time {time.perf_counter() - start:.0f} s", highlight=False
        )
        return 0


@dataclasses.dataclass(frozen=True)
class Bench:
    """Benchmarks: grids of runs and their report, throughput, cost."""

    command: Union[  # noqa: UP007
        _cmd(BenchRun, "run"),
        _cmd(BenchReport, "report"),
        _cmd(BenchSpeed, "speed"),
        _cmd(BenchDynamics, "dynamics"),
        _cmd(BenchCost, "cost"),
        _cmd(BenchCollect, "collect"),
    ]

    def run(self) -> int:
        return self.command.run()


def _dynamics_datasets(task: str, preset: str, data: str | None):
    from mobody.data.make import training_datasets

    return training_datasets(task, "smoke" if preset == "smoke" else "medium", 0, data)


def _dynamics_config(variant: str, preset: str):
    from mobody import dynamics as dyn
    from mobody.algos import mobody as mobody_algo

    base = mobody_algo.smoke(mobody_algo.Config()).dynamics if preset == "smoke" else dyn.Config()
    try:
        return dyn.variant_config(variant, base)
    except ValueError as error:
        raise MobodyError(str(error)) from None


@dataclasses.dataclass(frozen=True)
class DynamicsTrain:
    """Train (or load from the cache) MOBODY's latent dynamics ensemble for a task."""

    task: str
    """Task whose source and target datasets train the model."""
    variant: Literal["mobody", "no_cycle", "target_only", "combined", "pretrain_finetune"] = "mobody"
    """mobody, no_cycle (A3), target_only (A1), combined or pretrain_finetune (Table 3)."""
    seed: int = 0
    """Seed of training (part of the cache key)."""
    preset: Literal["default", "smoke"] = "default"
    """default: the authors' model and data; smoke: a tiny model on tiny data (tests)."""
    data: str | None = None
    """Dataset pair in the store (default: imported if present, else the preset's)."""
    retrain: bool = False
    """Train even if the model is cached."""
    max_epochs: int | None = None
    """Cap on epochs per training phase (default: early stopping only, as the authors). Part of
    the cache key: pass the same value as `--mobody.dynamics.max-epochs` to reuse the model."""
    max_source_rows: int | None = None
    """Train on a random subset of this many source rows (default: all, as the authors): a CPU
    budget that still reaches early stopping. Part of the cache key, like `--max-epochs`
    (`--mobody.dynamics.max-source-rows`)."""

    def run(self) -> int:
        from mobody import dynamics as dyn

        if self.max_epochs is not None and self.max_epochs < 1:
            raise MobodyError("--max-epochs must be at least 1")
        if self.max_source_rows is not None and self.max_source_rows < 1:
            raise MobodyError("--max-source-rows must be at least 1")
        datasets = _dynamics_datasets(self.task, self.preset, self.data)
        config = dataclasses.replace(
            _dynamics_config(self.variant, self.preset),
            max_epochs=self.max_epochs,
            max_source_rows=self.max_source_rows,
        )
        source = None if config.train_domains == "target_only" else datasets["source"]
        from mobody.dynamics.cache import cached as cached_model
        from mobody.progress import epoch_lines

        # the key hashes both datasets (1M source rows): computed once, for the message and the cache
        path = dyn.cache_path(config, source, datasets["target"], self.seed)
        cached = path.exists() and not self.retrain
        progress = epoch_lines(err_console, f"{self.variant} dynamics")

        def train():
            return dyn.train_dynamics(config, source, datasets["target"], self.seed, progress)

        _, info = cached_model(path, dyn.load, train, dyn.save, self.retrain)
        console.print(
            f"{'loaded' if cached else 'trained'} {self.variant} dynamics for {self.task}: {path}\n"
            f"  {info.epochs} epochs ({info.stop_reason}), {info.grad_steps} ensemble steps"
            f" in {info.train_seconds:.0f} s ({info.steps_per_second:.1f} steps/s)\n"
            f"  elites {list(info.elites)}; best target-holdout MSE"
            f" {' '.join(f'{m:.4g}' for m in info.best_holdout_mse)}",
            highlight=False,
            soft_wrap=True,
        )
        return 0


@dataclasses.dataclass(frozen=True)
class DynamicsEval:
    """One-step MSE on the held-out target rows and open-loop rollout MSE along target episodes."""

    model: tyro.conf.Positional[str]
    """A cached model file (`mobody dynamics train` prints it) or a MOBODY run directory."""
    task: str | None = None
    """Task of the model (read from the run directory when given one)."""
    horizon: int = 5
    """Rollout length for the rollout MSE."""
    preset: Literal["default", "smoke"] = "default"
    """Which datasets the model was trained on (default or smoke)."""
    data: str | None = None
    """Dataset pair in the store."""
    seed: int = 0
    """Seed of the model's sampling noise."""
    json: bool = False
    """Print one JSON line."""

    def run(self) -> int:
        from pathlib import Path

        import jax

        from mobody import dynamics as dyn

        path = Path(self.model)
        task = self.task
        if path.is_dir():
            from mobody.algos import mobody as mobody_algo
            from mobody.train import from_dict

            saved = json.loads(_read_config(self.model))
            if saved["algo"] != "mobody":
                raise MobodyError(f"{self.model}: a {saved['algo']} run has no dynamics model")
            task = saved["task"]
            config = from_dict(mobody_algo.Config, saved["algo_config"])
            datasets = _dynamics_datasets(task, self.preset, self.data)
            dynamics_config = mobody_algo.dynamics_config(config)
            source = None if dynamics_config.train_domains == "target_only" else datasets["source"]
            path = dyn.cache_path(dynamics_config, source, datasets["target"], config.dynamics_seed)
        if task is None:
            raise MobodyError("--task is required with a model file")
        if not path.exists():
            raise MobodyError(f"{path}: no such dynamics model (train it with `mobody dynamics train`)")
        if self.horizon < 1:
            raise MobodyError("--horizon must be at least 1")
        try:
            params, info = dyn.load(path)
        except Exception as error:
            raise MobodyError(f"{path}: not a dynamics model ({error})") from None
        target = _dynamics_datasets(task, self.preset, self.data)["target"]
        dynamics = dyn.make_dynamics(params, info)
        key = jax.random.PRNGKey(self.seed)
        holdout = target.select(np.asarray(info.target_holdout, dtype=np.int64))
        result = {
            "model": str(path),
            "task": task,
            "one_step_mse_holdout": dyn.one_step_mse(dynamics, holdout, key),
            "rollout_horizon": self.horizon,
        }
        rollout = dyn.rollout_mse(dynamics, target, self.horizon, jax.random.fold_in(key, 1))
        result["rollout_mse"] = float(rollout["mse"])
        result["rollout_starts"] = int(rollout["num_starts"])
        if self.json:
            print(json.dumps(result))
            return 0
        console.print(
            f"{task}: one-step MSE on {len(holdout)} held-out target rows"
            f" {result['one_step_mse_holdout']:.4g};"
            f" {self.horizon}-step rollout MSE along target episodes {result['rollout_mse']:.4g}"
            f" ({result['rollout_starts']} starts)",
            highlight=False,
        )
        return 0


@dataclasses.dataclass(frozen=True)
class Dynamics:
    """MOBODY's dynamics model on its own: train, evaluate."""

    command: Union[_cmd(DynamicsTrain, "train"), _cmd(DynamicsEval, "eval")]  # noqa: UP007

    def run(self) -> int:
        return self.command.run()


@dataclasses.dataclass(frozen=True)
class Version:
    """Print the versions of mobody and the packages its results depend on."""

    def run(self) -> int:
        from mobody.versions import package_versions

        for name, version in package_versions().items():
            console.print(f"{name} {version}", highlight=False)
        return 0


Command = Union[  # noqa: UP007
    _cmd(Envs, "envs"),
    _cmd(Data, "data"),
    _cmd(Train, "train"),
    _cmd(Dynamics, "dynamics"),
    _cmd(Bench, "bench"),
    _cmd(Demo, "demo"),
    _cmd(Version, "version"),
]


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(
        Command,
        args=argv,
        prog="mobody",
        description="mobody: off-dynamics offline RL (MOBODY and baselines) on ODRL tasks.",
        config=(tyro.conf.OmitSubcommandPrefixes,),
    )
    try:
        return args.run()
    except MobodyError as error:
        err_console.print(f"mobody: error: {error}", highlight=False, soft_wrap=True)
        return 2
    except KeyboardInterrupt:
        # runs, grids and dataset builds keep what they finished (checkpoints, records, the store)
        err_console.print("mobody: interrupted; rerun the same command to resume", highlight=False)
        return 130


if __name__ == "__main__":
    sys.exit(main())
