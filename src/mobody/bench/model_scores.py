"""Every dynamics model a grid's runs trained on, scored on the same new target rows.

A model's holdout MSE (the report's model table) is on its own held-out rows: MOBODY's latent
model holds out 500 target rows, MOPO's Gaussian one pools its holdout with the source rows, so
the two numbers do not compare. `score_models(results_dir)` collects, once per task, new
target-domain transitions with the policy that collected the target data (`collecting_policy`;
seeds away from the data's own), and scores every model the directory's records name that is in
this machine's store on them: the next-state MSE one step ahead and along 5-step open-loop
rollouts, as the rollouts sample (`sample`) and as the elites' mean (`elite_mean`), the numbers
`mobody dynamics eval MODEL --behaviour-transitions N --seed S` prints. Where each model's
one-step error is (`parts`, as `dynamics eval --breakdown`) is measured on those rows and on as
many new source-domain rows of the policy that collected the source data. They are kept in the
results directory's `model-scores.json` (a model is scored once per transitions and seed; the
entries of models that are not in this store, scored on another machine, stay), `bench merge`
carries them with the records, and the report shows them per seed.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from mobody.bench.grid import Cell
from mobody.bench.results import SCORED, ResultsDir, check_results_dir, read_scores, write_scores
from mobody.bench.tables import Table, display_name
from mobody.errors import MobodyError


def _wanted(records: list[dict]) -> dict[str, dict]:
    """Model file -> {task, target and source data (path, checksum)} of every model the records name."""
    wanted: dict[str, dict] = {}
    for record in records:
        data = (record.get("config") or {}).get("data") or {}
        for model in (record.get("models") or {}).values():
            if isinstance(model, dict) and isinstance(model.get("file"), str):
                want = {"task": record["cell"]["task"], "target": data.get("target") or {}}
                wanted.setdefault(model["file"], want | {"source": data.get("source") or {}})
    return wanted


def _recorded_data(info: dict, domain: str):
    """(the dataset a record names by path and checksum, or None if it is not on this machine as
    recorded; why not)."""
    from mobody.data.hdf5 import load_hdf5

    path = info.get("path")
    if not (isinstance(path, str) and Path(path).is_file()):
        return None, f"its {domain} data ({path}) is not on this machine"
    dataset = load_hdf5(path)
    if dataset.checksum() != info.get("checksum"):
        return None, f"{path} is not the {domain} data the runs trained on (checksum)"
    return dataset, ""


def score_models(
    root: str | Path,
    transitions: int = 5000,
    seed: int = 0,
    horizon: int = 5,
    report: Callable[[str], None] = print,
) -> tuple[dict, int]:
    """Score the models of results directory `root` that are in this store and not yet scored at
    these settings (see the module doc); write `model-scores.json`; return what it holds and how
    many models were scored now."""
    import jax

    from mobody.data.policy_files import collecting_policy
    from mobody.dynamics import scoring
    from mobody.model_files import model_path

    if transitions < horizon or horizon < 1:
        raise MobodyError(f"--transitions must be at least --horizon ({horizon}), and --horizon at least 1")
    root = Path(root)
    check_results_dir(root, given_as="DIR")
    results = ResultsDir(root)
    records = results.records()
    if not records:
        raise MobodyError(f"{root}: no finished runs (records/*.json) whose models to score")
    scores = read_scores(root)
    settings = {"transitions": transitions, "seed": seed, "horizon": horizon}
    todo: dict[str, list[tuple[str, dict]]] = {}
    for name, want in sorted(_wanted(records).items()):
        entry = scores["models"].get(name)
        if entry is not None and all(entry.get(k) == v for k, v in settings.items()) and "parts" in entry:
            continue
        if not model_path(name).is_file():
            report(f"{name}: not in this store ({model_path(name).parent}); not scored")
            continue
        todo.setdefault(want["task"], []).append((name, want))
    fresh = {}
    behaviour_seed = scoring.BEHAVIOUR_SEED_OFFSET + seed
    for task, models in sorted(todo.items()):
        target, why = _recorded_data(models[0][1]["target"], "target")
        if target is None:
            report(f"{task}: {why}; its models are not scored")
            continue
        policy, policy_file = collecting_policy(target, behaviour_seed)
        rows = scoring.new_transitions(task, policy, transitions, behaviour_seed)
        # the source rows, for where each model's error is: none (said) without the source data
        source, why = _recorded_data(models[0][1]["source"], "source")
        source_rows = source_file = None
        if source is None:
            report(f"{task}: {why}; its models' errors on source rows are not measured")
        else:
            source_policy, source_file = collecting_policy(source, behaviour_seed)
            source_rows = scoring.new_transitions(task, source_policy, transitions, behaviour_seed, "source")
        key = jax.random.fold_in(jax.random.PRNGKey(seed), 3)  # as `dynamics eval`
        for name, _ in models:
            kind, dynamics, _ = scoring.load_model(model_path(name))
            entry = {"task": task, "kind": kind, "policy_file": policy_file.name, **settings}
            entry["rows_checksum"] = rows.checksum()
            for mode in SCORED:
                scored = scoring.dataset_scores(dynamics, rows, horizon, key, mode)
                entry[mode] = {"one_step": scored["one_step"], "rollout": scored["rollout"]}
            entry["parts"] = {"target": scoring.error_parts(dynamics, rows) | {"policy": policy_file.name}}
            if source_rows is not None:
                source_parts = scoring.error_parts(dynamics, source_rows) | {"policy": source_file.name}
                entry["parts"]["source"] = source_parts
            fresh[name] = entry
            mse = entry["elite_mean"]
            report(
                f"{task} {kind} {name[:24]}…: one-step {mse['one_step']:.4g},"
                f" {horizon}-step {mse['rollout']:.4g} (elites' mean)"
            )
    if fresh:
        with results.lock():  # no grid driver writes the directory meanwhile
            scores = read_scores(root)
            scores["models"] |= fresh
            write_scores(root, scores)
    return scores, len(fresh)


def _scored_models(records: list[dict], scores: dict) -> dict[tuple[str, str, str], dict[int, dict]]:
    """(task, algorithm label, model label) -> {seed: the model's scores entry}, for the models
    the records name that `scores` holds."""
    models = scores.get("models") or {}
    found: dict[tuple[str, str, str], dict[int, dict]] = {}
    for record in records:
        cell = Cell(**record["cell"])
        for model in (record.get("models") or {}).values():
            entry = models.get(model.get("file")) if isinstance(model, dict) else None
            if entry is not None:
                found.setdefault((cell.task, cell.label, model.get("label", "?")), {})[cell.seed] = entry
    return found


def _mean_text(values: list[float], digits: str = ".4g") -> str:
    return f"{np.mean(values):{digits}}" if values else "–"


def model_parts_table(records: list[dict], scores: dict) -> Table | None:
    """Where each model's one-step error is (`parts`, `dynamics eval --breakdown`), means over
    seeds: on the new target rows and on new source-domain rows, beside predicting no change; a
    latent model's prediction with each domain's action encoder on the other domain's rows, and
    its reconstruction."""
    found = {
        k: {seed: e for seed, e in v.items() if "parts" in e}
        for k, v in _scored_models(records, scores).items()
    }
    found = {k: v for k, v in found.items() if v}
    if not found:
        return None
    rows = []
    for (task, algo, label), per_seed in sorted(found.items()):
        parts = [e["parts"] for e in per_seed.values()]
        target = [p["target"] for p in parts]
        source = [p["source"] for p in parts if "source" in p]
        latent = all("reconstruction" in t for t in target)
        two_encoders = all("source_action_encoder" in t for t in target)

        def mean(part_list, name):
            return _mean_text([p[name] for p in part_list if name in p])

        # each domain's rows predicted as the model predicts that domain: a latent model with its
        # source action encoder on source rows (its rollouts use the target one)
        own_source = "source_action_encoder" if two_encoders else "model"
        rows.append([
            task, display_name(algo), label, str(len(per_seed)),
            mean(target, "model"),
            mean(source, own_source),
            f"{mean(target, 'source_action_encoder')} / {mean(source, 'model')}" if two_encoders else "–",
            mean(target, "reconstruction") if latent else "–",
            f"{mean(target, 'no_change')} / {mean(source, 'no_change')}",
        ])  # fmt: skip
    header = ["task", "algorithm", "model", "seeds", "target rows", "source rows",
              "other domain's action encoder (target / source rows)", "reconstruction (target rows)",
              "no change (target / source rows)"]  # fmt: skip
    note = (
        "Where each model's one-step next-state error is, on new rows no model trained on (elites'"
        " means, mean over seeds): the task's new target rows (as above) and as many new"
        " source-domain rows of the policy that collected the source data, each predicted as the"
        " model predicts that domain (MOBODY's latent model with that domain's action encoder,"
        " MOPO's pooled ensemble as it is); a latent model's prediction with the other domain's"
        " encoder (its domains told apart if that is worse), and phi_T(phi_E(s')) against s' (how"
        " much its latent loses of a state); predicting no change (s' = s), the scale of"
        " the robot's motion. `mobody dynamics eval MODEL --behaviour-transitions N --breakdown`"
        " gives one model's, with the worst state dims."
    )
    return Table("Where the dynamics models' error is", header, rows, [[""] * len(header)] * len(rows), note)


def model_scores_table(records: list[dict], scores: dict) -> Table | None:
    """One row per (task, algorithm, model): each seed's model's next-state MSE on the task's new
    behaviour rows (one step and 5-step rollouts, the elites' mean), and the means over seeds."""
    found = _scored_models(records, scores)
    if not found:
        return None
    seeds = sorted({seed for per_seed in found.values() for seed in per_seed})
    rows = []
    for (task, algo, label), per_seed in sorted(found.items()):
        row = [task, display_name(algo), label]
        for seed in seeds:
            entry = per_seed.get(seed)
            mse = None if entry is None else entry["elite_mean"]
            row.append("" if mse is None else f"{mse['one_step']:.4g} / {mse['rollout']:.4g}")
        one_step = [e["elite_mean"]["one_step"] for e in per_seed.values()]
        rollout = [e["elite_mean"]["rollout"] for e in per_seed.values()]
        row.append(f"{np.mean(one_step):.4g} / {np.mean(rollout):.4g}")
        rows.append(row)
    settings = sorted(
        {(e["transitions"], e["seed"], e["horizon"]) for d in found.values() for e in d.values()}
    )
    n, seed, horizon = settings[0]
    note = (
        f"Next-state MSE of each model, one step ahead / along {horizon}-step open-loop rollouts (the"
        " elites' mean prediction), on the same new target-domain rows for every model of a task:"
        f" {n} transitions of the policy that collected the task's target data (seed {seed}), rows"
        " no model trained on, so MOBODY's latent model and MOPO's Gaussian one compare (their"
        " holdout MSEs above do not). `mobody bench models DIR` scores them; `mobody dynamics eval"
        f" MODEL --behaviour-transitions {n} --seed {seed}` gives one model's, sampled too."
    )
    if len(settings) > 1:
        note += " Some models were scored at other settings: compare within one setting."
    header = ["task", "algorithm", "model", *(f"seed {s}" for s in seeds), "mean"]
    return Table(
        "Dynamics models on the same new target rows", header, rows, [[""] * len(header)] * len(rows), note
    )
