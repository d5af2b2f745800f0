"""What every command module shares: the consoles, number formatting, subcommand naming."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
import tyro
from rich.console import Console

from mobody.errors import MobodyError

console = Console()
err_console = Console(stderr=True)


def fmt(values: np.ndarray) -> str:
    values = np.atleast_1d(values)
    return " ".join(f"{v:.6g}" for v in values)


def subcommand(cls, name: str):
    """`cls` as the subcommand `name` of a command group."""
    return Annotated[cls, tyro.conf.subcommand(name)]


def read_config(run_dir: str) -> str:
    """The text of a run directory's config.json, or a MobodyError saying it is not a run."""
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise MobodyError(f"{run_dir}: not a run directory (no config.json)")
    return path.read_text()
