"""Progress display shared by the commands that build data and models (rich bars on a terminal,
one line per update in a log file)."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator


@contextlib.contextmanager
def phase_bars(console) -> Iterator[Callable[[str, int, int, str], None]]:
    """A `reporter(phase, done, total, info)` drawing one bar per phase (`mobody.data.make.Reporter`)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
    )
    with Progress(*columns, console=console) as progress:
        bars, last_info, last_tenth, started = {}, {}, {}, {}

        def reporter(phase: str, done: int, total: int, info: str = "") -> None:
            if phase not in bars:
                bars[phase] = progress.add_task(phase, total=total, info="")
                started[phase] = time.monotonic()
            progress.update(bars[phase], completed=done, info=info)
            # without a terminal (a log file) the bar is not drawn: log each new evaluation, and
            # each tenth of the way (a collection of 1M rows says nothing else for minutes)
            tenth = done * 10 // total if total else 10
            changed, advanced = info != last_info.get(phase), tenth > last_tenth.get(phase, -1)
            if console.is_terminal or not (changed or advanced):
                return
            last_info[phase], last_tenth[phase] = info, tenth
            elapsed = time.monotonic() - started[phase]
            console.print(f"{phase}: {done}/{total} {info}".rstrip() + f" ({elapsed:.0f} s)", highlight=False)

        yield reporter


def epoch_lines(console, label: str) -> Callable[[dict], None]:
    """An artifact-training `progress(info)` callback printing one line per epoch (or chunk)."""

    def progress(info: dict) -> None:
        mse = info.get("holdout_mse")
        mse_text = f"holdout MSE {min(mse):.4g}" if isinstance(mse, list | tuple) and mse else ""
        mse_text = info.get("summary", mse_text)  # a pretraining phase reports its own losses
        console.print(
            f"{label}: {info.get('phase', 'train')} epoch {info.get('epoch')}, {mse_text},"
            f" {info.get('grad_steps')} steps, {info.get('steps_per_second', 0.0):.1f} steps/s",
            highlight=False,
        )

    return progress
