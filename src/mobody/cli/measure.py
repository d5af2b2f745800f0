"""`mobody bench speed / dynamics / cost / collect`: throughput, memory and cost measurements."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Literal

from rich.table import Table

from mobody.cli.common import console
from mobody.cli.train import AlgoName
from mobody.errors import MobodyError


@dataclasses.dataclass(frozen=True)
class BenchSpeed:
    """Time an algorithm's compiled update loop alone on synthetic data of a task's dimensions."""

    algo: str | None = None
    """Algorithm name(s), comma-separated (any registered algorithm, or sac for the
    behaviour-policy learner)."""
    task: str = "walker2d-friction-0.5"
    """Task whose observation/action dims are used."""
    steps: int = 5_000
    """Timed update steps (after compilation and a warm-up chunk)."""
    all: bool = False
    """Every algorithm, as a table."""
    json: bool = False
    """Print one JSON line per algorithm."""
    torch_script: str | None = None
    """The PyTorch-eager comparator (`shared/bench/torch_policy_step.py`): also time it, same dims."""
    torch_python: str | None = None
    """Python interpreter that has torch, for the comparator (default: this one)."""

    def run(self) -> int:
        from mobody.algos.registry import ALGORITHMS
        from mobody.bench.speed import TORCH_ALGOS, matmul_rate, measure, measure_sac, torch_comparator

        if self.steps < 1:
            raise MobodyError("--steps must be at least 1")
        choices = [*ALGORITHMS, "sac"]
        if self.all and self.algo is not None:
            raise MobodyError("--all measures every algorithm: no --algo with it")
        if self.all:
            names = choices
        else:
            names = [name.strip() for name in (self.algo or "").split(",")]  # an empty item is refused
            unknown = [name for name in names if name not in choices]
            if not names or unknown:
                raise MobodyError(
                    f"--algo must be one or more of {', '.join(choices)}, comma-separated (or use --all),"
                    f" not {self.algo!r}"
                )
        comparator = self.torch_script is not None
        if comparator and not Path(self.torch_script).is_file():
            raise MobodyError(f"--torch-script {self.torch_script}: no such file")
        results = []
        for name in names:
            result = (
                measure_sac(self.task, self.steps) if name == "sac" else measure(name, self.task, self.steps)
            )
            if comparator and name in TORCH_ALGOS:
                try:  # right after ours, on the same (quiet) machine: the ratio is only meaningful so
                    args = [name, result["obs_dim"], result["act_dim"], max(200, self.steps // 5)]
                    torch = torch_comparator(self.torch_script, self.torch_python or sys.executable, args)
                except RuntimeError as error:
                    raise MobodyError(str(error)) from None
                result["torch_steps_per_sec"] = torch["steps_per_sec"]
                result["ratio"] = result["steps_per_sec"] / torch["steps_per_sec"]
            results.append(result)
        if self.json:
            for result in results:
                print(json.dumps(result))
            return 0
        peak = matmul_rate()
        table = Table(title=f"update throughput on {results[0]['task']} dims ({jax_backend()})")
        columns = ["algo", "obs/act", "batch", "steps/s", "GFLOP/step", "GFLOP/s", "of matmul peak"] + (
            ["torch eager steps/s", "ratio"] if comparator else []
        )
        for column in columns:
            table.add_column(column)
        for r in results:
            row = [r["algo"], f"{r['obs_dim']}/{r['act_dim']}", str(r["batch"]), f"{r['steps_per_sec']:.0f}"]
            rate = r.get("gflops_per_sec")
            row += [
                f"{r['flops_per_step'] / 1e9:.3f}" if rate else "–",
                f"{rate:.1f}" if rate else "–",
                f"{100 * rate / peak:.0f}%" if rate else "–",
            ]
            if comparator:
                has = "ratio" in r
                row += [
                    f"{r['torch_steps_per_sec']:.0f}" if has else "–",
                    f"{r['ratio']:.2f}x" if has else "–",
                ]
            table.add_row(*row)
        console.print(table)
        console.print(
            f"matmul peak: {peak:.1f} GFLOP/s (fp32, 256x750 @ 750x750, this machine, now); FLOPs as"
            " XLA counts one step (both branches of a conditional actor step)",
            highlight=False,
        )
        return 0


def jax_backend() -> str:
    import jax

    return jax.default_backend()


@dataclasses.dataclass(frozen=True)
class BenchDynamics:
    """Ensemble gradient steps/s of dynamics-model training (MOBODY's latent model or MOPO's Gaussian)."""

    model: Literal["latent", "gaussian"] = "latent"
    """latent: MOBODY's model (7 members, batch 256 each, all five losses); gaussian: MOPO's."""
    task: str = "walker2d-friction-0.5"
    """Task whose observation/action dims are used."""
    steps: int = 300
    """Timed gradient steps (one compiled pass, compilation excluded)."""
    torch_script: str | None = None
    """The PyTorch-eager comparator: `shared/bench/torch_dynamics_step.py` for the latent model,
    `scripts/torch_gaussian_step.py` for the Gaussian one."""
    torch_mode: Literal["lean", "authors", "both"] = "both"
    """The latent comparator's call structure: lean (encoder calls shared), authors (the authors'
    code's calls), or both, each timed in this run."""
    torch_python: str | None = None
    """Python interpreter that has torch, for the comparator (default: this one)."""
    json: bool = False
    """Print one JSON line."""

    def run(self) -> int:
        from mobody.bench.speed import measure_dynamics, torch_comparator

        if self.steps < 1:
            raise MobodyError("--steps must be at least 1")
        if self.torch_script is not None and not Path(self.torch_script).is_file():
            raise MobodyError(f"--torch-script {self.torch_script}: no such file")
        result = measure_dynamics(self.model, self.task, self.steps)
        rate = result["steps_per_sec"]
        if self.torch_script is not None:
            args = [result["obs_dim"], result["act_dim"], max(20, self.steps // 3)]
            modes = [[]]  # the Gaussian comparator has one form
            if self.model == "latent":
                modes = [["lean"], ["authors"]] if self.torch_mode == "both" else [[self.torch_mode]]
            result["torch"] = {}
            for mode in modes:
                try:
                    torch = torch_comparator(
                        self.torch_script, self.torch_python or sys.executable, args + mode
                    )
                except RuntimeError as error:
                    raise MobodyError(str(error)) from None
                name = mode[0] if mode else "offlinerl_kit"
                result["torch"][name] = {
                    "steps_per_sec": torch["steps_per_sec"],
                    "ratio": rate / torch["steps_per_sec"],
                }
        if self.json:
            print(json.dumps(result))
            return 0
        text = f"{self.model} dynamics on {result['task']} dims: {rate:.1f} ensemble steps/s"
        for name, entry in result.get("torch", {}).items():
            text += f"; torch eager ({name}) {entry['steps_per_sec']:.1f}: {entry['ratio']:.2f}x"
        console.print(text, highlight=False)
        return 0


@dataclasses.dataclass(frozen=True)
class BenchCost:
    """Peak memory and evaluation share of a default run (1M-row synthetic source data)."""

    algo: AlgoName = "iql"
    """Algorithm."""
    task: str = "halfcheetah-gravity-0.5"
    """Task (HalfCheetah never terminates: every evaluation episode runs 1,000 steps)."""
    steps: int = 20_000
    """Training steps (evaluated every 5,000, as a default run)."""
    source_rows: int = 1_000_000
    """Size of the synthetic source dataset."""
    json: bool = False
    """Print one JSON line."""

    def run(self) -> int:
        from mobody.bench.speed import run_cost

        if self.steps < 1 or self.source_rows < 1:
            raise MobodyError("--steps and --source-rows must be at least 1")
        result = run_cost(self.algo, self.task, self.steps, self.source_rows)
        if self.json:
            print(json.dumps(result))
            return 0
        total = result["train_seconds"] + result["eval_seconds"]
        console.print(
            f"{result['algo']} on {result['task']}, {result['source_rows']} source rows,"
            f" {result['steps']} steps: peak memory {result['max_rss_mb']:.0f} MB;"
            f" evaluation {100 * result['eval_share']:.1f}% of train + eval time"
            f" ({result['eval_seconds']:.1f} s of {total:.1f} s)",
            highlight=False,
        )
        return 0


@dataclasses.dataclass(frozen=True)
class BenchCollect:
    """Env steps/s of dataset collection (vectorised envs, jitted policy)."""

    task: str = "halfcheetah-gravity-0.5"
    """Task whose source robot collects."""
    transitions: int = 50_000
    """Transitions to collect (after a warm-up)."""
    num_envs: int = 16
    """Envs stepped in lockstep."""
    json: bool = False
    """Print one JSON line."""

    def run(self) -> int:
        from mobody.bench.speed import measure_collection

        if self.transitions < 1 or self.num_envs < 1:
            raise MobodyError("--transitions and --num-envs must be at least 1")
        result = measure_collection(self.task, self.transitions, self.num_envs)
        if self.json:
            print(json.dumps(result))
        else:
            console.print(
                f"collection on {result['task']} with {result['num_envs']} envs:"
                f" {result['steps_per_sec']:.0f} env steps/s ({result['transitions']} transitions)",
                highlight=False,
            )
        return 0
