"""`mobody envs`: list, show and check the ODRL tasks."""

from __future__ import annotations

import dataclasses
from typing import Annotated, Union

import numpy as np
import tyro
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from mobody.cli.common import console, err_console, fmt, subcommand
from mobody.errors import MobodyError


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

    task: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="TASK")]
    """The task, e.g. hopper-friction-0.5 (`mobody envs list`)."""
    xml: bool = False
    """Print the target robot's MJCF instead."""

    def run(self) -> int:
        from mobody import envs
        from mobody.envs.inspect import task_diff

        task = envs.get_task(self.task)
        if self.xml:
            print(envs.model_xml(task.name, "target"))
            return 0
        console.print(f"[bold]{task.name}[/]: {escape(task.description)}", markup=True)
        if task.note:
            console.print(f"[yellow]note:[/] {escape(task.note)}", markup=True)
        console.print(
            f"robot {task.robot} (obs {task.robot_spec.obs_dim}, act {task.robot_spec.act_dim});"
            f" reference returns: random {task.ref_random:g}, expert {task.ref_expert:g}"
        )
        diffs = task_diff(task.name)
        table = Table(title=f"{len(diffs)} compiled parameters differ from the source robot")
        for column in ("field", "element", "source", "target"):
            table.add_column(column)
        for d in diffs:
            source, target = fmt(d.source), fmt(d.target)
            if d.field == "jnt_range":  # compiled in radians; the XML files speak degrees too
                source += f"  ({fmt(np.degrees(d.source))} deg)"
                target += f"  ({fmt(np.degrees(d.target))} deg)"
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

        names = list(dict.fromkeys(envs.get_task(t).name for t in self.tasks)) or envs.tasks()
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
            console.print(f"[red]FAIL[/] {failure.task}: {escape('; '.join(failure.problems))}", markup=True)
        for group in report.identical_dynamics:
            console.print(
                f"[yellow]warning:[/] {' and '.join(group)} have the same dynamics"
                " (bit-identical rollouts); treat them as one task",
                markup=True,
            )
        return 1 if report.failures else 0


@dataclasses.dataclass(frozen=True)
class Envs:
    """The ODRL off-dynamics tasks."""

    command: Union[subcommand(EnvsList, "list"), subcommand(EnvsShow, "show"), subcommand(EnvsCheck, "check")]

    def run(self) -> int:
        return self.command.run()
