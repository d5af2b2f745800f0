"""Runs that differ only in their seed, trained as one vmapped program (`mobody train --seeds`)."""

from __future__ import annotations

import contextlib
import dataclasses
import time
import typing
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from mobody.chunks import make_chunk, periodic_in_blocks
from mobody.errors import MobodyError
from mobody.locks import exclusive_lock
from mobody.train.run import Run, RunResult, Session
from mobody.train.rundir import RUN_LOCK


class SeedGroup:
    """Runs that differ only in their seed, trained as one program: every chunk is the algorithm's
    chunk vmapped over the seeds (one compilation and one dispatch for all of them, what fills a
    GPU), after which each run evaluates, logs and checkpoints its own state in its own run
    directory, as it would alone. A resumed group first brings any seed that is a chunk behind
    (a kill between two seeds' checkpoints) up to the others, on its own.

    The results equal separate runs' to float rounding, not bit for bit: XLA's batched kernels
    sum in another order (about 1e-7 per step, which training can amplify). Configs may differ in
    their `*_seed` fields (per-seed pretrained models: the models are vmapped too).
    """

    def __init__(self, runs: list[Run]):
        if not runs:
            raise MobodyError("a seed group needs at least one run")
        first = runs[0]
        for run in runs[1:]:
            same = (run.algo_name, run.task) == (first.algo_name, first.task)
            same = same and _without_seeds(run.config) == _without_seeds(first.config)
            same = same and dataclasses.replace(run.train_config, seed=0) == dataclasses.replace(
                first.train_config, seed=0
            )
            if not same:
                raise MobodyError(
                    f"{run.run_dir} and {first.run_dir} differ in more than their seed: not one group"
                )
            shapes = {n: (len(d), d.obs_dim) for n, d in run.datasets.items()}
            if shapes != {n: (len(d), d.obs_dim) for n, d in first.datasets.items()}:
                raise MobodyError(f"{run.run_dir} and {first.run_dir} train on datasets of other sizes")
        seeds = [run.train_config.seed for run in runs]
        if len(set(seeds)) != len(seeds):
            raise MobodyError(f"a seed group names a seed twice: {seeds}")
        self.runs = runs

    def run(self, progress: Callable[[int, int, dict], None] | None = None) -> list[RunResult]:
        with contextlib.ExitStack() as stack:
            for run in self.runs:
                run.run_dir.mkdir(parents=True, exist_ok=True)
                stack.enter_context(exclusive_lock(run.run_dir / RUN_LOCK, f"run directory {run.run_dir}"))
            sessions: list[Session] = []
            try:
                for run in self.runs:
                    sessions.append(run._open())
                return self._train(sessions, progress)
            finally:
                for session in sessions:
                    session.close()

    def _train(self, sessions: list[Session], progress) -> list[RunResult]:
        first, train = self.runs[0], self.runs[0].train_config
        if all(session.step >= train.steps for session in sessions):
            finished = [run.saved_result() for run in self.runs]
            if all(result is not None for result in finished):
                return finished  # a finished group resumed: its results, not second final evaluations
        ahead = max(session.step for session in sessions)
        for run, session in zip(self.runs, sessions, strict=True):
            while session.step < ahead:  # a seed left a chunk behind: it catches up alone
                length = min(run._next_length(session), ahead - session.step)
                chunk = session.compiled(
                    make_chunk(run.algo, run.config, run.spec, length, start=session.step),
                    session.state, session.buffers, session.models, session.chunk_key,
                )  # fmt: skip
                new_state, metrics = chunk(
                    session.state, session.buffers, session.models, session.key_at(session.step)
                )
                run._advance(session, new_state, {k: float(v) for k, v in metrics.items()}, length)
        buffers, buffer_axes = _stack_shared([session.buffers for session in sessions])
        models = _stack([session.models for session in sessions])
        for session in sessions:  # one copy of the rows, not one per seed
            session.buffers = None
        chunks: dict[tuple[int, bool], Callable] = {}
        n = len(sessions)

        def report(**marks):
            scores = [session.evaluations[-1]["eval_score"] for session in sessions]
            progress(sessions[0].step, train.steps, {"eval_score": float(np.mean(scores)), **marks})

        if progress is not None and sessions[0].step > 0 and all(s.evaluations for s in sessions):
            report(resumed=True)  # the bar starts where the seeds are
        while sessions[0].step < train.steps:
            length = first._next_length(sessions[0])
            states = _stack([session.state for session in sessions])
            keys = jnp.stack([session.key_at(session.step) for session in sessions])
            step = sessions[0].step
            form = (length, periodic_in_blocks(first.algo, first.config, length, step))
            if form not in chunks:
                chunk = make_chunk(
                    first.algo, first.config, first.spec, length, jit=False, seed_axis="seeds", start=step
                )
                vmapped = jax.jit(jax.vmap(chunk, in_axes=(0, buffer_axes, 0, 0), axis_name="seeds"))
                chunks[form] = sessions[0].compiled(vmapped, states, buffers, models, keys)
            start = time.perf_counter()
            new_states, metrics = chunks[form](states, buffers, models, keys)
            metrics = jax.tree.map(np.asarray, metrics)
            elapsed = time.perf_counter() - start
            for i, (run, session) in enumerate(zip(self.runs, sessions, strict=True)):
                session.timings["train_seconds"] += elapsed
                session.timings["vmapped_seeds"] = n
                state = jax.tree.map(lambda x, i=i: x[i], new_states)
                run._advance(session, state, {k: float(v[i]) for k, v in metrics.items()}, length)
            if progress is not None:
                report()
        return [
            run._finish(session.policy, session.state, session.models, session.evaluations, session.timings)
            for run, session in zip(self.runs, sessions, strict=True)
        ]


def _without_seeds(config):
    """The config with every `*_seed` field (a pretrained artifact's seed) at 0."""
    changes = {f.name: 0 for f in dataclasses.fields(config) if f.name.endswith("_seed")}
    return dataclasses.replace(config, **changes)


def _stack(trees: list):
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def _stack_shared(trees: list) -> tuple[typing.Any, typing.Any]:
    """(tree, vmap axes): a leaf equal in every tree (the datasets, unless a seed's setup changed
    it, as DARA's relabelled rewards) stays one array (axis None); the others are stacked over the
    seeds (axis 0)."""
    leaves = [jax.tree.leaves(tree) for tree in trees]
    treedef = jax.tree.structure(trees[0])
    merged, axes = [], []

    def same(a, b) -> bool:
        return a is b or (a.shape == b.shape and a.dtype == b.dtype and bool(jnp.array_equal(a, b)))

    for column in zip(*leaves, strict=True):
        if all(same(leaf, column[0]) for leaf in column):
            merged.append(column[0])
            axes.append(None)
        else:
            merged.append(jnp.stack(column))
            axes.append(0)
    return jax.tree.unflatten(treedef, merged), jax.tree.unflatten(treedef, axes)
