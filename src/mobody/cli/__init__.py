"""The `mobody` command: one module per command group, each thin (parses, calls the library).

Nothing outside this package imports it. Per-algorithm options and every list of algorithm
names are generated from `mobody.algos.registry.ALGORITHMS`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import re
import signal
import sys
from typing import Union

import tyro

from mobody.checks import number_problem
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
        args = parse(sys.argv[1:] if argv is None else list(argv))
        check_numbers(args)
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


def parse(argv: list[str]):
    """The command `argv` names, parsed by tyro; any refusal of the parser's (its boxed message)
    is a one-line MobodyError, and so is a value a config refuses while tyro builds it."""
    refuse_repeats(argv)
    captured = io.StringIO()
    wide = not any(arg in ("-h", "--help") for arg in argv)  # help keeps the terminal's width
    columns = os.environ.get("COLUMNS")
    if wide:
        os.environ["COLUMNS"] = "100000"  # the box unwrapped: one line of message each
    try:
        with contextlib.redirect_stderr(captured):
            parsed = tyro.cli(
                Command,
                args=argv,
                prog="mobody",
                description="mobody: off-dynamics offline RL (MOBODY and baselines) on ODRL tasks.",
                config=(tyro.conf.OmitSubcommandPrefixes,),
            )
    except SystemExit as exit_:
        if exit_.code in (0, None):
            raise
        raise MobodyError(parser_message(captured.getvalue())) from None
    except (ValueError, TypeError) as error:  # a value a config's own code refused while built
        raise MobodyError(f"bad option value: {error}") from None
    finally:
        if wide:
            os.environ.pop("COLUMNS") if columns is None else os.environ.__setitem__("COLUMNS", columns)
    sys.stderr.write(captured.getvalue())  # what the parser said without refusing (warnings)
    return parsed


def refuse_repeats(argv: list[str]) -> None:
    """Refuse an option given twice (`--x 1 --x 2`, `--flag --no-flag`): the parser would keep
    the last one and silently drop the other."""
    seen = set()
    for arg in argv:
        if arg == "--":
            break
        if not arg.startswith("--") or arg in ("--help",):
            continue
        name = arg.partition("=")[0]
        base = name.replace("--no-", "--", 1) if name.startswith("--no-") else name
        if base in seen:
            raise MobodyError(f"{name} given twice (or with its --no- form): give each option once")
        seen.add(base)


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
_BOX = "│╭╮╰╯┃┏┓┗┛"


def parser_message(text: str) -> str:
    """tyro's boxed error (`text`, as printed on stderr) as one line: its title and the lines
    before the box's first rule; of a 'Got errors' list, the reasons of the types not None."""
    lines = [_ANSI.sub("", line).strip().strip(_BOX).strip() for line in text.splitlines()]
    lines = [line for line in lines if line]
    title = ""
    if lines and "─" in lines[0]:
        title = lines.pop(0).strip("─ ").strip()
    body = []
    for line in lines:
        if set(line) <= set("─━ "):
            break
        body.append(line)
    message = " ".join(body) or title or "the command line could not be parsed"
    head, got, reasons = message.partition("Got errors:")
    if got:
        found = re.findall(r"<class '(\w+)'>: (.*?)(?= - <class|$)", reasons)
        kept = [reason.strip() for kind, reason in found if kind != "NoneType"]
        message = head.strip() + (f" ({'; '.join(kept)})" if kept else "")
    if title and title.lower() not in message.lower():
        message = f"{title.lower()}: {message}"
    return f"{message} (see mobody --help)" if "--help" not in message else message


def check_numbers(value, where: str = "") -> None:
    """Refuse a number of the parsed command (nested options included) that its use cannot hold:
    an integer beyond int32 or a float that is not finite in float32 (what the device computes
    in). The configs' own rules (`mobody.checks`) say the rest."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        for field in dataclasses.fields(value):
            inner = getattr(value, field.name)
            # a subcommand (a group's `command`) adds no name to its options; a nested config does
            prefix = where if field.name == "command" else f"{where}{field.name}."
            check_numbers(inner, prefix)
    elif isinstance(value, tuple):
        for item in value:
            check_numbers(item, where)
    elif isinstance(value, bool) or value is None:
        return
    else:
        problem = number_problem(value)
        if problem:
            raise MobodyError(f"--{where.rstrip('.').replace('_', '-')} {problem}, not {value!r}")


def _fail(message: str) -> int:
    err_console.print(f"mobody: error: {' '.join(message.split())}", highlight=False, soft_wrap=True)
    return 2
