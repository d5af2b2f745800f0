"""A results directory of `mobody bench run`, read by the runner and the report alike.

grid.json               the options every cell is trained with (checked on a rerun)
runs/<cell>/            the cell's run directory (config.json, metrics.jsonl, checkpoints, result.json)
logs/<cell>.log         the cell's `mobody train` output
records/<cell>.json     one record per finished cell: config, versions, scores, curve, timings
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
from pathlib import Path

from mobody.bench.grid import Cell
from mobody.data.store import atomic_path
from mobody.errors import MobodyError

GRID_FORMAT = 1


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
        return [json.loads(p.read_text()) for p in sorted(directory.glob("*.json"))]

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

    def check_options(self, options) -> None:
        """Write grid.json, or check that a rerun trains with the same options."""
        path = self.root / "grid.json"
        wanted = {"format": GRID_FORMAT, "options": dataclasses.asdict(options)}
        wanted["options"]["settings"] = list(options.settings)
        if path.exists():
            saved = json.loads(path.read_text())
            if saved != wanted:
                differ = [
                    k for k in wanted["options"] if saved.get("options", {}).get(k) != wanted["options"][k]
                ]
                raise MobodyError(
                    f"{self.root} holds a grid trained with other options ({', '.join(differ) or 'format'});"
                    " rerun with the same options, or use another results directory"
                )
            return
        self.root.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps(wanted, indent=1))


def build_record(cell: Cell, run_dir: Path, wall_seconds: float) -> dict:
    config = json.loads((run_dir / "config.json").read_text())
    result = json.loads((run_dir / "result.json").read_text())
    curve = []
    metrics = run_dir / "metrics.jsonl"
    if metrics.exists():
        for line in metrics.read_text().splitlines():
            entry = json.loads(line)
            curve.append([entry["step"], entry["eval_score"]])
    return {
        "cell": dataclasses.asdict(cell),
        "final_score": result["final_score"],
        "last5_score": result["last5_score"],
        "final_returns": result["final_returns"],
        "steps": result["steps"],
        "curve": curve,
        "timings": result["timings"] | {"cell_wall_seconds": wall_seconds},
        "host": socket.gethostname(),
        "config": config,
    }
