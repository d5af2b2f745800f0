"""Where the CPU campaign stands (docs/results-cpu/README.md), for the progress table and notes.

    python scripts/cpu_campaign_status.py [--root /work/campaign] [--keep docs/results-cpu/results]

Reads only: the finished cells (records) of the campaign's blocks (results/blocks/TASK-sSEED, one
results directory each), of their merge (results/all) and of the copy kept in the checkout, the
blocks held by a copy of the loop (/proc/locks), the dynamics models in its store (finished, or
the epoch, best holdout MSE and early-stopping count a `.partial` reached),
the behaviour policies (stored, shipped with mobody, or the env step their SAC training's
`.partial` reached) of the campaign's three tasks.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

_CONTINUED = {"preset": "medium", "target_eval_every": 1000, "source_continue_steps": 1_000_000}
MAKE = {
    "hopper-friction-0.1": {"preset": "medium", "target_eval_every": 1000},
    "walker2d-gravity-0.1": _CONTINUED,
    "ant-gravity-5.0": _CONTINUED,
}
"""Each task's `data make` options in the campaign (scripts/cpu_campaign.sh), which name its
policies (a test checks that the two say the same)."""
TASKS = tuple(MAKE)
CELLS, MODELS, BLOCK_CELLS = 54, 27, 6


def _partial_info(path: Path) -> dict:
    """The info of a `.partial` checkpoint (its arrays are not read into memory as arrays)."""
    import flax.serialization

    try:
        return json.loads(flax.serialization.msgpack_restore(path.read_bytes())["info"])
    except Exception as error:  # noqa: BLE001 - a file being written, or of another layout
        return {"unreadable": f"{type(error).__name__}"}


def _model_progress(partial: Path) -> str:
    """A dynamics model's `.partial`: its kind, epoch, the elites' best holdout MSE so far, and
    how many epochs have gone without a 1% gain (the authors' early stopping ends it at 5)."""
    info = _partial_info(partial)
    kind = "MOPO's Gaussian ensemble" if partial.name.startswith("gaussian-") else "MOBODY's latent model"
    stopping = info.get("stopping") or {}
    history = info.get("val_history") or info.get("target_val_history") or []
    text = f"{kind} {partial.name[:20]}…, epoch {stopping.get('epochs', len(history))}"
    best = stopping.get("best")
    if isinstance(best, list) and best:
        elites = sorted(best)[: min(5, len(best))]  # the 5 lowest of the 7 members are the elites
        text += f", best holdout MSE {sum(elites) / len(elites):.4g} (elites' mean)"
    if isinstance(stopping.get("since_update"), int):
        text += f", {stopping['since_update']} epoch(s) without a 1% gain (5 end it)"
    seconds, epochs = info.get("train_seconds"), stopping.get("epochs", len(history))
    if isinstance(seconds, int | float) and isinstance(epochs, int) and epochs > 0:
        # wall time while the machine was shared: a planning figure, not a speed
        text += f"; {seconds / 3600:.1f} h of training so far, {seconds / epochs:.0f} s an epoch"
    return text


def _locked_files() -> set[tuple[int, int, int]]:
    """(major, minor, inode) of each file some process holds a lock on, from /proc/locks: read,
    never taken, so that this script cannot make a copy of the loop find a free block held."""
    try:
        lines = Path("/proc/locks").read_text().splitlines()
    except OSError:
        return set()
    found = set()
    for line in lines:
        for field in line.split():
            parts = field.split(":")  # MAJOR:MINOR:INODE, the device numbers in hex
            if len(parts) == 3 and parts[2].isdigit():
                try:
                    found.add((int(parts[0], 16), int(parts[1], 16), int(parts[2])))
                except ValueError:
                    continue
    return found


def _held(path: Path, locked: set[tuple[int, int, int]]) -> bool:
    import os

    try:
        info = path.stat()
    except OSError:
        return False
    return (os.major(info.st_dev), os.minor(info.st_dev), info.st_ino) in locked


def _policy_state(path: Path, shipped_policy) -> str:
    """Shipped, stored, and where its SAC training's checkpoint (`.partial`) is."""
    where = ["shipped"] if shipped_policy(path) is not None else []
    if path.exists():
        where.append("stored")
    for kind, suffix in (("training", ".partial"), ("training on with a fresh buffer", ".fresh.partial")):
        partial = path.with_name(path.name + suffix)
        if partial.exists():
            info = _partial_info(partial)
            evaluations = info.get("evaluations") or [{}]
            where.append(
                f"{kind}: env step {info.get('steps', '?')}, last return"
                f" {evaluations[-1].get('mean_return', float('nan')):.1f}"
            )
    return ", ".join(where) or "not started"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("/work/campaign"))
    parser.add_argument("--keep", type=Path, default=Path(__file__).parents[1] / "docs/results-cpu/results")
    args = parser.parse_args(argv)

    def cells(directory: Path) -> int:
        return len(list((directory / "records").glob("*.json"))) if directory.is_dir() else 0

    for name, directory in (("results", args.root / "results" / "all"), ("kept", args.keep)):
        print(f"cells ({name}, {directory}): {cells(directory)} / {CELLS}")
    blocks = args.root / "results" / "blocks"
    locked = _locked_files()
    names = {p.name.removesuffix(".claim") for p in blocks.glob("*.claim")} if blocks.is_dir() else set()
    names |= {p.name for p in blocks.glob("*") if p.is_dir()} if blocks.is_dir() else set()
    for name in sorted(names):
        block = blocks / name
        # a block's directory also holds the kept cells merged into it on a fresh machine
        done = {r.stem for r in (block / "records").glob(f"*-{name}.json")}
        # a grid writes every cell's config.json up front: a cell is under way once it trained
        started = sorted(
            p.name
            for p in (block / "runs").glob("*")
            if p.name not in done and ((p / "metrics.jsonl").exists() or (p / "checkpoints").exists())
        )
        claim = blocks / f"{name}.claim"
        state = "finished (.done)" if (blocks / f"{name}.done").exists() else ""
        if _held(claim, locked):
            state = "held by a copy of the loop" + ("" if done or started else ": its dynamics models first")
        print(
            f"  block {name}: {len(done)} / {BLOCK_CELLS} cells finished"
            + (f", under way: {', '.join(started)}" if started else "")
            + (f"; {state}" if state else "")
        )
    store = args.root / "store"
    dynamics = store / "dynamics"
    stored = {p.name for p in dynamics.glob("*.msgpack")} if dynamics.is_dir() else set()
    # a finished cell's record names its model: a model outlives the machine in the kept records
    recorded = set()
    for directory in (args.root / "results" / "all", args.keep):
        for path in (directory / "records").glob("*.json") if directory.is_dir() else []:
            models = json.loads(path.read_text()).get("models") or {}
            recorded |= {m["file"] for m in models.values() if isinstance(m, dict) and m.get("file")}
    print(
        f"dynamics models finished: {len(stored | recorded)} / {MODELS}"
        f" ({len(stored)} in this store, {len(recorded)} used by finished cells,"
        f" {len(recorded - stored)} of those no longer in this store)"
    )
    for partial in sorted((store / "dynamics").glob("*.partial")) if (store / "dynamics").is_dir() else []:
        print(f"  training: {_model_progress(partial)}")
    import os

    os.environ["MOBODY_DATA"] = str(store)  # where the policy paths below point
    from mobody.cli.data import DataMake
    from mobody.data import make
    from mobody.data.policy_files import shipped_policy

    for task in TASKS:
        config = DataMake(task, **MAKE[task]).make_config()
        build = make._Build(task, MAKE[task]["preset"], 0, config, False, None)
        for domain in ("source", "target"):
            paths = [build._policy_path(domain)]
            if build._training(domain).continue_steps:  # the policy it continues comes first
                paths.insert(0, build._policy_path(domain, build._with_continuation(domain, 0)))
            for path in paths:
                print(f"{task} {domain} policy ({path.name}): {_policy_state(path, shipped_policy)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
