"""What every command module shares: the consoles, number formatting, subcommand naming."""

from __future__ import annotations

from typing import Annotated

import numpy as np
import tyro
from rich.console import Console

# markup off: paths, task names and messages the user typed print as they are ("run[1]" stays
# "run[1]"); the few styled lines pass markup=True and escape what they quote
console = Console(markup=False)
err_console = Console(stderr=True, markup=False)


def fmt(values: np.ndarray) -> str:
    values = np.atleast_1d(values)
    return " ".join(f"{v:.6g}" for v in values)


def subcommand(cls, name: str):
    """`cls` as the subcommand `name` of a command group."""
    return Annotated[cls, tyro.conf.subcommand(name)]
