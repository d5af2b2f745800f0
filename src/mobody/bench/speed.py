"""Throughput of an algorithm's compiled update loop alone, on synthetic data of a task's dims.

Mirrors `shared/bench/torch_policy_step.py`: 200,000 source and 5,000 target rows, the
algorithm's default batch composition, default networks. Timing starts after compilation and
a warm-up chunk, and covers whole scanned chunks, so it is what a training run sustains
between evaluations.
"""

from __future__ import annotations

import json
import time

import jax
import numpy as np

from mobody.algos.base import Spec
from mobody.algos.protocol import untrained_models
from mobody.algos.registry import ALGORITHMS
from mobody.chunks import make_chunk, make_step
from mobody.envs import get_task

SOURCE_ROWS, TARGET_ROWS = 200_000, 5_000


def synthetic_buffers(obs_dim: int, act_dim: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)

    def rows(n):
        return {
            "observations": jax.numpy.asarray(rng.normal(size=(n, obs_dim)), np.float32),
            "actions": jax.numpy.asarray(rng.uniform(-1, 1, (n, act_dim)), np.float32),
            "rewards": jax.numpy.asarray(rng.normal(size=n), np.float32),
            "next_observations": jax.numpy.asarray(rng.normal(size=(n, obs_dim)), np.float32),
            "terminals": jax.numpy.zeros(n, np.float32),
        }

    return {"source": rows(SOURCE_ROWS), "target": rows(TARGET_ROWS)}


def measure(algo_name: str, task: str, steps: int = 5_000, chunk: int = 1_000, config=None) -> dict:
    """steps/s of the scanned update loop (after compilation and one warm-up chunk)."""
    algo = ALGORITHMS[algo_name]
    config = algo.Config() if config is None else config
    robot = get_task(task).robot_spec
    spec = Spec(robot.obs_dim, robot.act_dim, total_steps=1_000_000, task=get_task(task).name)
    # e.g. MOBODY: an untrained dynamics model for its rollouts (a step costs the same)
    models = untrained_models(algo, config, spec, jax.random.PRNGKey(3))
    buffers = algo.setup(
        config, spec, synthetic_buffers(spec.obs_dim, spec.act_dim), models, jax.random.PRNGKey(4)
    )
    state = algo.attach(config, spec, algo.init(config, spec, jax.random.PRNGKey(0)), models)
    chunk = min(chunk, steps)
    if algo.period(config):
        chunk = algo.period(config)  # a whole period per chunk: the periodic phase is amortised
    flops = step_flops(algo, config, spec, state, buffers)
    run = make_chunk(algo, config, spec, chunk)
    start = time.perf_counter()
    state, metrics = run(state, buffers, models, jax.random.PRNGKey(1))
    jax.block_until_ready(state)
    compile_seconds = time.perf_counter() - start
    chunks = max(1, steps // chunk)
    start = time.perf_counter()
    for i in range(chunks):
        state, metrics = run(state, buffers, models, jax.random.PRNGKey(2 + i))
    jax.block_until_ready(state)
    seconds = time.perf_counter() - start
    batch = sum(draw[1] for draw in algo.draws(config).values()) + getattr(config, "model_batch", 0)
    return {
        "algo": algo_name,
        "impl": "mobody-jax",
        "task": get_task(task).name,
        "obs_dim": spec.obs_dim,
        "act_dim": spec.act_dim,
        "batch": batch,
        "steps": chunks * chunk,
        "steps_per_sec": chunks * chunk / seconds,
        "compile_and_first_chunk_seconds": compile_seconds,
        "flops_per_step": flops,
        "gflops_per_sec": None if flops is None else flops * chunks * chunk / seconds / 1e9,
        "backend": jax.default_backend(),
    }


def step_flops(algo, config, spec: Spec, state, buffers) -> float | None:
    """FLOPs of one compiled update step as XLA counts them (None where the backend does not say).

    XLA counts both branches of a `lax.cond` (BOSA's delayed actor step), so for an algorithm
    with one the count is an upper bound of the average step.
    """
    step = jax.jit(make_step(algo, config, spec))
    try:
        analysis = step.lower(state, buffers, jax.random.PRNGKey(0)).compile().cost_analysis()
    except Exception:  # noqa: BLE001 - an optional figure; some backends do not implement it
        return None
    if isinstance(analysis, list | tuple):
        analysis = analysis[0] if analysis else {}
    flops = (analysis or {}).get("flops")
    return float(flops) if flops and flops > 0 else None


def matmul_rate(rows: int = 256, width: int = 750, repeats: int = 200) -> float:
    """GFLOP/s of this machine's fp32 matmul at BOSA's CVAE shape ((rows, width) x (width, width)),
    a chain of `repeats` products in one compiled call: the reference for `gflops_per_sec`."""
    x = jax.numpy.ones((rows, width), jax.numpy.float32) / width
    w = jax.numpy.eye(width, dtype=jax.numpy.float32)

    @jax.jit
    def chain(x, w):
        return jax.lax.fori_loop(0, repeats, lambda _, h: h @ w, x)

    jax.block_until_ready(chain(x, w))
    best = 0.0
    for _ in range(3):
        start = time.perf_counter()
        jax.block_until_ready(chain(x, w))
        best = max(best, 2.0 * rows * width * width * repeats / (time.perf_counter() - start) / 1e9)
    return best


def run_cost(
    algo_name: str, task: str, steps: int = 20_000, source_rows: int = 1_000_000, seed: int = 0
) -> dict:
    """Peak memory and evaluation share of a default-configured training run.

    Trains `algo_name` with its default config and the default evaluation schedule (10 target
    episodes every 5,000 steps) on a synthetic source dataset of `source_rows` transitions
    (1M = D4RL size) plus 5,000 target rows, in a temporary run directory.
    """
    import tempfile

    from mobody.data.dataset import Dataset
    from mobody.train import Run, TrainConfig

    robot = get_task(task).robot_spec
    rng = np.random.default_rng(seed)

    def dataset(n: int) -> Dataset:
        obs = rng.normal(size=(n + 1, robot.obs_dim)).astype(np.float32)
        timeouts = (np.arange(n) % 1000) == 999
        timeouts[-1] = True
        return Dataset(
            observations=obs[:-1],
            actions=rng.uniform(-1, 1, (n, robot.act_dim)).astype(np.float32),
            rewards=rng.normal(size=n).astype(np.float32),
            next_observations=obs[1:],
            terminals=np.zeros(n, bool),
            timeouts=timeouts,
        )

    datasets = {"source": dataset(source_rows), "target": dataset(TARGET_ROWS)}
    algo = ALGORITHMS[algo_name]
    train = TrainConfig(steps=steps, final_eval_episodes=10, seed=seed)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as directory:
        result = Run(directory + "/run", algo_name, task, algo.Config(), train, datasets).run()
        timings = json.loads((result.run_dir / "result.json").read_text())["timings"]
    wall = time.perf_counter() - start
    periodic = timings["train_seconds"] + timings["eval_seconds"]
    return {
        "algo": algo_name,
        "task": get_task(task).name,
        "source_rows": source_rows,
        "steps": steps,
        "wall_seconds": wall,
        "train_seconds": timings["train_seconds"],
        "eval_seconds": timings["eval_seconds"],
        "eval_share": timings["eval_seconds"] / periodic,
        "max_rss_mb": timings["max_rss_mb"],
    }


def measure_sac(task: str, steps: int = 3_000, chunk: int = 1_000) -> dict:
    """Updates/s of the behaviour-policy SAC (the scanned update chunk of `mobody data make`)."""
    from mobody import sac

    robot = get_task(task).robot_spec
    agent = sac.SAC(sac.Config(), robot.obs_dim, robot.act_dim)
    state = agent.init(jax.random.PRNGKey(0))
    buffers = synthetic_buffers(robot.obs_dim, robot.act_dim)["source"]
    chunk = min(chunk, steps)
    run = sac.replay_update_chunk(agent, 256, chunk)
    state, _ = run(state, buffers, SOURCE_ROWS, jax.random.PRNGKey(1))
    jax.block_until_ready(state)
    chunks = max(1, steps // chunk)
    start = time.perf_counter()
    for i in range(chunks):
        state, _ = run(state, buffers, SOURCE_ROWS, jax.random.PRNGKey(2 + i))
    jax.block_until_ready(state)
    seconds = time.perf_counter() - start
    return {
        "algo": "sac",
        "impl": "mobody-jax",
        "task": get_task(task).name,
        "obs_dim": robot.obs_dim,
        "act_dim": robot.act_dim,
        "batch": 256,
        "steps": chunks * chunk,
        "steps_per_sec": chunks * chunk / seconds,
    }


def measure_collection(task: str, transitions: int = 50_000, num_envs: int = 16) -> dict:
    """Env steps/s of dataset collection with a (random-init) SAC actor on `num_envs` envs."""
    from mobody import sac
    from mobody.data.behavior import sampling_policy
    from mobody.data.collect import collect

    robot = get_task(task).robot_spec
    agent = sac.SAC(sac.Config(), robot.obs_dim, robot.act_dim)
    state = agent.init(jax.random.PRNGKey(0))
    policy = sampling_policy(agent, state.actor_params, jax.random.PRNGKey(1))
    collect(task, "source", policy, size=min(2_000, transitions), num_envs=num_envs)  # compile, warm up
    start = time.perf_counter()
    dataset = collect(task, "source", policy, size=transitions, num_envs=num_envs)
    seconds = time.perf_counter() - start
    return {
        "task": get_task(task).name,
        "num_envs": num_envs,
        "transitions": len(dataset),
        "steps_per_sec": len(dataset) / seconds,
    }


TORCH_ALGOS = ("td3bc", "iql", "dara", "mobody")
"""Algorithms `shared/bench/torch_policy_step.py` implements."""


def torch_comparator(script: str, python: str, args: list) -> dict:
    """The JSON result (with `steps_per_sec`) of a PyTorch-eager comparator script run by `python`
    (an interpreter that has torch): `torch_policy_step.py ALGO OBS ACT STEPS` or
    `torch_dynamics_step.py OBS ACT STEPS`."""
    import subprocess

    command = [python, script, *map(str, args)]
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode != 0 or not lines:
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"{' '.join(command)} failed: {tail[0]}")
    return json.loads(lines[-1])


def measure_dynamics(model: str, task: str, steps: int = 300) -> dict:
    """Ensemble gradient steps/s of dynamics training: MOBODY's `latent` model or MOPO's `gaussian`."""
    robot = get_task(task).robot_spec
    if model == "latent":
        from mobody.dynamics.latent import Config, measure_steps_per_second
    else:
        from mobody.dynamics.gaussian import Config, measure_steps_per_second
    rate = measure_steps_per_second(Config(), robot.obs_dim, robot.act_dim, steps)
    return {"model": model, "task": get_task(task).name, "obs_dim": robot.obs_dim,
            "act_dim": robot.act_dim, "steps": steps, "steps_per_sec": rate}  # fmt: skip
