"""What in a run directory mobody wrote, at every depth: the only things a removal may delete.

A run directory's tree is checked name by name at every level against what a run writes
(`RUN_TREE`: its files, orbax's checkpoint layout inside `checkpoints/<step>/`, TensorBoard's
event files), and what a library writes under names mobody cannot know (W&B's `wandb/`) against
the record mobody keeps of it (`RECORD`, rewritten atomically whenever the logger has written).
Anything else, at any depth, is the user's: a removal that would take it is refused, naming it.
A symlink is never followed, and is never a run's own (mobody writes none).
"""

from __future__ import annotations

import errno
import json
import os
import re
import stat
from pathlib import Path

from mobody.data.store import atomic_path
from mobody.errors import MobodyError

FILE = "file"
RECORDED = "recorded"
"""A directory whose contents are a run's only where `RECORD` lists them."""

RECORD = ".mobody-files.json"
"""A run directory's record of the paths (relative, files and directories) a library wrote for
it under a `RECORDED` directory."""

_HEX = re.compile(r"[0-9a-f]+")
_ITEM = {
    "_sharding": FILE,
    "_METADATA": FILE,
    "_CHECKPOINT_METADATA": FILE,
    "commit_success.txt": FILE,
    "manifest.ocdbt": FILE,
    re.compile(r"ocdbt\.process_\d+"): {"manifest.ocdbt": FILE, "d": {_HEX: FILE}},
    "array_metadatas": {re.compile(r"process_\d+"): FILE},
    "d": {_HEX: FILE},
}
CHECKPOINT_TREE = {
    "_CHECKPOINT_METADATA": FILE, "_METADATA": FILE, "commit_success.txt": FILE, "default": _ITEM
}  # fmt: skip
"""What orbax writes in one checkpoint directory (`checkpoints/<step>/`), level by level."""

_TEMPORARY = re.compile(
    r"\.(config\.json|metrics\.jsonl|result\.json|timings\.json|mobody-files\.json)\..*\.tmp"
)
"""`atomic_path`'s temporary file of a run file it writes, left by a kill before its rename."""

RUN_TREE = {
    "config.json": FILE,
    "metrics.jsonl": FILE,
    "result.json": FILE,
    "timings.json": FILE,
    ".lock": FILE,
    RECORD: FILE,
    _TEMPORARY: FILE,
    "checkpoints": {re.compile(r"\d+(\.orbax-checkpoint-tmp.*)?"): CHECKPOINT_TREE},
    "corrupt-checkpoints": {re.compile(r"\d+-\d+"): CHECKPOINT_TREE},
    "tensorboard": {re.compile(r"events\.out\.tfevents\..*"): FILE},
    "wandb": RECORDED,
}
"""Every name a run writes, level by level: a name maps to `FILE`, a subtree (a dict), or `RECORDED`."""


def _rule(tree: dict, name: str):
    for key, rule in tree.items():
        if (key == name) if isinstance(key, str) else key.fullmatch(name):
            return rule
    return None


def recorded(root: Path) -> set[str]:
    """The paths `RECORD` lists (none when it is absent or damaged)."""
    try:
        listed = json.loads((root / RECORD).read_text())
    except (OSError, ValueError):
        return set()
    return {p for p in listed if isinstance(p, str)} if isinstance(listed, list) else set()


def record(root: Path, under: str) -> None:
    """Add everything now under `root/under` (never following a link) to `RECORD`."""
    found = set()
    for directory, names, files in os.walk(root / under):
        base = Path(directory).relative_to(root)
        found.update(str(base / name) for name in names + files)
    with atomic_path(root / RECORD) as tmp:
        tmp.write_text(json.dumps(sorted(recorded(root) | found)))


def survey(root: Path, tree: dict = RUN_TREE) -> tuple[list[str], list[Path], list[Path]]:
    """(foreign, files, directories) of `root`: the relative paths that are not a run's (sorted,
    at every depth), and the files and directories that are (deepest last)."""
    foreign: list[str] = []
    files: list[Path] = []
    directories: list[Path] = []
    listed = recorded(root)

    def visit(directory: Path, rule, relative: str) -> None:
        for entry in sorted(os.scandir(directory), key=lambda e: e.name):
            path = f"{relative}{entry.name}"
            sub = RECORDED if rule == RECORDED else _rule(rule, entry.name)
            mode = entry.stat(follow_symlinks=False).st_mode
            unlisted = rule == RECORDED and path not in listed
            if unlisted or sub is None or (stat.S_ISLNK(mode) and rule != RECORDED):
                foreign.append(path)
            elif stat.S_ISDIR(mode) and sub != FILE:
                directories.append(Path(entry.path))
                visit(Path(entry.path), sub, f"{path}/")
            elif not stat.S_ISDIR(mode) and (sub == FILE or rule == RECORDED):
                files.append(Path(entry.path))
            else:  # a directory where a run writes a file, or a file where it makes a directory
                foreign.append(path)

    visit(Path(root), tree, "")
    return sorted(foreign), files, directories


def remove_owned(root: Path, keep: tuple[str, ...] = ()) -> None:
    """Delete what `survey` finds a run's in `root` (all but the top-level names `keep`); refuse,
    naming it, the first foreign path, before deleting anything."""
    foreign, files, directories = survey(root)
    if foreign:
        first = root / foreign[0]
        raise MobodyError(f"{root} holds what mobody did not write (first: {first}); nothing removed")
    kept = {Path(root) / name for name in keep}
    for path in files:
        if path not in kept:
            path.unlink()
    for path in reversed(directories):
        try:
            path.rmdir()
        except OSError as error:  # something was added since the survey: it stays
            if error.errno in (errno.ENOTEMPTY, errno.EEXIST):
                raise MobodyError(f"{path} gained files while it was being removed; they are kept") from None
            raise
