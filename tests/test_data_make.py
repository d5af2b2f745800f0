"""Local dataset builds: SAC pieces, vectorised collection, `make` determinism and the store."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mobody import sac
from mobody.cli import main
from mobody.data import load_hdf5, summary, validate
from mobody.data.behavior import BehaviorConfig, Level, _choose, sampling_policy
from mobody.data.collect import collect
from mobody.data.levels import source_level, target_level
from mobody.data.make import MakeConfig, make_datasets
from mobody.errors import MobodyError
from mobody.nets import sample_tanh_gaussian

TASK = "hopper-gravity-2.0"
TINY_SAC = sac.Config(hidden_dims=(16, 16))
TINY = MakeConfig(
    source_size=900,
    target_size=300,
    source_training=BehaviorConfig(
        max_env_steps=400,
        random_steps=200,
        chunk=100,
        eval_every=200,
        eval_episodes=2,
        batch_size=32,
        sac=TINY_SAC,
    ),
    target_training=BehaviorConfig(
        max_env_steps=200,
        random_steps=0,
        chunk=100,
        eval_every=100,
        eval_episodes=2,
        batch_size=32,
        sac=TINY_SAC,
    ),
    num_envs=3,
)


@pytest.fixture
def data_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    return tmp_path / "store"


def test_tanh_gaussian_log_prob_matches_change_of_variables():
    mean = jnp.array([[0.3, -1.2], [2.0, 0.0]])
    log_std = jnp.array([[-0.5, 0.2], [0.1, -2.0]])
    key = jax.random.PRNGKey(0)
    action, log_prob = sample_tanh_gaussian(mean, log_std, key)
    noise = np.asarray(jax.random.normal(key, mean.shape))
    u = np.asarray(mean) + np.exp(np.asarray(log_std)) * noise
    std = np.exp(np.asarray(log_std))
    normal = -0.5 * ((u - np.asarray(mean)) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    expected = (normal - np.log(1 - np.tanh(u) ** 2)).sum(-1)
    np.testing.assert_allclose(np.asarray(action), np.tanh(u), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(log_prob), expected, rtol=1e-4, atol=1e-4)


def test_sac_update_moves_every_parameter_and_temperature_direction():
    agent = sac.SAC(TINY_SAC, 4, 2)
    state = agent.init(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    batch = {
        "observations": jnp.asarray(rng.normal(size=(32, 4)), jnp.float32),
        "actions": jnp.asarray(rng.uniform(-1, 1, (32, 2)), jnp.float32),
        "rewards": jnp.asarray(rng.normal(size=32), jnp.float32),
        "next_observations": jnp.asarray(rng.normal(size=(32, 4)), jnp.float32),
        "terminals": jnp.zeros(32),
    }
    new, metrics = jax.jit(agent.update)(state, batch, jax.random.PRNGKey(1))
    assert all(np.isfinite(float(v)) for v in metrics.values())
    for name in ("actor_params", "critic_params", "target_critic_params"):
        before, after = jax.tree.leaves(getattr(state, name)), jax.tree.leaves(getattr(new, name))
        assert all(not np.allclose(a, b) for a, b in zip(before, after, strict=True)), name
    # a fresh policy's entropy is above the target -|A| = -2, so the temperature must fall
    assert float(metrics["entropy"]) > -2.0 and float(new.log_alpha) < float(state.log_alpha)


def test_the_kept_state_is_the_one_choose_picks_whatever_the_band_and_returns():
    from mobody.data.behavior import Evaluation, _Closest

    rng = np.random.default_rng(0)
    for trial in range(300):
        low, high = sorted(rng.uniform(0, 200, 2))
        level = Level(
            target_return=float(rng.uniform(low - 20, high + 20)), low=low, high=high, definition="t"
        )
        returns = rng.uniform(-50, 250, rng.integers(1, 8))
        returns[rng.random(len(returns)) < 0.1] = (
            np.nan
        )  # a diverged evaluation is never chosen over a finite one
        evaluations = [Evaluation(i, float(r), [float(r)]) for i, r in enumerate(returns)]
        closest = _Closest(level)
        for i, e in enumerate(evaluations):
            closest.offer(i, e, state=i)
        index, _ = _choose(evaluations, level)
        assert closest.index == closest.state == index, (trial, level, returns)


def test_choose_prefers_the_first_checkpoint_in_band_else_the_closest():
    level = Level(target_return=100.0, low=90.0, high=110.0, definition="test")
    evals = [dataclasses.make_dataclass("E", ["mean_return"])(r) for r in (10.0, 95.0, 105.0)]
    assert _choose(evals, level) == (1, True)
    evals = [dataclasses.make_dataclass("E", ["mean_return"])(r) for r in (10.0, 80.0, 130.0)]
    assert _choose(evals, level) == (1, False)


def test_a_build_logged_to_a_file_says_each_evaluation_and_each_tenth_of_a_collection():
    import io

    from rich.console import Console

    from mobody.progress import phase_bars

    log = io.StringIO()
    with phase_bars(Console(file=log, force_terminal=False, width=120)) as reporter:
        for done in range(0, 1_000_001, 1000):  # a collection: no info, a call per chunk
            reporter("source data", done, 1_000_000)
        for done in (1000, 2000, 2000, 3000):
            reporter("target policy", done, 3000, f"eval return {done // 100}")
    lines = [line for line in log.getvalue().splitlines() if ": " in line and "━" not in line]
    collected = [line for line in lines if line.startswith("source data")]
    assert [line.split()[2] for line in collected] == [f"{k * 100_000}/1000000" for k in range(11)]
    assert all(line.endswith(" s)") for line in lines)
    assert [line.split(" (")[0] for line in lines if line.startswith("target")] == [
        "target policy: 1000/3000 eval return 10",
        "target policy: 2000/3000 eval return 20",
        "target policy: 3000/3000 eval return 30",
    ]


def test_levels_follow_the_documented_definitions():
    level = source_level("hopper", MakeConfig())
    assert level.target_return == pytest.approx(-20.272305 + 0.443 * (3234.3 + 20.272305))
    assert level.low < level.target_return < level.high
    target = target_level("walker2d-friction-0.5", MakeConfig())
    assert target.target_return == pytest.approx(10.079455055289959 + 0.5 * (4229.348 - 10.079455055289959))
    assert target.low == pytest.approx(10.079455055289959 + 0.4 * (4229.348 - 10.079455055289959))


def test_collect_exact_size_grouped_episodes_and_real_terminations():
    agent = sac.SAC(TINY_SAC, 11, 3)
    state = agent.init(jax.random.PRNGKey(0))
    policy = sampling_policy(agent, state.actor_params, jax.random.PRNGKey(1))
    dataset = collect(TASK, "target", policy, size=700, num_envs=4, seed=3)
    assert len(dataset) == 700
    validate(dataset, TASK)  # grouped episodes: next_obs[i] == obs[i+1] inside every episode
    assert dataset.terminals.sum() > 0, "a random hopper falls"
    assert dataset.terminals[-1] or dataset.timeouts[-1]
    assert not dataset.next_observation_missing.any()
    fresh_policy = sampling_policy(agent, state.actor_params, jax.random.PRNGKey(1))
    again = collect(TASK, "target", fresh_policy, size=700, num_envs=4, seed=3)
    assert again.checksum() == dataset.checksum()  # same policy noise and env seeds, same data


def _sequential_episodes(policy, env_seed: int, count: int) -> list[dict[str, np.ndarray]]:
    """The first `count` episodes of one env run alone from `env_seed` (a deterministic policy)."""
    from mobody.envs import make

    env = make(TASK, "target")
    obs, episodes = env.reset(seed=env_seed)[0], []
    while len(episodes) < count:
        rows = {"observations": [], "rewards": [], "terminals": []}
        while True:
            action = np.asarray(policy(obs[None].astype(np.float32)), np.float32)[0]
            next_obs, reward, terminated, truncated, _ = env.step(action)
            rows["observations"].append(obs.astype(np.float32))
            rows["rewards"].append(np.float32(reward))
            rows["terminals"].append(terminated)
            obs = next_obs
            if terminated or truncated:
                break
        episodes.append({k: np.asarray(v) for k, v in rows.items()})
        obs = env.reset()[0]
    env.close()
    return episodes


def test_collect_takes_episodes_in_a_fixed_order_not_as_they_finish():
    """Episode k of every env before any env's episode k + 1 (env 0, 1, ...), whatever their
    lengths: the rows are those of each env's own episodes, run alone, in that order, cut to size
    (taking episodes as they finished favoured the short ones)."""
    weights = np.linspace(-1.0, 1.0, 11 * 3, dtype=np.float32).reshape(11, 3)

    def policy(obs):  # deterministic, 53-61 steps an episode; row by row (a matmul's rounding
        return np.tanh(0.05 * (obs[:, :, None] * weights).sum(axis=1) + 0.1)  # depends on the batch)

    num_envs, size, seed = 3, 250, 5
    dataset = collect(TASK, "target", policy, size, num_envs=num_envs, seed=seed)
    alone = [_sequential_episodes(policy, seed + i, 4) for i in range(num_envs)]
    order = [alone[i][k] for k in range(4) for i in range(num_envs)]
    lengths = [len(e["rewards"]) for e in order]
    assert len(set(lengths[:num_envs])) > 1, "the envs' first episodes differ in length"
    expected = {k: np.concatenate([e[k] for e in order])[:size] for k in order[0]}
    np.testing.assert_array_equal(dataset.observations, expected["observations"])
    np.testing.assert_array_equal(dataset.rewards, expected["rewards"])
    np.testing.assert_array_equal(dataset.terminals[:-1], expected["terminals"][:-1])
    taken = int(np.searchsorted(np.cumsum(lengths), size)) + 1
    collection = dataset.metadata["collection"]
    assert collection["order"] == "round_robin" and collection["episodes"] == taken
    returns = [float(e["rewards"].sum()) for e in order[:taken]]
    assert collection["episode_return_mean"] == pytest.approx(np.mean(returns), rel=1e-5)


def test_data_collected_in_the_order_episodes_finished_is_moved_aside_and_collected_again(data_dir):
    """Data made before the fixed order (no `collection.order`) is not kept by `make`: it is moved
    beside itself and collected again from the stored policy, with no training."""
    from mobody.data.hdf5 import save_hdf5
    from mobody.data.stored import STALE_SUFFIX, collected_in_order

    first = make_datasets(TASK, preset="tiny", seed=0, config=TINY)
    assert collected_in_order(first.target.metadata)
    old = load_hdf5(first.target_path)
    del old.metadata["collection"]["order"]  # as mobody wrote it before
    save_hdf5(old, first.target_path)
    old_bytes = first.target_path.read_bytes()
    assert not collected_in_order(load_hdf5(first.target_path).metadata)
    again = make_datasets(TASK, preset="tiny", seed=0, config=TINY)
    aside = first.target_path.with_name(first.target_path.name + STALE_SUFFIX)
    assert again.built == [f"target data collected again (the old rows: {aside.name})", "target data"]
    assert aside.read_bytes() == old_bytes
    assert again.target.checksum() == first.target.checksum()  # the same policy, the same rows
    assert collected_in_order(load_hdf5(first.target_path).metadata)
    assert make_datasets(TASK, preset="tiny", seed=0, config=TINY).built == []


def test_a_run_on_a_named_pair_of_the_old_episode_order_is_warned(data_dir, caplog):
    from mobody.data.hdf5 import save_hdf5
    from mobody.data.make import dataset_name
    from mobody.data.pairs import training_pair

    first = make_datasets(TASK, preset="tiny", seed=0, config=TINY)
    name = dataset_name("tiny", 0, TINY)
    training_pair(TASK, name=name)
    assert "order its episodes finished" not in caplog.text
    old = load_hdf5(first.source_path)
    del old.metadata["collection"]["order"]
    save_hdf5(old, first.source_path)
    pair = training_pair(TASK, name=name)  # trained on as it is (a run may be resuming on it)
    assert pair["source"].checksum() == first.source.checksum()
    assert "the source data of pair" in caplog.text and "order its episodes finished" in caplog.text


def test_a_withdrawn_policy_in_the_store_and_its_data_are_moved_aside_not_used(data_dir, monkeypatch):
    """A policy file mobody shipped and withdrew (by its sha256: its name is its replacement's) is
    not used from a store that copied it, nor the data it collected: both moved aside, rebuilt."""
    import hashlib

    from mobody.data import policy_files
    from mobody.data.stored import WITHDRAWN_SUFFIX

    first = make_datasets(TASK, preset="tiny", seed=0, config=TINY)
    policy = next(data_dir.rglob(first.source.metadata["behavior"]["policy_file"]))
    digest = hashlib.sha256(policy.read_bytes()).hexdigest()
    monkeypatch.setitem(policy_files.WITHDRAWN_POLICIES, digest, "a test's withdrawn policy")
    again = make_datasets(TASK, preset="tiny", seed=0, config=TINY)
    data_aside = first.source_path.name + WITHDRAWN_SUFFIX
    assert again.built == [
        f"source data collected again (by a withdrawn policy: {data_aside})",
        f"source policy replaced (withdrawn: {policy.name + WITHDRAWN_SUFFIX})",
        "source policy",
        "source data",
    ]
    assert (first.source_path.parent / data_aside).is_file()
    assert policy.with_name(policy.name + WITHDRAWN_SUFFIX).is_file()
    assert policy.is_file()  # trained again (the same seed: the same policy, here)
    assert again.target.checksum() == first.target.checksum()  # the target's policy is not withdrawn


def test_make_is_deterministic_and_uses_the_store(data_dir):
    first = make_datasets(TASK, preset="tiny", seed=0, config=TINY)
    assert first.built == ["source policy", "source data", "target policy", "target data"]
    assert (len(first.source), len(first.target)) == (900, 300)
    assert first.source_path.exists() and first.target_path.exists()
    meta = first.target.metadata
    assert meta["origin"] == "made" and meta["domain"] == "target" and meta["task"] == TASK
    assert meta["behavior"]["warm_started_from_source"] is True
    assert "ODRL normalized 50" in meta["behavior"]["level_definition"]
    assert meta["checksum"] == first.target.checksum()

    again = make_datasets(TASK, preset="tiny", seed=0, config=TINY)
    assert again.built == []  # everything found in the store
    checksums = (first.source.checksum(), first.target.checksum())

    # regenerate from the saved behaviour policies only: same data, no training
    first.source_path.unlink()
    first.target_path.unlink()
    regenerated = make_datasets(TASK, preset="tiny", seed=0, config=TINY)
    assert regenerated.built == ["source data", "target data"]
    assert (regenerated.source.checksum(), regenerated.target.checksum()) == checksums

    # a full rebuild with the same seed gives the same datasets
    rebuilt = make_datasets(TASK, preset="tiny", seed=0, config=TINY, force=True)
    assert (rebuilt.source.checksum(), rebuilt.target.checksum()) == checksums
    other = make_datasets(TASK, preset="tiny", seed=1, config=TINY)
    assert other.source.checksum() != checksums[0]


def _continued(steps: int) -> MakeConfig:
    training = dataclasses.replace(TINY.source_training, continue_steps=steps)
    return dataclasses.replace(TINY, source_training=training)


def _params_equal(a, b) -> None:
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.slow  # six tiny SAC trainings; 60 s
def test_a_policy_that_missed_its_band_trains_on_from_its_checkpoint_as_one_longer_training(
    tmp_path, monkeypatch
):
    from mobody.data.make import _Build
    from mobody.data.policy_files import load_policy

    # the base policy (400 steps, far below hopper's medium band) keeps its training's checkpoint;
    # a continuation of 200 goes on from it and ends as one training of a 600-step budget does
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "a"))
    whole = make_datasets(TASK, preset="tiny", seed=0, config=_continued(200))
    assert whole.built[:2] == ["source policy", "source policy (continued, 200 more env steps)"]
    behavior = whole.source.metadata["behavior"]
    assert behavior["continued_env_steps"] == 200 and behavior["in_band"] is False
    assert behavior["trained_env_steps"] == 400 + 200
    assert behavior["continued_with"] == "the training's checkpoint"
    assert behavior["continued_from"].startswith("hopper-source-tiny-s0-")
    assert behavior["policy_file"] != behavior["continued_from"]
    assert whole.source.metadata["make"]["config"]["source_training"]["continue_steps"] == 200
    assert "(200 of them a continuation)" in summary.behaviour_level(whole.source.metadata)
    policies = tmp_path / "a" / "policies"
    assert (policies / f"{behavior['continued_from']}.partial").exists()  # still outside: kept
    longer = dataclasses.replace(
        TINY, source_training=dataclasses.replace(TINY.source_training, max_env_steps=600)
    )
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "one"))
    one = make_datasets(TASK, preset="tiny", seed=0, config=longer)
    assert one.source.metadata["behavior"]["evaluations"] == behavior["evaluations"]
    assert one.source.checksum() == whole.source.checksum()
    agent = _Build(TASK, "tiny", 0, TINY, False, None).agent("source")
    one_file = tmp_path / "one" / "policies" / one.source.metadata["behavior"]["policy_file"]
    _params_equal(load_policy(agent, policies / behavior["policy_file"])[0], load_policy(agent, one_file)[0])

    # a continuation of 100, then one of 200: the second trains the last 100 steps only
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "b"))
    make_datasets(TASK, preset="tiny", seed=0, config=_continued(100))
    resumed = make_datasets(TASK, preset="tiny", seed=0, config=_continued(200))
    assert resumed.built[0] == "source policy (continued, 200 more env steps)"
    assert resumed.source.checksum() == whole.source.checksum()
    assert resumed.target.checksum() == whole.target.checksum()  # warm-started from the same policy
    # a shorter one after a longer: its training went on past that budget; refused, not redone
    with pytest.raises(MobodyError, match="at env step 600, past this budget of 450 env steps"):
        make_datasets(TASK, preset="tiny", seed=0, config=_continued(50))

    # the base policy keeps its own name and data: a continuation never replaces it
    base = make_datasets(TASK, preset="tiny", seed=0, config=TINY)
    assert base.built == ["source data", "target policy", "target data"]
    assert base.source_path != whole.source_path
    # the same rows exactly when the longer training's closest evaluation is one of the first 400 steps
    chosen_before = whole.source.metadata["behavior"]["checkpoint_env_steps"] <= 400
    assert (base.source.checksum() == whole.source.checksum()) is chosen_before

    # no checkpoint left (a shipped policy, or one trained before they were kept): from the policy
    # with a fresh replay buffer, a training of its own, kept (one per base policy) while outside
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "c"))
    make_datasets(TASK, preset="tiny", seed=0, config=TINY)
    for kept in (tmp_path / "c" / "policies").glob("*.partial"):
        kept.unlink()
    fresh = make_datasets(TASK, preset="tiny", seed=0, config=_continued(200))
    behavior = fresh.source.metadata["behavior"]
    assert behavior["continued_with"] == "a fresh replay buffer" and behavior["continued_env_steps"] == 200
    assert behavior["trained_env_steps"] == 600
    # another training: it evaluates the policy it starts from, then every eval_every steps (env
    # steps counted from the base training's start, as the extended training's are)
    evaluated = [step for step, _ in behavior["evaluations"]]
    assert (
        evaluated == [400, 600]
        and behavior["evaluations"] != whole.source.metadata["behavior"]["evaluations"]
    )
    fresh_kept = tmp_path / "c" / "policies" / f"{behavior['continued_from']}.fresh.partial"
    assert fresh_kept.exists()
    # a longer one goes on in the same training: its first evaluations are the shorter one's
    longer = make_datasets(TASK, preset="tiny", seed=0, config=_continued(400)).source.metadata["behavior"]
    assert longer["evaluations"][:2] == behavior["evaluations"] and len(longer["evaluations"]) == 3
    assert longer["continued_env_steps"] == 400 and longer["trained_env_steps"] == 800


class Killed(Exception):
    pass


NEVER = Level(target_return=1e9, low=1e9, high=1e9 + 1, definition="never reached")


def _kill_at(step):
    def progress(steps, evaluation, metrics):
        if steps == step:
            raise Killed

    return progress


# hopper: killed in the random-action phase (its float64 actions must replay as stepped) and
# after it; ant: its reward reads derived positions, which the replay must also restore
@pytest.mark.parametrize(("task", "kills"), [(TASK, (200, 400)), ("ant-gravity-5.0", (400,))])
def test_a_killed_behaviour_training_resumes_where_it_stopped_and_ends_as_an_uninterrupted_one(
    tmp_path, task, kills
):
    from mobody.data.behavior import train_behavior
    from mobody.model_files import Checkpoint

    config = dataclasses.replace(TINY.source_training, max_env_steps=600, eval_every=200)
    whole = train_behavior(task, "source", NEVER, config, seed=3)
    seen: list[int] = []
    for kill in kills:
        checkpoint = Checkpoint(tmp_path / f"policy-{kill}.msgpack.partial", label="source policy")
        with pytest.raises(Killed):  # killed after the evaluation at `kill` (random actions until 200)
            train_behavior(
                task, "source", NEVER, config, seed=3, progress=_kill_at(kill), checkpoint=checkpoint
            )
        assert checkpoint.read()[0]["steps"] == kill
        if kill == 200:  # the random phase's episodes are the same on every machine
            assert checkpoint.read()[0]["episode"]["actions"]  # killed mid-episode
        seen.clear()
        resumed = train_behavior(
            task,
            "source",
            NEVER,
            config,
            seed=3,
            progress=lambda s, e, m: seen.append(s),
            checkpoint=checkpoint,
        )
        assert seen == list(range(kill + 100, 700, 100))  # only the steps after the checkpoint were trained
        assert [dataclasses.asdict(e) for e in resumed.evaluations] == [
            dataclasses.asdict(e) for e in whole.evaluations
        ]
        assert resumed.chosen == whole.chosen and resumed.env_steps == whole.env_steps == 600
        for a, b in zip(jax.tree.leaves(resumed.state), jax.tree.leaves(whole.state), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    fresh = Checkpoint(checkpoint.path, fresh=True, label="source policy")  # --force: starts over
    seen.clear()
    train_behavior(
        task, "source", NEVER, config, seed=3, progress=lambda s, e, m: seen.append(s), checkpoint=fresh
    )
    assert seen[0] == 100


@dataclasses.dataclass
class _Rewritten:
    config: BehaviorConfig
    whole: object
    """The uninterrupted 600-step training."""
    resumed: object
    """The training killed at 400, its checkpoint rewritten, then run again."""
    seen: list[int]
    """The env steps the run again trained."""
    checkpoint: object
    info: dict
    arrays: object


def _killed_at_400_and_rewritten(tmp_path, rewrite) -> _Rewritten:
    """A training killed after its evaluation at 400 whose checkpoint's info `rewrite` changes
    (into what an older mobody wrote), resumed, beside the uninterrupted one."""
    from mobody.data.behavior import train_behavior
    from mobody.model_files import Checkpoint, read_model, write_model

    config = dataclasses.replace(TINY.source_training, max_env_steps=600, eval_every=200)
    whole = train_behavior(TASK, "source", NEVER, config, seed=3)
    checkpoint = Checkpoint(tmp_path / "policy.msgpack.partial", label="source policy")
    with pytest.raises(Killed):
        train_behavior(TASK, "source", NEVER, config, seed=3, progress=_kill_at(400), checkpoint=checkpoint)
    info, arrays = read_model(checkpoint.path, 1)
    rewrite(info)
    write_model(checkpoint.path, 1, info, arrays)
    seen = []
    progress = lambda s, e, m: seen.append(s)  # noqa: E731
    resumed = train_behavior(TASK, "source", NEVER, config, seed=3, progress=progress, checkpoint=checkpoint)
    return _Rewritten(config, whole, resumed, seen, checkpoint, info, arrays)


def test_a_checkpoint_of_the_older_format_resumes_after_the_random_phase(tmp_path, caplog):
    def before_9bcafc5(info):  # as mobody wrote it before 9bcafc5
        del info["identity"]
        info["episode"]["steps"] = len(info["episode"].pop("actions"))
        info["closest"] = info["closest"][:2]

    run = _killed_at_400_and_rewritten(tmp_path, before_9bcafc5)
    assert "older format" in caplog.text and run.seen == [500, 600]  # resumed, not started over
    for a, b in zip(jax.tree.leaves(run.resumed.state), jax.tree.leaves(run.whole.state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_checkpoint_whose_identity_keeps_the_budget_resumes(tmp_path, caplog):
    # checkpoints saved before d18fa91 kept max_env_steps (and continuation fields) in their identity
    from mobody.data.behavior import train_behavior
    from mobody.model_files import write_model

    def before_d18fa91(info):
        info["identity"]["config"] |= {"max_env_steps": 600, "continue_steps": 0, "continue_segment": 50_000}

    run = _killed_at_400_and_rewritten(tmp_path, before_d18fa91)
    assert run.seen == [500, 600] and "starting over" not in caplog.text
    _params_equal(run.resumed.state, run.whole.state)
    # a resume that must happen (a continuation's) refuses a checkpoint of another training
    run.info["identity"]["seed"] = 4
    write_model(run.checkpoint.path, 1, run.info, run.arrays)
    with pytest.raises(MobodyError, match="could not be resumed"):
        train_behavior(TASK, "source", NEVER, run.config, seed=3, checkpoint=run.checkpoint, resume_only=True)


def test_a_checkpoint_saved_before_confirmations_resumes(tmp_path, caplog):
    # still in progress, none of its evaluations reached the band: the same training under any
    # confirmation (the upgrade does not throw hours of SAC away)
    def before_confirmations(info):
        del info["identity"]["config"]["confirm_episodes"]
        for evaluation in info["evaluations"]:
            del evaluation["screened"]

    run = _killed_at_400_and_rewritten(tmp_path, before_confirmations)
    assert run.seen == [500, 600] and "starting over" not in caplog.text
    _params_equal(run.resumed.state, run.whole.state)


def test_a_checkpoint_saved_before_confirmations_with_an_evaluation_in_band_starts_over(tmp_path, caplog):
    # its evaluation in the band (here rewritten to be) was never confirmed: this training would
    # confirm it, so it is not the same training, and it is not resumed
    def reached_unconfirmed(info):
        del info["identity"]["config"]["confirm_episodes"]
        for evaluation in info["evaluations"]:
            del evaluation["screened"]
        info["evaluations"][-1]["mean_return"] = NEVER.low

    run = _killed_at_400_and_rewritten(tmp_path, reached_unconfirmed)
    assert "reached the band unconfirmed" in caplog.text and "starting over" in caplog.text
    assert run.seen[0] == 100  # from the start
    _params_equal(run.resumed.state, run.whole.state)


def test_a_policy_that_overshot_its_band_is_not_continued(data_dir, caplog):
    # a target at normalized -1000: any return overshoots the band; training on cannot bring it down
    training = dataclasses.replace(TINY.target_training, continue_steps=100)
    config = dataclasses.replace(TINY, target_score=-1000.0, target_training=training)
    made = make_datasets(TASK, preset="tiny", seed=0, config=config)
    assert "target policy" in made.built and not any("continued" in step for step in made.built)
    assert "overshot its band" in caplog.text and made.target.metadata["behavior"]["in_band"] is False


def test_a_checkpoint_of_another_call_or_that_does_not_replay_is_not_resumed_from(tmp_path, caplog):
    from mobody.data.behavior import train_behavior
    from mobody.model_files import Checkpoint, read_model, write_model

    config = dataclasses.replace(TINY.source_training, max_env_steps=400, eval_every=200)
    checkpoint = Checkpoint(tmp_path / "policy.msgpack.partial", label="source policy")

    def killed_then_rerun(seed: int, damage=None) -> list[int]:
        anew = Checkpoint(checkpoint.path, fresh=True, label="source policy")  # started over by seed 3
        with pytest.raises(Killed):
            train_behavior(TASK, "source", NEVER, config, seed=3, progress=_kill_at(200), checkpoint=anew)
        if damage is not None:
            info, arrays = read_model(checkpoint.path, 1)
            damage(info)
            write_model(checkpoint.path, 1, info, arrays)
        seen = []
        progress = lambda s, e, m: seen.append(s)  # noqa: E731
        train_behavior(TASK, "source", NEVER, config, seed=seed, progress=progress, checkpoint=checkpoint)
        return seen

    def moved(info):
        info["obs"] = [value + 1.0 for value in info["obs"]]  # not where the replayed episode ends

    assert (
        killed_then_rerun(3, moved)[0] == 100 and "does not replay" in caplog.text
    )  # started over, said why
    assert killed_then_rerun(4)[0] == 100 and "other arguments" in caplog.text  # saved by seed 3
    assert killed_then_rerun(3)[0] == 300  # the same call resumes


def test_data_level_of_made_and_of_imported_data():
    from synthetic import synthetic

    imported = synthetic(200, seed=0, episode=50)
    assert summary.data_level(imported) == {"episodes": 4, "mean_return": pytest.approx(
        float(imported.episode_returns().mean()))}  # fmt: skip
    behavior = {"return": 30.0, "in_band": False, "reference_returns": [10.0, 110.0]}
    behavior["accepted_returns"] = [50.0, 70.0]
    made = dataclasses.replace(imported, metadata={"behavior": behavior})
    level = summary.data_level(made)
    assert level["behaviour_normalized"] == pytest.approx(20.0) and level["band"] == pytest.approx(
        [40.0, 60.0]
    )
    assert level["normalized"] == pytest.approx(100 * (level["mean_return"] - 10.0) / 100.0)
    assert level["in_band"] is False


def test_the_datas_own_level_counts_complete_episodes_and_says_when_the_band_is_far():
    """A collection's cut-off episode is left out of the data's level (its return is partial);
    the data is at its level unless the band lies more than LEVEL_SE standard errors away."""
    from mobody.data.dataset import Dataset

    rows, lengths = [], [30, 40, 50, 10]  # three terminated episodes, then one the collection cut off
    returns = [60.0, 50.0, 55.0, 2.0]
    for length, total in zip(lengths, returns, strict=True):
        rows += [total / length] * length
    n = len(rows)
    ends = np.cumsum(lengths) - 1
    terminals, timeouts = np.zeros(n, bool), np.zeros(n, bool)
    terminals[ends[:3]], timeouts[ends[3]] = True, True
    data = Dataset(
        np.zeros((n, 2)), np.zeros((n, 1)), np.asarray(rows), np.zeros((n, 2)), terminals, timeouts
    )
    behavior = {
        "return": 55.0,
        "in_band": True,
        "reference_returns": [0.0, 100.0],
        "accepted_returns": [40.0, 60.0],
    }
    level = summary.data_level(dataclasses.replace(data, metadata={"behavior": behavior, "task": TASK}))
    assert level["episodes"] == 4 and level["complete_episodes"] == 3
    assert level["complete_normalized"] == pytest.approx(55.0) and level["normalized"] == pytest.approx(41.75)
    assert level["complete_se"] == pytest.approx(np.std([60, 50, 55], ddof=1) / np.sqrt(3))
    assert level["data_at_level"] is True
    far = dict(behavior, accepted_returns=[80.0, 90.0])  # 25 points away, the standard error ~2.9
    assert (
        summary.data_level(dataclasses.replace(data, metadata={"behavior": far, "task": TASK}))[
            "data_at_level"
        ]
        is False
    )
    assert summary.level_text(level) == "3 complete episodes at normalized 55.0 ± 2.9 (standard error)"
    assert summary.level_text(level, short=True) == "55.0 ± 2.9 (3 episodes)"
    assert summary.level_text(level | {"complete_se": None}, short=True) == "55.0 (3 episodes)"
    near = dict(behavior, accepted_returns=[62.0, 70.0])  # 7 points: within 3 standard errors
    assert (
        summary.data_level(dataclasses.replace(data, metadata={"behavior": near, "task": TASK}))[
            "data_at_level"
        ]
        is True
    )


def test_a_build_checkpoints_its_policy_trainings_and_keeps_only_those_outside_their_band(
    data_dir, monkeypatch
):
    from mobody.model_files import Checkpoint

    saved = []
    save = Checkpoint.save
    monkeypatch.setattr(Checkpoint, "save", lambda self, *a: (saved.append(self.path.name), save(self, *a)))
    made = make_datasets(TASK, preset="tiny", seed=0, config=TINY)
    policies = sorted(p.name for p in (data_dir / "policies").glob("*.msgpack"))
    assert sorted(set(saved)) == [f"{name}.partial" for name in policies]  # both trainings saved themselves
    assert made.source.metadata["behavior"]["in_band"] is made.target.metadata["behavior"]["in_band"] is False
    # both missed their bands: their trainings stay, for a continuation to go on from
    assert sorted(p.name for p in (data_dir / "policies").glob("*.partial")) == sorted(set(saved))
    make_datasets(TASK, preset="tiny", seed=0, config=TINY)  # a rerun loads them and keeps them too
    assert len(list((data_dir / "policies").glob("*.partial"))) == 2
    wide = dataclasses.replace(TINY, source_band=1_000.0, target_band=1_000.0)  # any return is in
    make_datasets(TASK, preset="tiny", seed=0, config=wide)
    in_band = {p.name for p in (data_dir / "policies").glob("*.msgpack")} - set(policies)
    assert len(in_band) == 2 and not {f"{n}.partial" for n in in_band} & {
        p.name for p in (data_dir / "policies").glob("*.partial")
    }  # theirs went with the policies


def test_a_policy_in_its_band_is_not_continued(data_dir):
    wide = dataclasses.replace(_continued(200), source_band=1_000.0)  # any return is in the band
    made = make_datasets(TASK, preset="tiny", seed=0, config=wide)
    assert made.built[0] == "source policy" and "continued" not in " ".join(made.built)
    assert made.source.metadata["behavior"]["in_band"] is True
    assert "continued_env_steps" not in made.source.metadata["behavior"]


def test_a_shipped_policy_is_copied_into_the_store_and_collects_the_same(data_dir, tmp_path, monkeypatch):
    from mobody.data import make, policy_files

    first = make_datasets(TASK, preset="tiny", seed=0, config=TINY)
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    for domain in ("source", "target"):
        stored = make._Build(TASK, "tiny", 0, TINY, False, None)._policy_path(domain)
        (shipped / stored.name).write_bytes(policy_files.actor_only(stored))
        assert (shipped / stored.name).stat().st_size < stored.stat().st_size / 3
    monkeypatch.setattr(policy_files, "SHIPPED_POLICIES", shipped)
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "fresh-store"))
    copied = make_datasets(TASK, preset="tiny", seed=0, config=TINY)
    assert copied.built == [
        "source policy (copied from the shipped one)",
        "source data",
        "target policy (copied from the shipped one)",
        "target data",
    ]
    assert copied.source.checksum() == first.source.checksum()
    assert copied.target.checksum() == first.target.checksum()
    assert copied.source.metadata["behavior"]["actor_only"] is True
    assert "shipped with mobody" in summary.behaviour_level(copied.source.metadata)
    # --force trains anew instead of copying
    forced = make_datasets(TASK, preset="tiny", seed=0, config=TINY, force=True)
    assert forced.built == ["source policy", "source data", "target policy", "target data"]


def test_a_shipped_continued_policy_is_used_without_training_the_one_it_continued(
    data_dir, tmp_path, monkeypatch
):
    from mobody.data import make, policy_files

    config = _continued(100)
    first = make_datasets(TASK, preset="tiny", seed=0, config=config)
    assert first.built[:2] == ["source policy", "source policy (continued, 100 more env steps)"]
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    for domain in ("source", "target"):
        stored = make._Build(TASK, "tiny", 0, config, False, None)._policy_path(domain)
        (shipped / stored.name).write_bytes(policy_files.actor_only(stored))
    monkeypatch.setattr(policy_files, "SHIPPED_POLICIES", shipped)
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "fresh-store"))
    copied = make_datasets(TASK, preset="tiny", seed=0, config=config)
    assert copied.built == [
        "source policy (copied from the shipped one)",
        "source data",
        "target policy (copied from the shipped one)",
        "target data",
    ]  # the 400-step policy it continued is neither trained nor stored
    assert copied.source.checksum() == first.source.checksum()
    assert copied.target.checksum() == first.target.checksum()
    assert sorted(p.name for p in (tmp_path / "fresh-store" / "policies").glob("*.msgpack")) == sorted(
        p.name for p in shipped.iterdir()
    )


def test_the_demo_preset_shares_the_medium_policies_and_ships_them_for_the_demo_task():
    from mobody.cli.demo import DEMO_TASK
    from mobody.data import make, policy_files

    for domain in ("source", "target"):
        assert make.policy_name("demo", 0, make.PRESETS["demo"], domain) == "medium-s0"
        build = make._Build(DEMO_TASK, "demo", 0, make.PRESETS["demo"], False, None)
        shipped = policy_files.shipped_policy(build._policy_path(domain))
        assert shipped is not None, f"no shipped {domain} policy for {DEMO_TASK}"
        _, behavior = policy_files.load_policy(build.agent(domain), shipped)
        assert behavior["in_band"] is True and behavior["actor_only"] is True
    assert make.dataset_name("demo", 0, make.PRESETS["demo"]) == "demo-s0"


def test_cli_make_continue_options(data_dir, capsys):
    assert main(["data", "make", TASK, "--preset", "smoke", "--target-continue-steps", "0"]) == 2
    assert "--target-continue-steps 0" in capsys.readouterr().err
    assert main(["data", "make", TASK, "--target-eval-every", "1500"]) == 2  # not a multiple of the chunk
    assert "--target-eval-every 1500: give a multiple of 1000" in " ".join(capsys.readouterr().err.split())
    assert not data_dir.exists()  # refused before anything is written


def test_eval_every_options_give_the_target_policy_and_the_data_names_of_their_own():
    from mobody.cli.data import DataMake
    from mobody.data.make import dataset_name, policy_name

    config = DataMake(TASK, target_eval_every=1000).make_config()
    assert config.target_training.eval_every == 1000 and config.source_training.eval_every == 5000
    assert policy_name("medium", 0, config, "source") == "medium-s0"  # the source policy is the preset's
    assert policy_name("medium", 0, config, "target").startswith("medium-s0-")
    assert dataset_name("medium", 0, config).startswith("medium-s0-")


def test_cli_make_quick_on_a_tiny_budget_then_list_inspect_validate(data_dir, capsys):
    argv = ["data", "make", TASK, "--preset", "quick", "--source-size", "500", "--target-size", "200"]
    argv += ["--source-steps", "300", "--target-steps", "100"]
    assert main(argv) == 0
    captured = capsys.readouterr()
    out = captured.out
    # 300 SAC steps cannot reach the medium band: said loudly, with the band and the budget
    err = " ".join(captured.err.split())
    assert "warning: the source data's behaviour policy at normalized" in err and "MISSED its band" in err
    assert "--source-continue-steps N trains this policy on toward the band (resumable" in err
    unwrapped = "".join(captured.err.split())  # a long path is wrapped anywhere
    kept = re.search(r"fromitstrainingkeptat(\S+?\.msgpack\.partial)\((\d+)MB:deleteit", unwrapped)
    assert kept and Path(kept.group(1)).parent == data_dir / "policies" and Path(kept.group(1)).is_file()
    assert "source: 500 transitions" in out and "target: 200 transitions" in out
    # the data's own level: its complete episodes, far from a band its 300-step policy missed
    assert "the data: " in out and "complete episodes at normalized" in out
    assert "warning: the source data's episodes are not at the level asked for" in err
    # not the quick preset's own sizes and budgets: a name of its own, printed for --data
    name = re.search(r"dataset pair (quick-s0-[0-9a-f]{8})", out).group(1)
    assert f"--data {name}" in out
    target = data_dir / "datasets" / TASK / f"target-{name}.hdf5"
    assert target.exists() and (data_dir / "datasets" / "hopper" / f"source-{name}.hdf5").exists()
    assert main(["data", "list"]) == 0
    listed = capsys.readouterr().out
    assert f"target-{name}.hdf5" in listed and "MISSED" in listed
    assert "NOT at level" in " ".join(listed.split())  # the level its build recorded of its rows
    recorded = load_hdf5(target).metadata["data_level"]
    assert recorded["data_at_level"] is False and recorded["complete_episodes"] >= 1
    assert main(["data", "inspect", str(target)]) == 0
    out = capsys.readouterr().out
    assert "200 transitions, obs 11, act 3" in out and "terminals" in out
    assert "MISSED its band [40.0, 60.0]" in " ".join(out.split())
    assert f"the data: {summary.level_text(recorded)}: NOT at that level" in " ".join(out.split())
    assert "old episode order" not in listed and "order its episodes finished" not in out
    assert main(["data", "validate", str(target), "--task", TASK]) == 0
    assert main(["data", "validate", str(target), "--task", "ant-gravity-0.5"]) == 2
    assert "expects" in capsys.readouterr().err
    # data collected in the order its episodes finished (before 2026-12-24) is said to be so
    from mobody.data.hdf5 import save_hdf5

    old = load_hdf5(target)
    del old.metadata["collection"]["order"]
    save_hdf5(old, target)
    assert main(["data", "list"]) == 0
    assert "made, old episode order" in capsys.readouterr().out
    assert main(["data", "inspect", str(target)]) == 0
    assert "collected in the order its episodes finished" in " ".join(capsys.readouterr().out.split())


def test_cli_import_odrl_file(data_dir, tmp_path, capsys):
    rng = np.random.default_rng(0)
    n = 30
    obs = rng.normal(size=(n, 11)).astype(np.float32)
    terminals = np.zeros(n, bool)
    timeouts = np.zeros(n, bool)
    terminals[9], timeouts[19] = True, True  # episodes: 0-9 terminal, 10-19 timeout, 20-29 cut by file end
    path = tmp_path / "hopper_gravity_2.0_medium.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"], f["actions"] = obs, rng.uniform(-1, 1, (n, 3)).astype(np.float32)
        f["rewards"], f["terminals"], f["timeouts"] = np.ones(n, np.float32), terminals, timeouts
    assert main(["data", "import", str(path), "--task", TASK, "--domain", "target"]) == 0
    out = capsys.readouterr().out
    assert "imported 28 transitions" in out  # the timeout row and the last row have no next obs
    stored = load_hdf5(data_dir / "datasets" / TASK / "target-imported.hdf5")
    assert len(stored) == 28 and stored.next_observation_missing.sum() == 1
    assert main(["data", "import", str(path), "--task", TASK, "--domain", "sideways"]) == 2


def test_cli_rejects_bad_make_options(data_dir, capsys):
    assert main(["data", "make", TASK, "--preset", "huge"]) == 2
    assert main(["data", "make", "hopper-gravity-3.0"]) == 2
    assert main(["data", "make", TASK, "--source-size", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("mobody: error:") == 3


def test_ship_policies_refuses_a_policy_outside_its_band_unless_told_why(tmp_path, monkeypatch, capsys):
    import importlib.util
    from pathlib import Path

    from mobody.data import make, policy_files

    script = Path(__file__).resolve().parent.parent / "scripts" / "ship_policies.py"
    spec = importlib.util.spec_from_file_location("ship_policies", script)
    ship = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ship)
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    monkeypatch.setattr(policy_files, "SHIPPED_POLICIES", tmp_path / "shipped")
    build = make._Build("hopper-friction-0.1", "demo", 0, make.PRESETS["demo"], False, None)
    stored = build._policy_path("target")
    stored.parent.mkdir(parents=True)
    behavior = {"in_band": False, "level_definition": "ODRL's band [40, 60]", "normalized_score": 60.9}
    policy_files.save_policy(build.agent("target").init(jax.random.PRNGKey(0)), behavior, stored)
    shipped = tmp_path / "shipped" / stored.name
    argv = ["hopper-friction-0.1", "--domain", "target"]
    assert ship.main(argv) == 2 and not shipped.exists()
    assert "the target policy missed its band (ODRL's band [40, 60])" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a reason is required, and recorded
        ship.main([*argv, "--outside-band", "  "])
    assert not shipped.exists()
    assert ship.main([*argv, "--outside-band", "the campaign's data was built from it"]) == 0
    assert "normalized 60.9, outside its band" in capsys.readouterr().out
    _, metadata = policy_files.load_policy(build.agent("target"), shipped)
    assert metadata["in_band"] is False and metadata["actor_only"] is True  # still says MISSED
    assert metadata["shipped_outside_band"] == "the campaign's data was built from it"
    # and a dataset collected by it says so beside its MISSED band
    behavior = {"return": 61.0, "accepted_returns": [40.0, 60.0], "reference_returns": [0.0, 100.0]}
    line = summary.behaviour_level({"behavior": behavior | metadata})
    assert "MISSED its band [40.0, 60.0]" in line
    assert "shipped outside its band: the campaign's data was built from it" in line


class _ScriptedRollout:
    """A stand-in evaluator: every screening's episodes return `screen`, every confirmation's
    (called with `episodes`) `confirm`; it records the calls."""

    screen, confirm, calls = 100.0, 50.0, []

    def __init__(self, task, domain, num_envs, **env_kwargs):
        self.num_envs = num_envs

    def returns(self, policy, seed, episodes=None):
        type(self).calls.append((seed, episodes))
        value = self.screen if episodes is None else self.confirm
        return np.full(self.num_envs if episodes is None else episodes, value)

    def close(self):
        pass


@pytest.mark.parametrize(("confirm", "stops_at"), [(50.0, None), (100.0, 200)])
def test_a_lucky_evaluation_is_confirmed_before_it_stops_the_training(monkeypatch, confirm, stops_at):
    """An evaluation that reaches the band gets `confirm_episodes` more episodes on other seeds,
    whose mean decides: a screening at 100 confirmed at 50 (below the band 90-110) does not stop
    the training, and the policy chosen is judged by the confirmed mean; one confirmed at 100 stops
    it there. Without confirmation (0) the screening alone decides, as before."""
    from mobody.data import behavior

    monkeypatch.setattr(behavior, "VectorRollout", _ScriptedRollout)
    monkeypatch.setattr(_ScriptedRollout, "confirm", confirm)
    monkeypatch.setattr(_ScriptedRollout, "calls", [])
    level = Level(target_return=100.0, low=90.0, high=110.0, definition="test")
    config = dataclasses.replace(TINY.source_training, max_env_steps=600, eval_every=200, confirm_episodes=7)
    result = behavior.train_behavior(TASK, "source", level, config, seed=3)
    assert [e.env_steps for e in result.evaluations] == ([200, 400, 600] if stops_at is None else [200])
    assert all(
        e.screened == 100.0 and e.mean_return == confirm and len(e.returns) == 7 for e in result.evaluations
    )
    assert result.in_band == (stops_at is not None) and result.chosen.mean_return == confirm
    from mobody.data.levels import confirmations as confirmed

    recorded = confirmed(result.evaluations, offset=1000)  # what a policy's metadata keeps of them
    assert recorded == [[1000 + e.env_steps, 100.0, confirm, 7] for e in result.evaluations]
    confirmations = [seed for seed, episodes in _ScriptedRollout.calls if episodes == 7]
    screenings = [seed for seed, episodes in _ScriptedRollout.calls if episodes is None]
    assert len(confirmations) == len(screenings) == len(result.evaluations)
    assert not set(confirmations) & set(screenings)  # other episodes than the screening's
    unconfirmed = dataclasses.replace(config, confirm_episodes=0)
    result = behavior.train_behavior(TASK, "source", level, unconfirmed, seed=3)
    assert [(e.env_steps, e.mean_return, e.screened) for e in result.evaluations] == [(200, 100.0, None)]
    # the confirmation's default is left out of a policy's identity (the names of policies built
    # before it stay theirs); any other value names other policies, and checkpoints differ
    assert "confirm_episodes" not in BehaviorConfig().identity()
    assert unconfirmed.identity()["confirm_episodes"] == 0
    assert BehaviorConfig().training_identity()["confirm_episodes"] == 100
