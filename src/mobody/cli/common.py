"""What every command module shares: the consoles, number formatting, subcommand naming."""

from __future__ import annotations

from typing import Annotated

import numpy as np
import tyro
from rich.console import Console

console = Console()
err_console = Console(stderr=True)


def fmt(values: np.ndarray) -> str:
    values = np.atleast_1d(values)
    return " ".join(f"{v:.6g}" for v in values)


def subcommand(cls, name: str):
    """`cls` as the subcommand `name` of a command group."""
    return Annotated[cls, tyro.conf.subcommand(name)]
