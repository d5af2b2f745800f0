"""`mobody train --seeds`: several seeds as one vmapped program, each in its own run directory."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from mobody.cli import main

TASK = "hopper-gravity-0.5"


def metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def assert_close_runs(grouped: Path, alone: Path, rtol: float = 1e-4) -> None:
    """The same config.json, the same step-0 evaluation, and every later number equal to `rtol`."""
    a, b = json.loads((grouped / "config.json").read_text()), json.loads((alone / "config.json").read_text())
    assert a == b
    lines_a, lines_b = metrics(grouped), metrics(alone)
    assert [m["step"] for m in lines_a] == [m["step"] for m in lines_b]
    assert lines_a[0] == lines_b[0]  # before any update: exactly equal
    for x, y in zip(lines_a, lines_b, strict=True):
        assert x.keys() == y.keys()
        for key in y:
            assert x[key] == pytest.approx(y[key], rel=rtol, abs=1e-6), (key, x["step"])
    final_a = json.loads((grouped / "result.json").read_text())
    final_b = json.loads((alone / "result.json").read_text())
    assert final_a["final_score"] == pytest.approx(final_b["final_score"], rel=rtol)
    assert final_a["timings"]["vmapped_seeds"] >= 2 and "vmapped_seeds" not in final_b["timings"]


@pytest.mark.parametrize("algo", ["td3bc", pytest.param("mobody", marks=pytest.mark.slow)])
def test_seeds_trained_as_one_program_equal_separate_runs(algo, tmp_path, monkeypatch):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    base = ["train", "--algo", algo, "--task", TASK, "--preset", "smoke"]
    assert main(base + ["--seeds", "0,1", "--out", str(tmp_path / "group")]) == 0
    for seed in (0, 1):
        assert main(base + ["--seed", str(seed), "--out", str(tmp_path / f"alone{seed}")]) == 0
        assert_close_runs(tmp_path / "group" / f"s{seed}", tmp_path / f"alone{seed}")


def test_a_group_resumes_with_a_seed_a_chunk_behind(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    group = tmp_path / "group"
    base = ["train", "--algo", "td3bc", "--task", TASK, "--preset", "smoke"]
    assert main(base + ["--seeds", "0,1", "--out", str(group)]) == 0
    reference = {seed: metrics(group / f"s{seed}") for seed in (0, 1)}
    # as after a kill between the two seeds' last checkpoints: s1 is back at step 100
    for seed in (0, 1):
        (group / f"s{seed}" / "result.json").unlink()
    import shutil

    shutil.rmtree(group / "s1" / "checkpoints" / "200")
    capsys.readouterr()
    assert main(["train", "--resume", str(group / "s0"), str(group / "s1")]) == 0
    assert "step 200/200" in capsys.readouterr().err  # the bar shows where the resumed seeds are
    for seed in (0, 1):
        again = metrics(group / f"s{seed}")
        assert [m["step"] for m in again] == [0, 100, 200]
        for x, y in zip(again, reference[seed], strict=True):
            assert x["eval_score"] == pytest.approx(y["eval_score"], rel=1e-4)
        assert (group / f"s{seed}" / "result.json").exists()
    # a finished group resumed again reports its results without evaluating or writing them again
    results = {seed: (group / f"s{seed}" / "result.json").read_text() for seed in (0, 1)}
    assert main(["train", "--resume", str(group / "s0"), str(group / "s1")]) == 0
    assert {seed: (group / f"s{seed}" / "result.json").read_text() for seed in (0, 1)} == results


def test_bad_seed_groups_are_refused_before_anything_is_written(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    base = ["train", "--algo", "td3bc", "--task", TASK, "--preset", "smoke"]
    assert main(base + ["--seeds", "0,0", "--out", str(tmp_path / "a")]) == 2
    assert main(base + ["--seeds", "0,1", "--seed", "3", "--out", str(tmp_path / "b")]) == 2
    (tmp_path / "c" / "s1").mkdir(parents=True)
    (tmp_path / "c" / "s1" / "notes.txt").write_text("mine")
    assert main(base + ["--seeds", "0,1", "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert "twice" in err and "no --seed or --resume" in err and "is not a mobody run directory" in err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["s1"]
    assert main(base + ["--out", str(tmp_path / "d")]) == 0
    assert (
        main(["train", "--algo", "iql", "--task", TASK, "--preset", "smoke", "--out", str(tmp_path / "e")])
        == 0
    )
    assert main(["train", "--resume", str(tmp_path / "d"), str(tmp_path / "e")]) == 2
    assert "differ in more than their seed" in capsys.readouterr().err
    assert main(base + ["--seeds", "0,1", "--out", str(tmp_path / "d")]) == 2  # not nested in a run
    assert "is a run directory" in capsys.readouterr().err and not (tmp_path / "d" / "s0").exists()


def test_a_periodic_phase_stays_a_branch_when_seeds_are_vmapped(tmp_path, monkeypatch):
    """Chunks whose length is not a multiple of the rollout period decide per step whether the
    rollouts are due; vmapped over seeds that test must stay one branch for all of them (a
    batched one would turn into a select and run the rollouts at every step)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mobody.algos import mobody
    from mobody.algos.base import Spec
    from mobody.train import make_chunk

    config = dataclasses.replace(mobody.smoke(mobody.Config()), rollout_period=30)
    spec = Spec(11, 3, 100, TASK)
    rng = np.random.default_rng(0)
    rows = {
        "observations": rng.normal(size=(400, 11)), "actions": rng.uniform(-1, 1, (400, 3)),
        "rewards": rng.normal(size=400), "next_observations": rng.normal(size=(400, 11)),
        "terminals": np.zeros(400), "next_observation_missing": np.zeros(400),
    }  # fmt: skip
    buffers = {d: {k: jnp.asarray(v, jnp.float32) for k, v in rows.items()} for d in ("source", "target")}
    dynamics = mobody.artifacts(config)["dynamics"].untrained(11, 3, jax.random.PRNGKey(0))
    states = [mobody.init(config, spec, jax.random.PRNGKey(s)) for s in (0, 1)]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *states)
    models = jax.tree.map(lambda x: jnp.stack([x, x]), {"dynamics": dynamics})
    chunk = make_chunk(mobody, config, spec, 40, jit=False, seed_axis="seeds")
    vmapped = jax.vmap(chunk, in_axes=(0, None, 0, 0), axis_name="seeds")
    jaxpr = str(jax.make_jaxpr(vmapped)(stacked, buffers, models, jax.random.split(jax.random.PRNGKey(3), 2)))
    assert "cond[" in jaxpr and "pmax" in jaxpr
    # and the group trains as separate runs do with such a period
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    base = ["train", "--algo", "mobody", "--task", TASK, "--preset", "smoke", "--mobody.rollout-period", "30"]
    assert main(base + ["--seeds", "0,1", "--out", str(tmp_path / "group")]) == 0
    assert main(base + ["--seed", "1", "--out", str(tmp_path / "alone1")]) == 0
    assert_close_runs(tmp_path / "group" / "s1", tmp_path / "alone1")
