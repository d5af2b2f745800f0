"""The `mobody` command: one module per command group, each thin (parses, calls the library).

Nothing outside this package imports it. Per-algorithm options and every list of algorithm
names are generated from `mobody.algos.registry.ALGORITHMS`.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
from typing import Union

import tyro

from mobody.cli.bench import Bench
from mobody.cli.common import console, err_console, subcommand
from mobody.cli.data import Data
from mobody.cli.demo import Demo
from mobody.cli.dynamics import Dynamics
from mobody.cli.envs import Envs
from mobody.cli.train import Train
from mobody.errors import MobodyError


@dataclasses.dataclass(frozen=True)
class Version:
    """Print the versions of mobody and the packages its results depend on, and the devices JAX sees."""

    def run(self) -> int:
        from mobody.versions import device_lines, package_versions

        for name, version in package_versions().items():
            console.print(f"{name} {version}", highlight=False)
        for line in device_lines():
            console.print(f"device {line}", highlight=False)
        return 0


Command = Union[
    subcommand(Envs, "envs"),
    subcommand(Data, "data"),
    subcommand(Train, "train"),
    subcommand(Dynamics, "dynamics"),
    subcommand(Bench, "bench"),
    subcommand(Demo, "demo"),
    subcommand(Version, "version"),
]


def follow_parent() -> None:
    """In a grid cell's process (`$MOBODY_PARENT_PID` set by the runner): get SIGTERM when the
    driver dies (Linux PR_SET_PDEATHSIG), and stop at once if it is already gone."""
    from mobody.locks import PARENT_ENV

    parent = os.environ.pop(PARENT_ENV, None)
    if parent is None or not parent.isdigit():
        return
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM, 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    if os.getppid() != int(parent):
        raise SystemExit(1)


def main(argv: list[str] | None = None) -> int:
    follow_parent()
    from mobody.compile_cache import enable

    enable()  # before anything compiles: every later process reuses what this one compiles
    try:
        args = tyro.cli(
            Command,
            args=argv,
            prog="mobody",
            description="mobody: off-dynamics offline RL (MOBODY and baselines) on ODRL tasks.",
            config=(tyro.conf.OmitSubcommandPrefixes,),
        )
        return args.run()
    except MobodyError as error:  # includes a config value refused while tyro builds the options
        return _fail(str(error))
    except OSError as error:  # a path the user gave that cannot be read or written
        where = f"{error.filename}: " if error.filename else ""
        return _fail(f"{where}{error.strerror or error}")
    except KeyboardInterrupt:
        # runs, grids and dataset builds keep what they finished (checkpoints, records, the store)
        err_console.print("mobody: interrupted; what finished is kept", highlight=False)
        return 130


def _fail(message: str) -> int:
    err_console.print(f"mobody: error: {' '.join(message.split())}", highlight=False, soft_wrap=True)
    return 2
