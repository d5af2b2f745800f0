"""MOBODY's policy phase: Q-weighted BC, model rollouts into the FIFO buffer, end-to-end runs."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mobody import dynamics as dyn
from mobody.algos import mobody
from mobody.algos.base import Spec
from mobody.algos.protocol import from_module, untrained_models
from mobody.data.dataset import Dataset
from mobody.train import Run, TrainConfig, buffers_from

TASK = "hopper-gravity-2.0"
SPEC = Spec(11, 3, 1000, TASK)
SMOKE = mobody.smoke(mobody.Config())


def synthetic(n: int, seed: int) -> Dataset:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n + 1, 11)).astype(np.float32)
    obs[:, 0] += 1.25  # healthy hopper heights, so rollouts do not all terminate
    obs[:, 1] *= 0.05
    timeouts = (np.arange(n) % 50) == 49
    timeouts[-1] = True
    return Dataset(
        observations=obs[:-1],
        actions=rng.uniform(-1, 1, (n, 3)).astype(np.float32),
        rewards=rng.normal(size=n).astype(np.float32),
        next_observations=obs[1:],
        terminals=np.zeros(n, bool),
        timeouts=timeouts,
    )


DATA = {"source": synthetic(600, 0), "target": synthetic(200, 1)}


def test_q_weights_formula_and_clamp():
    q = jnp.array([-1.0, 0.5, 2.0, 4.0])
    expected = np.minimum(np.exp(3.0 * np.asarray(q) / np.abs(np.asarray(q)).mean()), 100.0)
    np.testing.assert_allclose(np.asarray(mobody.q_weights(SMOKE, q)), expected, rtol=1e-6)
    assert float(mobody.q_weights(SMOKE, q).max()) == 100.0  # 3 * 4 / 1.875 = 6.4 -> exp > 100: clamped
    vanilla = dataclasses.replace(SMOKE, q_weighted=False)
    np.testing.assert_array_equal(np.asarray(mobody.q_weights(vanilla, q)), np.ones(4))


def periodic_once(config):
    buffers = buffers_from(DATA)
    models = untrained_models(from_module(mobody), config, SPEC, jax.random.PRNGKey(0))
    state = mobody.init(config, SPEC, jax.random.PRNGKey(1))
    new = jax.jit(lambda s, b, m, k: mobody.periodic(config, SPEC, s, b, m, k))(
        state, buffers, models, jax.random.PRNGKey(2)
    )
    return buffers, new


def test_rollouts_fill_the_buffer_with_terminals_from_the_termination_rule():
    buffers, state = periodic_once(dataclasses.replace(SMOKE, uncertainty_filter=1e9))
    candidates = (
        SMOKE.source_starts + SMOKE.target_starts + SMOKE.source_starts
    )  # lengths 1 + relabelled pairs
    assert int(state.buffer.size) == candidates
    rows = {k: np.asarray(v[:candidates]) for k, v in state.buffer.data.items()}
    done = np.asarray(dyn.termination("hopper")(jnp.asarray(rows["next_observations"])))
    np.testing.assert_array_equal(rows["terminals"].astype(bool), done)
    # the relabelled source pairs keep the dataset actions
    source_actions = {tuple(a) for a in np.asarray(DATA["source"].actions).round(5)}
    relabelled = rows["actions"][SMOKE.source_starts + SMOKE.target_starts :]
    assert all(tuple(a) in source_actions for a in relabelled.round(5))


def test_uncertainty_filter_drops_rows():
    _, state = periodic_once(dataclasses.replace(SMOKE, uncertainty_filter=0.0))  # u <= 0: none
    assert int(state.buffer.size) == 0
    assert float(state.refresh["kept"]) == 0.0 and float(state.refresh["uncertainty_all"]) > 0.0


def test_a_refresh_records_its_uncertainty_penalty_and_kept_share():
    """The refresh's means (logged as rollout_*): over the kept rows, and the filter's share, which
    a filter between the rows' uncertainties splits."""
    config = dataclasses.replace(SMOKE, uncertainty_filter=1e9)  # the program of the test above
    _, everything = periodic_once(config)
    stats = {k: float(v) for k, v in everything.refresh.items()}
    assert stats["kept"] == 1.0 and stats["uncertainty"] == pytest.approx(stats["uncertainty_all"])
    assert stats["penalty"] == pytest.approx(SMOKE.penalty * stats["uncertainty"])
    # a filter at the mean keeps some rows, whose mean uncertainty is below the mean of all
    _, some = periodic_once(dataclasses.replace(config, uncertainty_filter=stats["uncertainty_all"]))
    kept = {k: float(v) for k, v in some.refresh.items()}
    offered = 2 * SMOKE.source_starts + SMOKE.target_starts
    assert 0.0 < kept["kept"] < 1.0 and int(some.buffer.size) == pytest.approx(kept["kept"] * offered, abs=1)
    assert kept["uncertainty"] < stats["uncertainty_all"] == pytest.approx(kept["uncertainty_all"])
    tally = {
        "offered": jnp.array(4.0),
        "kept": jnp.array(0.0),
        "u_kept": jnp.array(0.0),
        "u_offered": jnp.array(8.0),
    }
    assert {k: float(v) for k, v in mobody.refresh_stats(5.0, tally).items()} == {
        "uncertainty": 0.0,
        "penalty": 0.0,
        "kept": 0.0,
        "uncertainty_all": 2.0,
    }


def test_rollouts_of_longer_horizon_stop_terminated_branches():
    config = dataclasses.replace(
        SMOKE, source_rollout_length=3, target_rollout_length=1, uncertainty_filter=1e9
    )
    config = dataclasses.replace(config, relabel_source_pairs=False)
    _, state = periodic_once(config)
    size = int(state.buffer.size)
    assert SMOKE.source_starts + SMOKE.target_starts <= size <= 3 * SMOKE.source_starts + SMOKE.target_starts


def metrics_of(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_end_to_end_and_resume_with_the_model_buffer(tmp_path, monkeypatch):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    train = TrainConfig(steps=300, eval_every=100, eval_episodes=1, final_eval_episodes=2)
    whole = Run(tmp_path / "whole", "mobody", TASK, SMOKE, train, DATA).run()
    assert metrics_of(whole.run_dir)[-1]["model_rows"] > 0

    class Interrupt(Exception):
        pass

    def stop(step, total, evaluation):
        if step == 200:
            raise Interrupt

    with pytest.raises(Interrupt):
        Run(tmp_path / "cut", "mobody", TASK, SMOKE, train, DATA).run(progress=stop)
    resumed = Run.resume(tmp_path / "cut", DATA).run()
    assert metrics_of(resumed.run_dir) == metrics_of(whole.run_dir)
    assert resumed.final_returns == whole.final_returns
    # the dynamics model was trained once and cached
    assert list((tmp_path / "store" / "dynamics").glob("*.msgpack"))


def test_dynamics_cli_train_then_eval(tmp_path, monkeypatch, capsys):
    from mobody.cli import main

    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    assert main(["dynamics", "train", "--task", TASK, "--preset", "smoke"]) == 0
    out = capsys.readouterr().out
    assert "trained mobody dynamics" in out and "elites" in out
    assert main(["dynamics", "train", "--task", TASK, "--preset", "smoke"]) == 0
    assert "loaded mobody dynamics" in capsys.readouterr().out  # cached
    assert main(["dynamics", "train", "--task", TASK, "--preset", "smoke", "--max-source-rows", "0"]) == 2
    assert "--max-source-rows must be at least 1" in capsys.readouterr().err
    (model,) = (tmp_path / "store" / "dynamics").glob("*.msgpack")
    assert main(["dynamics", "eval", str(model), "--task", TASK, "--preset", "smoke", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip())
    assert result["one_step_mse_holdout"] > 0 and result["rollout_mse"] > 0 and result["rollout_starts"] > 0
    assert (
        main(["dynamics", "eval", str(tmp_path / "missing.msgpack"), "--task", TASK, "--preset", "smoke"])
        == 2
    )
    assert "no such dynamics model" in capsys.readouterr().err
    walker = ["dynamics", "eval", str(model), "--task", "walker2d-gravity-2.0", "--preset", "smoke"]
    assert main(walker) == 2  # another robot's model: refused before any walker2d data is built
    assert "not its model" in capsys.readouterr().err
    assert not list((tmp_path / "store").rglob("*walker2d*"))
    friction = [*walker[:3], "--task", "hopper-friction-0.5", "--preset", "smoke"]
    assert main(friction) == 2  # the same robot, another task's target data: refused by its checksum
    assert "was trained on other target data than hopper-friction-0.5's smoke data" in capsys.readouterr().err
    assert main([*walker[:3], "--task", TASK, "--preset", "smoke", "--horizon", "5000"]) == 2
    assert "shorter --horizon" in capsys.readouterr().err


def test_mobodys_and_mopos_models_are_scored_on_the_same_new_behaviour_rows(tmp_path, monkeypatch, capsys):
    """`--behaviour-transitions`: new target transitions of the policy that collected the target
    data, the same rows for every model at one seed, whichever its kind (a MOPO run's Gaussian
    model by its run directory or its file); `--policy-transitions`: along the run's own policy;
    data without such a policy, or other data than the run's, is refused clearly."""
    from mobody.cli import main

    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    for algo in ("mobody", "mopo"):
        argv = ["train", "--algo", algo, "--task", TASK, "--preset", "smoke", "--out", str(tmp_path / algo)]
        assert main(argv) == 0
    capsys.readouterr()
    results = {}
    for name in ("mobody", "mopo"):
        argv = ["dynamics", "eval", str(tmp_path / name), "--preset", "smoke", "--horizon", "3"]
        assert main([*argv, "--behaviour-transitions", "200", "--json"]) == 0
        results[name] = json.loads(capsys.readouterr().out.strip())
    latent_result, gaussian_result = results["mobody"], results["mopo"]
    # --breakdown: where the one-step error is, on those rows and on new source-domain rows
    parts = {}
    for name in ("mobody", "mopo"):
        argv = ["dynamics", "eval", str(tmp_path / name), "--preset", "smoke", "--horizon", "3"]
        assert (
            main([*argv, "--behaviour-transitions", "200", "--mode", "elite_mean", "--breakdown", "--json"])
            == 0
        )
        scored = json.loads(capsys.readouterr().out.strip())
        parts[name] = scored["breakdown"]
        target = parts[name]["target"]
        assert target["rows_checksum"] == results[name]["behaviour_transitions_checksum"]  # the same rows
        assert target["model"] == pytest.approx(scored["behaviour_one_step_mse"], rel=1e-5)  # elites' mean
        for part in parts[name].values():
            assert len(part["per_dim"]) == 11 and np.mean(part["per_dim"]) == pytest.approx(part["model"])
            assert part["no_change"] > 0 and part["policy"].endswith(".msgpack")
    assert parts["mobody"]["source"]["rows_checksum"] == parts["mopo"]["source"]["rows_checksum"]
    assert parts["mobody"]["source"]["policy"] != parts["mobody"]["target"]["policy"]
    assert parts["mobody"]["source"]["no_change"] == parts["mopo"]["source"]["no_change"]
    latent_parts = parts["mobody"]["target"]
    assert (
        latent_parts["source_action_encoder"] != latent_parts["model"] and latent_parts["reconstruction"] > 0
    )
    assert "reconstruction" not in parts["mopo"]["target"]
    assert main([*argv, "--breakdown"]) == 2
    assert "--breakdown needs --behaviour-transitions" in capsys.readouterr().err
    assert main([*argv, "--behaviour-transitions", "200", "--breakdown"]) == 0  # the table
    assert "Where the one-step error is" in capsys.readouterr().out
    # along the run's own policy (the paper's Table 3 measure): other rows again
    argv = ["dynamics", "eval", str(tmp_path / "mobody"), "--preset", "smoke", "--horizon", "3"]
    assert main([*argv, "--policy-transitions", "300", "--json"]) == 0
    own = json.loads(capsys.readouterr().out.strip())
    assert own["policy_transitions"] == 300 and own["policy_rollout_starts"] > 0
    assert own["policy_one_step_mse"] > 0 and own["policy_rollout_mse"] > 0
    assert own["policy_one_step_mse"] != own["one_step_mse_holdout"]
    assert own["policy_transitions_checksum"] != latent_result["behaviour_transitions_checksum"]
    (latent_model,) = (tmp_path / "store" / "dynamics").glob("[0-9a-f]*.msgpack")
    assert main(["dynamics", "eval", str(latent_model), "--task", TASK, "--policy-transitions", "10"]) == 2
    assert "needs a run directory" in capsys.readouterr().err
    assert (latent_result["kind"], gaussian_result["kind"]) == ("latent", "gaussian")
    assert latent_result["behaviour_transitions"] == gaussian_result["behaviour_transitions"] == 200
    checksum = latent_result["behaviour_transitions_checksum"]
    assert gaussian_result["behaviour_transitions_checksum"] == checksum  # the same rows
    for result in results.values():
        assert result["behaviour_one_step_mse"] > 0 and result["behaviour_rollout_mse"] > 0
        assert result["behaviour_one_step_mse"] != result["one_step_mse_holdout"]  # other rows
        assert result["holdout_rows"] > 0 and result["behaviour_policy"].endswith(".msgpack")
    assert latent_result["behaviour_one_step_mse"] != gaussian_result["behaviour_one_step_mse"]
    (model,) = (tmp_path / "store" / "dynamics").glob("gaussian-*.msgpack")
    argv = ["dynamics", "eval", str(model), "--task", TASK, "--preset", "smoke", "--horizon", "3"]
    assert main([*argv, "--behaviour-transitions", "200", "--json"]) == 0
    by_file = json.loads(capsys.readouterr().out.strip())
    assert by_file["behaviour_transitions_checksum"] == checksum
    assert by_file["one_step_mse_holdout"] == gaussian_result["one_step_mse_holdout"]
    assert main([*argv, "--mode", "elite_mean", "--json"]) == 0  # the elites' mean, no sampling
    mean = json.loads(capsys.readouterr().out.strip())
    assert mean["mode"] == "elite_mean" and mean["one_step_mse_holdout"] != by_file["one_step_mse_holdout"]
    from mobody.cli.dynamics import _dynamics_datasets, _target_holdout
    from mobody.dynamics.scoring import load_model
    from mobody.errors import MobodyError
    from mobody.train import saved_run

    _, _, info = load_model(model)
    datasets = _dynamics_datasets(TASK, "smoke", None)
    source = datasets["source"]
    other = dict(datasets, source=dataclasses.replace(source, rewards=source.rewards + 1))
    # a model file and other data (another task's, say): not this model's cache key
    with pytest.raises(MobodyError, match=f"was not trained on {TASK}'s smoke data"):
        _target_holdout("gaussian", info, model, other, TASK, "smoke")
    # a run directory with other data than it trained on: refused by its checksums
    with pytest.raises(MobodyError, match="the source dataset is not the one the run trained on"):
        saved_run(tmp_path / "mopo", other)
    # a pooled holdout with no target row: no holdout MSE (null), the rest still scored
    source_only = dataclasses.replace(info, holdout=tuple(i for i in info.holdout if i < info.source_rows))
    assert _target_holdout("gaussian", source_only, model, datasets, TASK, "smoke")[1] is None
    garbage = tmp_path / "garbage.msgpack"
    garbage.write_bytes(b"not a model")
    assert main(["dynamics", "eval", str(garbage), "--task", TASK, "--preset", "smoke"]) == 2
    error = capsys.readouterr().err
    assert "not a dynamics model (as a latent model:" in error and "as a gaussian model:" in error
    # the policy that collected the target data, gone: named, not a traceback
    for policy in (tmp_path / "store" / "policies").glob(f"{TASK}-target-*.msgpack"):
        policy.write_bytes(b"other bytes")
    assert main([*argv, "--behaviour-transitions", "50"]) == 2
    assert "which is gone" in capsys.readouterr().err


def test_data_without_a_recorded_behaviour_policy_is_refused_in_one_line():
    from mobody.data.policy_files import collecting_policy
    from mobody.errors import MobodyError

    data = synthetic(20, 0)
    with pytest.raises(MobodyError, match="names no behaviour policy of `mobody data make`"):
        collecting_policy(data, 0)  # imported data: no metadata of a build
    data.metadata = {
        "domain": "target",
        "behavior": {"policy_file": "x.msgpack", "policy_sha256": "0" * 64},
        "make": {"config": {"target_training": {"sac": "not a config"}}},
    }
    with pytest.raises(MobodyError, match="recorded training is damaged"):
        collecting_policy(data, 0)
    data.metadata["make"]["config"]["target_training"] = {}
    with pytest.raises(MobodyError, match="which is gone: neither stored nor shipped"):
        collecting_policy(data, 0)
    data.metadata["behavior"]["policy_file"] = "../escape.msgpack"
    with pytest.raises(MobodyError, match="not a policy file name"):
        collecting_policy(data, 0)


def test_awr_variant_trains_value_and_every_parameter():
    config = dataclasses.replace(SMOKE, advantage=True, use_rollouts=False, source_batch=8, target_batch=8)
    state = mobody.init(config, SPEC, jax.random.PRNGKey(0))
    assert jax.tree.leaves(state.value_params)  # V exists only in the AWR variant
    batch = {
        name: {k: v[:8] for k, v in buffers_from(DATA)[buffer].items()}
        for name, (buffer, _) in mobody.draws(config).items()
    }
    new, metrics = jax.jit(lambda s, b, k: mobody.update(config, SPEC, s, b, k))(
        state, batch, jax.random.PRNGKey(1)
    )
    assert np.isfinite(float(metrics["value_loss"])) and float(metrics["value_loss"]) > 0
    for name in ("actor_params", "critic_params", "value_params"):
        for old, moved in zip(
            jax.tree.leaves(getattr(state, name)), jax.tree.leaves(getattr(new, name)), strict=True
        ):
            assert not np.allclose(old, moved), name
    assert not jax.tree.leaves(mobody.init(SMOKE, SPEC, jax.random.PRNGKey(0)).value_params)


def test_variant_without_rollouts_runs_end_to_end(tmp_path, monkeypatch):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    config = dataclasses.replace(SMOKE, use_rollouts=False, advantage=True)
    train = TrainConfig(steps=100, eval_every=50, eval_episodes=1, final_eval_episodes=1)
    result = Run(tmp_path / "b4", "mobody", TASK, config, train, DATA).run()
    assert np.isfinite(result.final_score)
    assert not (tmp_path / "store" / "dynamics").exists()  # no model is trained without rollouts


def test_scanned_chunk_with_rollouts_equals_step_by_step():
    """A compiled chunk (rollouts every 2 steps, then updates) equals the same work done eagerly,
    one periodic refresh and one jitted update at a time, with the same keys."""
    from mobody.train import make_chunk, make_step

    config = dataclasses.replace(SMOKE, rollout_period=2)
    buffers = buffers_from(DATA)
    models = untrained_models(from_module(mobody), config, SPEC, jax.random.PRNGKey(3))
    state = mobody.init(config, SPEC, jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(5)
    chunked, _ = make_chunk(mobody, config, SPEC, 4)(state, buffers, models, key)
    step = jax.jit(make_step(mobody, config, SPEC))
    looped = state
    for i, step_key in enumerate(jax.random.split(key, 4)):
        if i % 2 == 0:
            looped = mobody.periodic(config, SPEC, looped, buffers, models, jax.random.fold_in(step_key, 1))
        looped, _ = step(looped, buffers, step_key)
    assert int(chunked.buffer.size) == int(looped.buffer.size) > 0
    for a, b in zip(jax.tree.leaves(chunked), jax.tree.leaves(looped), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


def test_a_chunk_off_the_period_grid_refreshes_on_the_grid():
    """A chunk whose length is a multiple of the period but which starts between refreshes (the
    last chunk of `--steps 12000 --eval-every 7000` starts at 7000) refreshes at the period's
    multiples, not at its own start."""
    from mobody.train import make_chunk, make_step, periodic_in_blocks

    config = dataclasses.replace(SMOKE, rollout_period=2)
    assert periodic_in_blocks(mobody, config, 4, 0) and not periodic_in_blocks(mobody, config, 4, 1)
    buffers = buffers_from(DATA)
    models = untrained_models(from_module(mobody), config, SPEC, jax.random.PRNGKey(3))
    step = jax.jit(make_step(mobody, config, SPEC))
    state, _ = step(mobody.init(config, SPEC, jax.random.PRNGKey(0)), buffers, jax.random.PRNGKey(1))
    assert int(state.step) == 1 and int(state.buffer.size) == 0
    key = jax.random.PRNGKey(5)
    chunked, _ = make_chunk(mobody, config, SPEC, 2, start=1)(state, buffers, models, key)
    looped = state
    for i, step_key in enumerate(jax.random.split(key, 2)):  # steps 1 and 2: a refresh before step 2
        if i == 1:
            looped = mobody.periodic(config, SPEC, looped, buffers, models, jax.random.fold_in(step_key, 1))
        looped, _ = step(looped, buffers, step_key)
    assert int(chunked.buffer.size) == int(looped.buffer.size) > 0
    for a, b in zip(jax.tree.leaves(chunked), jax.tree.leaves(looped), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


def test_ant_uncertainty_uses_every_real_observation_dim():
    """The authors' `[..., :-1]` slice dropped a zero contact column of their 111-dim Ant; on our
    27-dim Ant it would drop a real joint velocity, so Ant keeps every dim (other robots the slice)."""
    from mobody.algos.mobody import uncertainty_drops_last_dim
    from mobody.dynamics.latent.inference import pairwise_diff_uncertainty

    means = jnp.zeros((3, 1, 27)).at[0, 0, -1].set(1.0)  # members disagree on the last dim only
    assert float(pairwise_diff_uncertainty(means, uncertainty_drops_last_dim("ant"))[0]) > 0.5
    assert float(pairwise_diff_uncertainty(means, uncertainty_drops_last_dim("hopper"))[0]) == 0.0
    assert [uncertainty_drops_last_dim(r) for r in ("halfcheetah", "hopper", "walker2d")] == [True] * 3


@pytest.mark.slow  # ablation A1 with MOPO's model; the Gaussian ensemble's own tests stay
def test_a1_with_a_gaussian_ensemble_on_target_data_feeds_the_rollouts(tmp_path, monkeypatch):
    """A1 with a black-box model: MOPO's Gaussian ensemble, trained on the target data only,
    plugged into MOBODY's rollouts."""
    from mobody.dynamics import gaussian

    config = dataclasses.replace(SMOKE, dynamics_model="gaussian", uncertainty_filter=1e9)
    (artifact,) = mobody.artifacts(config).values()
    assert isinstance(artifact, gaussian.GaussianArtifact) and artifact.target_only
    # the source data does not enter the model (its cache key ignores it)
    other_source = {"source": DATA["target"], "target": DATA["target"]}
    assert artifact.cache_path(DATA) == artifact.cache_path(other_source)
    buffers = buffers_from(DATA)
    models = untrained_models(from_module(mobody), config, SPEC, jax.random.PRNGKey(0))
    state = mobody.init(config, SPEC, jax.random.PRNGKey(1))
    new = jax.jit(lambda s, b, m, k: mobody.periodic(config, SPEC, s, b, m, k))(
        state, buffers, models, jax.random.PRNGKey(2)
    )
    assert int(new.buffer.size) == SMOKE.source_starts + SMOKE.target_starts + SMOKE.source_starts
    assert np.all(np.isfinite(np.asarray(new.buffer.data["rewards"][: int(new.buffer.size)])))
    # end to end: the artifact trains on target rows and the run finishes
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    train = TrainConfig(steps=20, eval_every=10, eval_episodes=1, final_eval_episodes=1)
    result = Run(tmp_path / "run", "mobody", TASK, config, train, DATA).run()
    assert np.isfinite(result.final_score)


@pytest.mark.slow  # ablation A2; CQL's own tests and MOBODY's rollouts stay
def test_a2_cql_learns_on_mobody_rows_and_drives_the_rollouts(tmp_path, monkeypatch):
    """Ablation A2: MOBODY's data (relabelled source, target, model rows) with CQL as the learner."""
    from mobody.algos import cql

    config = dataclasses.replace(SMOKE, learner="cql", uncertainty_filter=1e9)
    buffers = buffers_from(DATA)
    models = untrained_models(from_module(mobody), config, SPEC, jax.random.PRNGKey(0))
    state = mobody.init(config, SPEC, jax.random.PRNGKey(1))
    state = jax.jit(lambda s, b, m, k: mobody.periodic(config, SPEC, s, b, m, k))(
        state, buffers, models, jax.random.PRNGKey(2)
    )
    # the rollouts' first source actions are the CQL policy's tanh(mean) at the start states
    first = state.buffer.data["observations"][: SMOKE.source_starts]
    np.testing.assert_allclose(
        np.asarray(state.buffer.data["actions"][: SMOKE.source_starts]),
        np.asarray(cql.act(config.cql, SPEC, state.cql, first)),
        rtol=1e-5,
        atol=1e-6,
    )
    batch = {
        name: {k: v[:size] for k, v in buffers[buffer].items()}
        for name, (buffer, size) in mobody.draws(config).items()
    }
    new, metrics = jax.jit(lambda s, b, k: mobody.update(config, SPEC, s, b, k))(
        state, batch, jax.random.PRNGKey(3)
    )
    assert {"conservative_loss", "bellman_loss", "model_rows"} <= set(metrics)
    for name in ("actor_params", "critic_params"):
        before, after = jax.tree.leaves(getattr(state.cql, name)), jax.tree.leaves(getattr(new.cql, name))
        assert all(not np.allclose(a, b) for a, b in zip(before, after, strict=True)), name
    np.testing.assert_array_equal(  # MOBODY's own actor is not the learner here
        np.asarray(jax.tree.leaves(new.actor_params)[0]), np.asarray(jax.tree.leaves(state.actor_params)[0])
    )
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    train = TrainConfig(steps=20, eval_every=10, eval_episodes=1, final_eval_episodes=1)
    assert np.isfinite(Run(tmp_path / "run", "mobody", TASK, config, train, DATA).run().final_score)
