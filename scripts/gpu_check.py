"""The full MOBODY pipeline at the paper's scale as one command for a GPU machine, on a time budget.

1. datasets: one task's medium datasets (1M source + 5k target transitions; the shipped behaviour
   policies of halfcheetah-gravity-5.0 make this collection only);
2. dynamics: MOBODY's latent model on all source rows, to early stopping (or to the phase's share
   of the budget: `stop_reason` says which), saved where runs look for it;
3. policy: MOBODY's 1M-step policy phase for several seeds vmapped in one compiled program
   (`mobody.train.SeedGroup`), stopped on time after a chunk if the budget runs out (each seed's
   run directory then holds its last checkpoint, resumable with `mobody train --resume`).

It writes OUT/report.json and OUT/report.md (each phase's wall time and throughput, the scores,
and the time a whole 1M-step phase would take at the measured rate) and OUT/metrics-s<seed>.jsonl,
with the run directories under --runs (default OUT/runs) and the data and models in a store of its
own (--store). `scripts/gpu_check.sh` is the command
to run on the machine; `--smoke` rehearses every phase at tiny sizes (tests/test_gpu_check.py).

usage: python scripts/gpu_check.py OUT [--task T] [--seeds 0,1,2] [--budget-s 540] [--smoke]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path


class OutOfTime(Exception):
    """The budget of the policy phase is spent (raised between chunks, after the checkpoint)."""


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--task", default="halfcheetah-gravity-5.0")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--budget-s", type=float, default=540.0, help="wall-clock budget of all phases")
    parser.add_argument("--dynamics-share", type=float, default=0.5, help="of what is left after the data")
    parser.add_argument("--steps", type=int, default=1_000_000, help="policy steps per seed")
    parser.add_argument(
        "--eval-every", type=int, default=25_000, help="a multiple of MOBODY's rollout period"
    )
    parser.add_argument("--runs", type=Path, default=None, help="run directories (default OUT/runs)")
    parser.add_argument(
        "--store",
        type=Path,
        default=Path("/tmp/mobody-gpu-check"),
        help="its own data store (MOBODY_DATA): a model stopped at the time limit is cached there"
        " under the full model's key, so it must never be a store other runs use",
    )
    parser.add_argument(
        "--smoke", action="store_true", help="tiny datasets, networks and budgets (CPU rehearsal)"
    )
    args = parser.parse_args(argv)
    if args.budget_s <= 0 or not 0 < args.dynamics_share < 1 or args.steps < 1 or args.eval_every < 1:
        parser.error("--budget-s, --steps and --eval-every must be positive and --dynamics-share in (0, 1)")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    os.environ["MOBODY_DATA"] = str(args.store)  # read by every store access, after this point
    start = time.perf_counter()
    deadline = start + args.budget_s
    args.out.mkdir(parents=True, exist_ok=True)
    runs_root = args.runs or args.out / "runs"
    report: dict = {"task": args.task, "budget_s": args.budget_s, "smoke": args.smoke, "phases": {}}
    try:
        report["machine"] = machine()
        datasets = data_phase(args, report)
        left = deadline - time.perf_counter()
        dynamics_phase(args, report, datasets, time.perf_counter() + args.dynamics_share * left)
        policy_phase(args, report, datasets, runs_root, deadline)
    finally:
        report["wall_s"] = time.perf_counter() - start
        write_report(args.out, report)
    return 0


def machine() -> dict:
    import jax

    from mobody.versions import package_versions

    devices = jax.devices()
    return {
        "python": platform.python_version(),
        "backend": jax.default_backend(),
        "devices": [str(d) for d in devices],
        "device_kind": devices[0].device_kind,
        "versions": package_versions(),
    }


def data_phase(args, report: dict) -> dict:
    from mobody.data.make import make_datasets

    began = time.perf_counter()
    made = make_datasets(args.task, "smoke" if args.smoke else "medium", 0, reporter=_print_progress)
    datasets = {"source": made.source, "target": made.target}
    for name, path in (("source", made.source_path), ("target", made.target_path)):
        datasets[name].metadata["path"] = str(path)
    seconds = time.perf_counter() - began
    report["phases"]["data"] = {
        "seconds": seconds,
        "built": made.built,
        "rows": {name: len(d) for name, d in datasets.items()},
        "behaviour_score": {
            name: d.metadata.get("behavior", {}).get("normalized_score") for name, d in datasets.items()
        },
    }
    print(
        f"data: {report['phases']['data']['rows']} in {seconds:.0f} s ({', '.join(made.built) or 'stored'})"
    )
    return datasets


def dynamics_phase(args, report: dict, datasets: dict, deadline: float) -> None:
    from mobody.algos import mobody
    from mobody.dynamics import latent

    config = _config(args)
    artifact = latent.LatentArtifact(mobody.dynamics_config(config), config.dynamics_seed)
    path = artifact.cache_path(datasets)
    began = time.perf_counter()
    epochs: list[dict] = []

    def on_epoch(numbers: dict) -> None:
        epochs.append(numbers)
        mse = min(numbers["holdout_mse"])
        print(f"dynamics epoch {numbers['epoch']}: best-member holdout MSE {mse:.4f},"
              f" {numbers['steps_per_second']:.0f} steps/s", flush=True)  # fmt: skip

    if path.exists():  # trained before (an earlier try): loaded, not trained again
        params, info = artifact.load(path)
        status = "cached"
    else:
        params, info = latent.train_latent(
            artifact.config, datasets["source"], datasets["target"], artifact.seed, on_epoch, deadline
        )
        artifact.save(path, (params, info))
        status = "trained"
    seconds = time.perf_counter() - began
    report["phases"]["dynamics"] = {
        "status": status,
        "seconds": seconds,
        "epochs": info.epochs,
        "stop_reason": info.stop_reason,
        "grad_steps": info.grad_steps,
        "steps_per_second": info.steps_per_second,
        "best_holdout_mse": min(info.best_holdout_mse),
        "elites_holdout_mse": sorted(info.best_holdout_mse)[: info.config.num_elites],
        "source_rows": len(datasets["source"]),
        "model": str(path),
    }
    print(f"dynamics: {info.epochs} epochs, {info.stop_reason}, {seconds:.0f} s")


def _config(args):
    from mobody.algos import mobody

    config = mobody.Config()
    return mobody.smoke(config) if args.smoke else config


def policy_phase(args, report: dict, datasets: dict, runs_root: Path, deadline: float) -> None:
    from mobody.bench.grid import parse_seeds
    from mobody.train import PRESETS, Run, SeedGroup, fresh_run_dir

    seeds = parse_seeds(args.seeds)
    config = _config(args)
    base = PRESETS["smoke" if args.smoke else "default"].train
    train = dataclasses.replace(
        base, steps=args.steps, eval_every=args.eval_every, eval_episodes=5 if not args.smoke else 2,
        final_eval_episodes=10 if not args.smoke else 2,
    )  # fmt: skip
    runs = []
    for seed in seeds:
        directory = runs_root / f"s{seed}"
        if (directory / "config.json").exists():  # an earlier try: continued
            runs.append(Run.resume(directory, datasets))
        else:
            fresh_run_dir(directory, overwrite=False)
            runs.append(
                Run(directory, "mobody", args.task, config, dataclasses.replace(train, seed=seed), datasets)
            )
    first_step = _latest_step(runs[0].run_dir)  # where a continued run starts
    chunks: list[tuple[int, float]] = []
    began = time.perf_counter()

    def on_chunk(step: int, total: int, evaluation: dict) -> None:
        if evaluation.get("resumed"):  # where a continued run starts, before any chunk: no rate
            return
        chunks.append((step, time.perf_counter()))
        print(f"policy step {step}/{total}: mean score {evaluation['eval_score']:.1f}", flush=True)
        if time.perf_counter() >= deadline and step < total:
            raise OutOfTime

    finished = True
    try:
        results = SeedGroup(runs).run(progress=on_chunk)
    except OutOfTime:
        finished, results = False, None
    seconds = time.perf_counter() - began
    phase = {"seeds": seeds, "finished": finished, "seconds": seconds, "steps_per_seed": args.steps}
    phase["steps_done"] = chunks[-1][0] if chunks else 0
    if chunks:
        phase["seconds_to_first_chunk"] = chunks[0][1] - began  # setup and compilation included
    if len(chunks) >= 2:  # the rate between the first and the last chunk: compilation excluded
        (s0, t0), (s1, t1) = chunks[0], chunks[-1]
        phase["rate_basis"] = f"steps {s0}-{s1}"
    elif chunks:  # one chunk only: its rate with the setup and compilation (a lower bound)
        (s0, t0), (s1, t1) = (first_step, began), chunks[0]
        phase["rate_basis"] = f"steps {s0}-{s1}, setup and compilation included (a lower bound)"
    if chunks and s1 > s0:
        phase["steps_per_second_per_seed"] = (s1 - s0) / (t1 - t0)
        phase["seed_steps_per_second"] = phase["steps_per_second_per_seed"] * len(seeds)
        phase["hours_for_all_steps"] = args.steps / phase["steps_per_second_per_seed"] / 3600
    scores = {}
    for run in runs:
        lines = [json.loads(x) for x in (run.run_dir / "metrics.jsonl").read_text().splitlines() if x]
        scores[run.train_config.seed] = {"step": lines[-1]["step"], "eval_score": lines[-1]["eval_score"]}
        shutil.copyfile(run.run_dir / "metrics.jsonl", args.out / f"metrics-s{run.train_config.seed}.jsonl")
    phase["latest_evaluation"] = scores
    if results is not None:
        phase["final_score"] = {r.run_dir.name: r.final_score for r in results}
    report["phases"]["policy"] = phase
    print(
        f"policy: {'finished' if finished else 'stopped on time'} at step {phase['steps_done']},"
        f" {seconds:.0f} s"
    )


def _latest_step(run_dir: Path) -> int:
    metrics = run_dir / "metrics.jsonl"
    if not metrics.exists():
        return 0
    lines = [json.loads(x) for x in metrics.read_text().splitlines() if x]
    return lines[-1]["step"] if lines else 0


def write_report(out: Path, report: dict) -> None:
    (out / "report.json").write_text(json.dumps(report, indent=1, default=str))
    lines = [f"# GPU check: {report['task']}", ""]
    machine = report.get("machine", {})
    lines.append(f"device: {machine.get('device_kind', '?')} ({machine.get('backend', '?')}),"
                 f" Python {machine.get('python', '?')}, wall {report.get('wall_s', 0):.0f} s"
                 f" of a {report['budget_s']:.0f} s budget")  # fmt: skip
    lines.append("")
    phases = report["phases"]
    if "data" in phases:
        d = phases["data"]
        lines.append(
            f"- data: {d['rows']} rows in {d['seconds']:.0f} s; behaviour scores {d['behaviour_score']}"
        )
    if "dynamics" in phases:
        d = phases["dynamics"]
        lines.append(
            f"- dynamics ({d['status']}): {d['epochs']} epochs ({d['stop_reason']}),"
            f" {d['grad_steps']} steps at {d['steps_per_second']:.0f} steps/s, {d['seconds']:.0f} s;"
            " best holdout MSE"
            f" {d['best_holdout_mse']:.4f} on {d['source_rows']} source rows"
        )
    if "policy" in phases:
        p = phases["policy"]
        rate = p.get("steps_per_second_per_seed")
        text = f"- policy: {len(p['seeds'])} seeds vmapped, {p['steps_done']} of {p['steps_per_seed']} steps"
        text += f" ({'finished' if p['finished'] else 'stopped on time'}) in {p['seconds']:.0f} s"
        if rate is not None:
            text += f"; {rate:.0f} steps/s per seed ({p['seed_steps_per_second']:.0f} over all seeds);"
            text += f" all {p['steps_per_seed']} steps would take {p['hours_for_all_steps']:.2f} h"
            text += f" (rate of {p['rate_basis']})"
        lines.append(text)
        for seed, entry in p["latest_evaluation"].items():
            lines.append(f"  - seed {seed}: score {entry['eval_score']:.1f} at step {entry['step']}")
    (out / "report.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def _print_progress(phase: str, done: int, total: int, info: str = "") -> None:
    if done == total or done % max(1, total // 10) == 0:
        print(f"{phase}: {done}/{total} {info}", flush=True)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "src"))
    sys.exit(main())
