"""What a grid's runs trained on, from their records: the pretrained dynamics models (holdout MSE,
epochs, why training stopped, per seed) and the datasets' levels (behaviour policy and data, the
band each was built for). Records written before runs kept these (`models`, `data_levels`) have
no rows here."""

from __future__ import annotations

import numpy as np

from mobody.bench.grid import Cell
from mobody.bench.tables import Table, display_name
from mobody.data.summary import LEVEL_SE


def model_table(records: list[dict]) -> Table | None:
    """One row per (task, algorithm, model): each seed's model (the elites' mean best holdout
    MSE, its epochs and whether early stopping ended it) and the mean over seeds."""
    found: dict[tuple[str, str, str, str], dict[int, dict]] = {}
    trained_on: dict[tuple[str, str, str, str], set[str]] = {}
    for record in records:
        cell = Cell(**record["cell"])
        for name, model in (record.get("models") or {}).items():
            if isinstance(model, dict) and isinstance(model.get("holdout_mse"), int | float):
                key = (cell.task, cell.label, model.get("label", "?"), model.get("holdout", ""))
                found.setdefault(key, {})[cell.seed] = model
                trained_on.setdefault(key, set()).add(_model_rows(record, name))
    if not found:
        return None
    seeds = sorted({seed for per_seed in found.values() for seed in per_seed})
    rows = []
    for key, per_seed in sorted(found.items()):
        task, algo, label, holdout = key
        row = [task, display_name(algo), label, " / ".join(sorted(trained_on[key])), holdout]
        for seed in seeds:
            model = per_seed.get(seed)
            if model is None:
                row.append("–")
                continue
            stop = "early stop" if model.get("stop_reason") == "early_stop" else model.get("stop_reason", "?")
            row.append(f"{model['holdout_mse']:.4g} ({model.get('epochs', '?')} ep, {stop})")
        row.append(f"{np.mean([m['holdout_mse'] for m in per_seed.values()]):.4g}")
        rows.append(row)
    header = ["task", "algorithm", "model", "trained on", "holdout", *(f"seed {s}" for s in seeds), "mean"]
    note = (
        "The elites' mean best holdout MSE of the model each run trained on (lower is better),"
        " its epochs and why its training stopped; trained on: the source rows it drew (a random"
        " subset where its `dynamics.max-source-rows` caps them, each model its own) and the target"
        " rows, before its holdout split. MOBODY's latent model is scored on target rows"
        " (next state), MOPO's Gaussian one on pooled source and target rows ([s' - s, r]): rows of"
        " the two kinds do not compare."
    )
    return Table("Dynamics models the runs trained on", header, rows, [[""] * len(header)] * len(rows), note)


def _model_rows(record: dict, name: str) -> str:
    """The rows the record's model `name` trained on: its source subset (`max_source_rows` of its
    algorithm's `name` options) of the source data's rows, and the target rows (a cut's size is
    recorded as it trained, with the file's whole size in `first_rows_of`)."""
    config = record.get("config") or {}
    sizes = {d: (config.get("data") or {}).get(d, {}).get("size") for d in ("source", "target")}
    if not all(isinstance(v, int) for v in sizes.values()):
        return "–"
    cap = ((config.get("algo_config") or {}).get(name) or {}).get("max_source_rows")
    source, target = f"{sizes['source']:,}", f"{sizes['target']:,}"
    if isinstance(cap, int) and 0 < cap < sizes["source"]:
        source = f"{cap:,} of {source}"
    whole = config["data"]["target"].get("first_rows_of")  # `--target-rows`: the file's first rows
    if isinstance(whole, int) and sizes["target"] < whole:
        target = f"the first {target} of {whole:,}"
    return f"{source} source + {target} target rows"


def data_table(records: list[dict]) -> Table | None:
    """One row per dataset the runs trained on (task, domain, checksum): its rows and episodes,
    its behaviour policy's normalized level and band, the data's mean normalized episode return,
    and how many runs used it."""
    found: dict[tuple[str, str, str], dict] = {}
    for record in records:
        levels = record.get("data_levels")
        if not isinstance(levels, dict):
            continue
        described = (record.get("config") or {}).get("data") or {}
        for domain, level in levels.items():
            if not isinstance(level, dict):  # a record edited by hand: its row is left out
                continue
            info = described.get(domain) or {}
            key = (record["cell"]["task"], domain, str(info.get("checksum", "?")))
            entry = found.setdefault(key, {"level": level, "size": info.get("size"), "runs": 0})
            entry["runs"] += 1
    if not found:
        return None

    def number(value) -> str:
        return f"{value:.1f}" if isinstance(value, int | float) else "–"

    rows = []
    for (task, domain, checksum), entry in sorted(found.items()):
        level = entry["level"]
        band = level.get("band") if isinstance(level.get("band"), list) and len(level["band"]) == 2 else None
        reached = "" if "in_band" not in level else "in" if level["in_band"] else "MISSED"
        mean = number(level.get("normalized"))
        if "complete_normalized" in level:  # its complete episodes, with their standard error
            se = level.get("complete_se")  # None: one complete episode, no spread
            mean = number(level["complete_normalized"]) + ("" if se is None else f" ± {number(se)}")
            mean += "" if level.get("data_at_level", True) else " NOT at level"
        if "normalized" not in level:  # imported data: no reference returns recorded with it
            mean = f"{number(level.get('mean_return'))} (return)"
        rows.append(
            [
                task,
                domain,
                checksum[:12],
                str(entry["size"] if entry["size"] is not None else "–"),
                str(level.get("episodes", "–")),
                number(level.get("behaviour_normalized")),
                f"[{band[0]:.1f}, {band[1]:.1f}]" if band else "–",
                reached,
                mean,
                str(entry["runs"]),
            ]
        )
    header = ["task", "data", "checksum", "rows", "episodes", "behaviour policy", "band", "", "data mean"]
    header.append("runs")
    note = (
        "Normalized with the reference returns the data was built with (source: D4RL's for the robot;"
        " target: ODRL's for the task). Behaviour policy: its evaluation when it was chosen; data"
        " mean: the mean episode return of the rows collected with it (sampled actions): of its"
        " complete episodes ± their standard error where the run recorded them (NOT at level: the"
        f" band lies more than {LEVEL_SE:g} standard errors away), else of every episode; data without a"
        " behaviour record (imported) shows its raw mean episode return."
    )
    return Table("Data the runs trained on", header, rows, [[""] * len(header)] * len(rows), note)
