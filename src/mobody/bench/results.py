"""A results directory of `mobody bench run`, read by the runner and the report alike.

grid.json               the options every cell is trained with (checked on a rerun)
runs/<cell>/            the cell's run directory (config.json, metrics.jsonl, checkpoints, result.json)
logs/<cell>.log         the cell's `mobody train` output
records/<cell>.json     one record per finished cell: config, versions, scores, curve, timings
.lock                   held by the `mobody bench run` driving the grid (one driver at a time)

Everything mobody reads here is read defensively: a damaged grid.json or record is a one-line
error naming the file.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import socket
from pathlib import Path

from mobody.bench.grid import Cell
from mobody.data.store import atomic_path, read_json_object
from mobody.errors import MobodyError

GRID_FORMAT = 1


RESULTS_ENTRIES = re.compile(
    r"grid\.json|\.lock|runs|logs|records|report|model-scores\.json|\.(grid|model-scores)\.json\.[^/]*\.tmp"
)
"""The names a grid writes at the top of its results directory."""


def check_results_dir(root: Path, given_as: str = "--out") -> None:
    """Refuse `root` as a results directory when it is a file or a link, or holds what a grid
    does not write (the user's: a grid never writes among a user's files, as `train --out`),
    or a grid's names without its grid.json; reads only. `given_as` names the option or
    argument the user gave it as, for the message."""
    if root.is_symlink():
        raise MobodyError(f"{root} is a symbolic link; give the directory it points to as {given_as}")
    if root.exists() and not root.is_dir():
        raise MobodyError(f"{root} is a file, not a results directory: choose another {given_as}")
    if not root.is_dir():
        return
    names = sorted(entry.name for entry in root.iterdir())
    foreign = [name for name in names if not RESULTS_ENTRIES.fullmatch(name)]
    if not foreign and names and "grid.json" not in names and set(names) != {".lock"}:
        foreign = [name for name in names if name != ".lock"]
    if foreign:
        raise MobodyError(
            f"{root} is not a mobody results directory (first: {root / foreign[0]}); a grid writes only"
            f" into a new or empty directory or its own: choose another {given_as}"
        )


SCORES_FILE = "model-scores.json"
"""The dynamics models' scores on the same new target rows (`mobody.bench.model_scores`)."""
SCORES_FORMAT = 1
SCORED = ("sample", "elite_mean")


def read_scores(root: Path) -> dict:
    """The directory's `model-scores.json` ({"format", "models": {file: entry}}; empty if none),
    checked: a damaged one is refused by name."""
    path = Path(root) / SCORES_FILE
    if not path.exists():
        return {"format": SCORES_FORMAT, "models": {}}
    try:
        scores = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise MobodyError(f"{path}: damaged ({error}); remove it to score the models again") from None
    models = scores.get("models") if isinstance(scores, dict) else None
    if not isinstance(models, dict) or scores.get("format") != SCORES_FORMAT:
        raise MobodyError(
            f"{path}: not a model-scores file of this mobody; remove it to score the models again"
        )
    for name, entry in models.items():
        if not (isinstance(entry, dict) and all(isinstance(entry.get(m), dict) for m in SCORED)):
            raise MobodyError(f"{path}: damaged entry {name!r}; remove the file to score the models again")
    return scores


def write_scores(root: Path, scores: dict) -> None:
    with atomic_path(Path(root) / SCORES_FILE) as tmp:
        tmp.write_text(json.dumps(scores, indent=1, sort_keys=True))


def merged_scores(into: dict, incoming: dict) -> dict:
    """`into`'s entries, with `incoming`'s for models `into` has not scored."""
    return {"format": SCORES_FORMAT, "models": incoming["models"] | into["models"]}


class ResultsDir:
    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    def run_dir(self, cell: Cell) -> Path:
        return self.root / "runs" / cell.name

    def log_path(self, cell: Cell) -> Path:
        return self.root / "logs" / f"{cell.name}.log"

    def record_path(self, cell: Cell) -> Path:
        return self.root / "records" / f"{cell.name}.json"

    def records(self) -> list[dict]:
        directory = self.root / "records"
        if not directory.is_dir():
            return []
        return [read_record(p) for p in sorted(directory.glob("*.json"))]

    def lock(self):
        """The grid's exclusive lock: a second driver on this directory is refused at once."""
        from mobody.locks import exclusive_lock

        self.root.mkdir(parents=True, exist_ok=True)
        return exclusive_lock(self.root / ".lock", f"results directory {self.root}")

    def state(self, cell: Cell) -> str:
        """done, resume or fresh."""
        if self.record_path(cell).exists():
            return "done"
        if (self.run_dir(cell) / "config.json").exists():
            return "resume"
        return "fresh"

    def write_record(self, record: dict) -> None:
        cell = Cell(**record["cell"])
        with atomic_path(self.record_path(cell)) as tmp:
            tmp.write_text(json.dumps(record, indent=1))

    @staticmethod
    def _options_entry(options) -> dict:
        wanted = {"format": GRID_FORMAT, "options": dataclasses.asdict(options)}
        wanted["options"]["settings"] = list(options.settings)
        # the training settings as grid.json has always written them: one key each
        train = dict(wanted["options"].pop("train"))
        wanted["options"] |= {name: train.pop(name, None) for name in FIRST_TRAIN_OPTIONS} | train
        for name, off in LATER_OPTIONS.items():  # grids written before these existed still match
            if wanted["options"].get(name) in off:
                del wanted["options"][name]
        return wanted

    def check_options(self, options) -> None:
        """Check that a rerun trains with the options grid.json records (reads only)."""
        path = self.root / "grid.json"
        wanted = self._options_entry(options)
        if path.exists():
            saved = read_json_object(path, "grid.json")
            if not isinstance(saved.get("options"), dict):
                raise MobodyError(
                    f"{path}: damaged grid.json (no options object); restore it or use another --out"
                )
            if saved != wanted:
                differ = [
                    k for k in wanted["options"] if saved.get("options", {}).get(k) != wanted["options"][k]
                ]
                hint = ""
                if "per_seed_models" in differ:
                    hint = " (a grid of one shared model per task continues with --per-seed-models False)"
                raise MobodyError(
                    f"{self.root} holds a grid trained with other options ({', '.join(differ) or 'format'});"
                    f" rerun with the same options, or use another results directory{hint}"
                )

    def write_options(self, options) -> None:
        """Write grid.json (once everything is validated; `check_options` first)."""
        path = self.root / "grid.json"
        if not path.exists():
            with atomic_path(path) as tmp:
                tmp.write_text(json.dumps(self._options_entry(options), indent=1))


FIRST_TRAIN_OPTIONS = (
    "steps", "eval_every", "eval_episodes", "final_eval_episodes", "fqe_steps", "model_mse_transitions"
)  # fmt: skip
"""The training settings grid.json records even when not given (None); any other one appears only
when given."""

LATER_OPTIONS = {"per_seed_models": (False,), "fqe_steps": (None, 0), "model_mse_transitions": (None, 0)}
"""Grid options added after GRID_FORMAT 1, and the values that mean "off" (left out of grid.json)."""

ROLLOUT_SERIES = ("uncertainty", "penalty", "kept")
"""The model-rollout means a record keeps per evaluation (`rollout`: [step, *these]) where the
run logs them (`rollout_uncertainty`, ...: MOBODY's refreshes; MOPO's have no `kept`)."""

RECORD_KEYS = ("cell", "final_score", "last5_score", "final_returns", "steps", "curve", "config")


CELL_FIELDS = {field.name for field in dataclasses.fields(Cell)}


def read_record(path: Path) -> dict:
    """One record, checked for what the report uses (a MobodyError naming the file if damaged)."""
    record = read_json_object(path, "record")
    missing = [key for key in RECORD_KEYS if key not in record]
    cell = record.get("cell")
    if missing or not isinstance(cell, dict) or not {"algo", "task", "seed"} <= set(cell) <= CELL_FIELDS:
        raise MobodyError(f"{path}: damaged record (missing {', '.join(missing) or 'cell fields'})")
    wrong = [key for key, ok in RECORD_TYPES.items() if not ok(record[key])]
    if wrong:
        raise MobodyError(f"{path}: damaged record (bad {', '.join(wrong)})")
    return record


def _number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


RECORD_TYPES = {
    "final_score": _number,
    "last5_score": _number,
    "steps": _number,
    "final_returns": lambda v: isinstance(v, list) and all(_number(x) for x in v),
    "curve": lambda v: (
        isinstance(v, list)
        and all(isinstance(p, list) and len(p) == 2 and all(_number(x) for x in p) for p in v)
    ),
    "config": lambda v: isinstance(v, dict),
}
"""What the report computes with, by type: a record that fails one is damaged."""


def build_record(cell: Cell, run_dir: Path, wall_seconds: float) -> dict:
    from mobody.train import read_metrics, read_run_config

    config = read_run_config(run_dir)
    result = read_json_object(run_dir / "result.json", "result.json")
    curve, rollout = [], []
    metrics = run_dir / "metrics.jsonl"
    if metrics.exists():
        for entry in read_metrics(metrics):
            curve.append([entry["step"], entry["eval_score"]])
            if "rollout_uncertainty" in entry:  # MOPO logs no kept share: None
                rollout.append([entry["step"], *(entry.get(f"rollout_{name}") for name in ROLLOUT_SERIES)])
    return {
        "cell": dataclasses.asdict(cell),
        "final_score": result["final_score"],
        "last5_score": result["last5_score"],
        "final_returns": result["final_returns"],
        "offline_value": result.get("offline_value"),
        **({"offline_values": result["offline_values"]} if result.get("offline_values") else {}),
        "model_mse": result.get("model_mse"),
        **({"models": result["models"]} if result.get("models") else {}),
        **({"data_levels": result["data_levels"]} if result.get("data_levels") else {}),
        "steps": result["steps"],
        "curve": curve,
        **({"rollout": rollout} if rollout else {}),
        "timings": result["timings"] | {"cell_wall_seconds": wall_seconds},
        "host": socket.gethostname(),
        "config": config,
    }


def merge_results(source: str | os.PathLike, into: str | os.PathLike) -> tuple[int, int]:
    """Copy the finished cells (grid.json and records/) of the results directory `source` into
    `into`, a new or empty directory or one of the same grid: a grid run on another machine comes
    home, or a grid's results outlive the machine they ran on, and `bench run --out INTO` then
    skips those cells. The models' scores (`model-scores.json`) come too, for models `into` has
    not scored. Everything is checked before anything is written: both directories, the
    grid options (the same, or none yet in `into`), every record (a damaged one is refused by
    name) and every cell `into` has finished already (the same record, or refused). Run
    directories, logs and reports stay where they are. Returns (records copied, already there)."""
    source, into = ResultsDir(source), ResultsDir(into)
    check_results_dir(source.root, given_as="FROM")
    if into.root.exists() and source.root.resolve() == into.root.resolve():
        raise MobodyError(f"{source.root} and {into.root} are one directory")
    options_path = source.root / "grid.json"
    if not options_path.is_file():
        raise MobodyError(f"{source.root}: no grid.json; not the results directory of a `mobody bench run`")
    options = read_json_object(options_path, "grid.json")
    if not isinstance(options.get("options"), dict):
        raise MobodyError(f"{options_path}: damaged grid.json (no options object)")
    incoming = {}
    for path in sorted((source.root / "records").glob("*.json")):
        record = read_record(path)
        if path != source.record_path(Cell(**record["cell"])):
            raise MobodyError(f"{path}: the record of cell {Cell(**record['cell']).name}, under another name")
        incoming[path.name] = record
    if not incoming:
        raise MobodyError(f"{source.root}: no finished runs (records/*.json) to merge")

    def fresh_records() -> list[str]:
        """The records `into` lacks, after refusing an `into` that would mix."""
        check_results_dir(into.root, given_as="INTO")
        theirs = into.root / "grid.json"
        if theirs.exists() and read_json_object(theirs, "grid.json") != options:
            raise MobodyError(
                f"{into.root} holds a grid trained with other options than {source.root}'s:"
                " merge into another directory"
            )
        there = {name: into.root / "records" / name for name in incoming}
        clashes = [n for n, path in there.items() if path.exists() and read_record(path) != incoming[n]]
        if clashes:
            raise MobodyError(
                f"{into.root} has another record of {len(clashes)} of these cells (first:"
                f" {there[clashes[0]]}); merge into another directory"
            )
        return [name for name, path in there.items() if not path.exists()]

    scores = read_scores(source.root)  # the models' scores travel with the records
    fresh = fresh_records()  # before anything is written
    read_scores(into.root)
    with into.lock():  # no driver writes `into` meanwhile
        fresh = fresh_records()  # again: one may have started since
        if not (into.root / "grid.json").exists():
            with atomic_path(into.root / "grid.json") as tmp:
                tmp.write_text(json.dumps(options, indent=1))
        for name in fresh:  # what was checked, in the form `write_record` writes
            into.write_record(incoming[name])
        theirs = read_scores(into.root)
        if set(scores["models"]) - set(theirs["models"]):
            write_scores(into.root, merged_scores(theirs, scores))
    return len(fresh), len(incoming) - len(fresh)
