"""MOPO: the Gaussian ensemble against NumPy references, the penalty, SAC as MOPO uses it,
early stopping and elites, rollouts with termination, an end-to-end run and determinism."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mobody import dynamics as dyn
from mobody import sac
from mobody.algos import mopo
from mobody.algos.base import Spec
from mobody.algos.protocol import from_module, untrained_models
from mobody.data.dataset import Dataset
from mobody.dynamics import gaussian
from mobody.dynamics.fitting import EarlyStopping
from mobody.errors import MobodyError
from mobody.train import Run, TrainConfig, buffers_from

TASK = "hopper-gravity-2.0"
SPEC = Spec(11, 3, 1000, TASK)
SMOKE = mopo.smoke(mopo.Config())
TINY = gaussian.Config(hidden_dims=(8, 8), weight_decays=(1e-2, 2e-2, 3e-2), num_members=3, num_elites=2)


def synthetic(n: int, seed: int, obs_dim: int = 11, act_dim: int = 3) -> Dataset:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n + 1, obs_dim)).astype(np.float32)
    obs[:, 0] += 1.25  # healthy hopper heights, so rollouts do not all terminate
    obs[:, 1] *= 0.05
    timeouts = (np.arange(n) % 50) == 49
    timeouts[-1] = True
    return Dataset(
        observations=obs[:-1],
        actions=rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        rewards=rng.normal(size=n).astype(np.float32),
        next_observations=obs[1:],
        terminals=np.zeros(n, bool),
        timeouts=timeouts,
    )


DATA = {"source": synthetic(600, 0), "target": synthetic(200, 1)}


# --- the Gaussian ensemble ---


def np_softplus(x):
    return np.logaddexp(0.0, x)


def np_soft_clamp(x, low, high):
    x = high - np_softplus(high - x)
    return low + np_softplus(x - low)


def np_forward(model, params, inputs):
    """Every member's (mean, logvar) in float64 NumPy: Swish MLP, soft-clamped logvar."""
    layers = params["members"]["params"]
    n_layers = len(model.config.hidden_dims) + 1
    means, logvars = [], []
    for k in range(model.config.num_members):
        h = np.asarray(inputs, np.float64)
        for i in range(n_layers):
            w = np.asarray(layers[f"Dense_{i}"]["kernel"][k], np.float64)
            b = np.asarray(layers[f"Dense_{i}"]["bias"][k], np.float64)
            h = h @ w + b
            if i < n_layers - 1:
                h = h / (1.0 + np.exp(-h))  # swish
        d = model.output_dim
        low, high = (np.asarray(params[name], np.float64) for name in ("min_logvar", "max_logvar"))
        means.append(h[:, :d])
        logvars.append(np_soft_clamp(h[:, d:], low, high))
    return np.stack(means), np.stack(logvars)


def perturbed_params(model, seed=0):
    """Initial parameters with nonzero biases and moved bounds, so every term is exercised."""
    params = model.init(jax.random.PRNGKey(seed))
    rng = np.random.default_rng(seed)
    params = jax.tree.map(lambda x: x + 0.1 * jnp.asarray(rng.normal(size=x.shape), x.dtype), params)
    return dict(params, max_logvar=params["max_logvar"] - 0.3, min_logvar=params["min_logvar"] + 7.0)


def test_soft_clamp_matches_numpy_and_stays_inside_the_bounds():
    x = np.linspace(-30, 30, 61)
    low, high = -10.0, 0.5
    got = np.asarray(gaussian.soft_clamp(jnp.asarray(x), jnp.asarray(low), jnp.asarray(high)))
    np.testing.assert_allclose(got, np_soft_clamp(x, low, high), rtol=1e-5, atol=1e-5)
    # the upper bound holds up to the lower clamp's softplus: low + softplus(high - low) ~ high
    ceiling = low + np_softplus(high - low)
    assert got.min() >= low and got.max() <= ceiling + 1e-6 and ceiling - high < 1e-4
    np.testing.assert_allclose(got[25], -5.0, atol=0.02)  # near-identity well inside the bounds


def test_forward_and_batch_loss_match_a_numpy_reference():
    model = gaussian.GaussianModel(TINY, obs_dim=4, act_dim=2)
    params = perturbed_params(model)
    rng = np.random.default_rng(1)
    inputs = rng.normal(size=(3, 16, 6)).astype(np.float32) * 3  # (E, B, in): each member its rows
    targets = rng.normal(size=(3, 16, 5)).astype(np.float32)

    mean, logvar = model.forward(params, jnp.asarray(inputs))
    per_member = [np_forward(model, params, inputs[k]) for k in range(3)]  # member k on its rows
    ref_mean = np.stack([m[k] for k, (m, _) in enumerate(per_member)])
    ref_logvar = np.stack([lv[k] for k, (_, lv) in enumerate(per_member)])
    np.testing.assert_allclose(np.asarray(mean), ref_mean, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(logvar), ref_logvar, rtol=1e-4, atol=1e-5)
    low, high = np.asarray(params["min_logvar"]), np.asarray(params["max_logvar"])
    assert np.all(np.asarray(logvar) >= low) and np.all(
        np.asarray(logvar) <= low + np_softplus(high - low) + 1e-6
    )

    nll = ((ref_mean - targets) ** 2 * np.exp(-ref_logvar)).mean(axis=(1, 2)) + ref_logvar.mean(axis=(1, 2))
    np.testing.assert_allclose(
        np.asarray(gaussian.gaussian_nll(mean, logvar, jnp.asarray(targets))), nll, rtol=1e-4
    )
    layers = params["members"]["params"]
    decay = sum(
        w * 0.5 * np.sum(np.asarray(layers[f"Dense_{i}"]["kernel"], np.float64) ** 2)
        for i, w in enumerate(TINY.weight_decays)
    )
    bounds = 0.01 * float(np.sum(params["max_logvar"]) - np.sum(params["min_logvar"]))
    loss, metrics = gaussian.batch_loss(model, params, jnp.asarray(inputs), jnp.asarray(targets))
    assert float(metrics["decay"]) == pytest.approx(decay, rel=1e-5)
    assert float(metrics["bounds"]) == pytest.approx(bounds, rel=1e-5)
    assert float(loss) == pytest.approx(nll.sum() + decay + bounds, rel=1e-5)


def test_every_parameter_gets_a_gradient_and_masking_equals_a_smaller_batch():
    model = gaussian.GaussianModel(TINY, obs_dim=4, act_dim=2)
    params = perturbed_params(model)
    rng = np.random.default_rng(2)
    inputs = jnp.asarray(rng.normal(size=(3, 10, 6)), jnp.float32)
    targets = jnp.asarray(rng.normal(size=(3, 10, 5)), jnp.float32)
    grads = jax.grad(lambda p: gaussian.batch_loss(model, p, inputs, targets)[0])(params)
    for path, g in jax.tree_util.tree_leaves_with_path(grads):
        assert np.abs(np.asarray(g)).max() > 0, jax.tree_util.keystr(path)
    mask = jnp.asarray([1.0] * 7 + [0.0] * 3)
    masked, _ = gaussian.batch_loss(model, params, inputs, targets, mask)
    smaller, _ = gaussian.batch_loss(model, params, inputs[:, :7], targets[:, :7])
    assert float(masked) == pytest.approx(float(smaller), rel=1e-6)


def test_weight_decays_must_match_the_layers():
    with pytest.raises(MobodyError, match="weight_decays"):
        gaussian.Config(hidden_dims=(256, 256, 256), weight_decays=(2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4))
    assert len(gaussian.Config().weight_decays) == len(gaussian.Config().hidden_dims) + 1


def test_step_samples_an_elite_and_penalises_by_the_largest_member_std():
    model = gaussian.GaussianModel(TINY, obs_dim=4, act_dim=2)
    params = perturbed_params(model, seed=3)
    rng = np.random.default_rng(3)
    scaler = {"mean": jnp.asarray(rng.normal(size=6), jnp.float32), "std": jnp.full(6, 2.0)}
    dynamics = gaussian.GaussianDynamics(params, scaler, jnp.asarray([2, 0], jnp.int32), model)
    obs = jnp.asarray(rng.normal(size=(64, 4)), jnp.float32)
    act = jnp.asarray(rng.uniform(-1, 1, (64, 2)), jnp.float32)
    details = gaussian.step_details(dynamics, obs, act, jax.random.PRNGKey(0), penalty=2.5)

    inputs = (np.concatenate([obs, act], 1) - np.asarray(scaler["mean"])) / 2.0
    mean, logvar = np_forward(model, params, inputs)
    mean[..., :-1] += np.asarray(obs)
    std = np.exp(0.5 * logvar)
    u = np.linalg.norm(std, axis=-1).max(axis=0)  # all members, reward dim included
    np.testing.assert_allclose(np.asarray(details.uncertainty), u, rtol=1e-4)
    assert set(np.asarray(details.member).tolist()) == {0, 2}  # elites only
    rows = np.arange(64)
    member = np.asarray(details.member)
    sample = mean[member, rows] + std[member, rows] * np.asarray(details.noise)
    np.testing.assert_allclose(np.asarray(details.next_obs), sample[:, :-1], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(details.raw_reward), sample[:, -1], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(details.reward), sample[:, -1] - 2.5 * u, rtol=1e-4, atol=1e-4)
    next_obs, reward, uncertainty = gaussian.step(dynamics, obs, act, jax.random.PRNGKey(0), penalty=2.5)
    np.testing.assert_array_equal(np.asarray(reward), np.asarray(details.reward))
    # the uncertainty is the non-elite member's too
    assert float(uncertainty.max()) > 0


def test_the_elite_mean_mse_is_the_elites_mean_next_state_and_a_sample_is_steps_own():
    """`mobody.dynamics.scoring` scores a Gaussian model on its next state only (the reward column
    left out), so its MSE compares with the latent model's."""
    from mobody.dynamics import scoring

    model = gaussian.GaussianModel(TINY, obs_dim=11, act_dim=3)
    params = perturbed_params(model, seed=5)
    identity = {"mean": jnp.zeros(14), "std": jnp.ones(14)}
    dynamics = gaussian.GaussianDynamics(params, identity, jnp.asarray([1, 2], jnp.int32), model)
    data = synthetic(40, 4)
    mean, _ = np_forward(model, params, np.concatenate([data.observations, data.actions], 1))
    expected = data.observations + mean[[1, 2], :, :-1].mean(axis=0)
    error = np.mean((expected - data.next_observations) ** 2)
    key = jax.random.PRNGKey(0)
    assert scoring.one_step_mse(dynamics, data, key, mode="elite_mean") == pytest.approx(error, rel=1e-4)
    obs, act = jnp.asarray(data.observations), jnp.asarray(data.actions)
    sampled = gaussian.step(dynamics, obs, act, key, penalty=0.0)[0]
    np.testing.assert_array_equal(np.asarray(scoring.predict(dynamics, obs, act, key, "sample")), sampled)
    one = scoring.rollout_mse(dynamics, data, 1, key, mode="elite_mean")
    assert one["mse"] == pytest.approx(error, rel=1e-4)
    with pytest.raises(ValueError, match="mode must be one of"):
        scoring.one_step_mse(dynamics, data, key, mode="mean")


# --- training: early stopping, elites, snapshots, determinism, cache ---


def test_early_stopping_rule():
    stopping = EarlyStopping(3, threshold=0.01, patience=2, max_epochs=None)
    assert stopping.update(np.array([1.0, 2.0, 3.0])).all()  # the first epoch always improves
    np.testing.assert_array_equal(stopping.update(np.array([0.995, 1.0, 3.5])), [False, True, False])
    assert stopping.stop_reason() is None and stopping.since_update == 0
    stopping.update(np.array([0.5, 1.0, 3.0]))
    assert stopping.since_update == 0
    stopping.update(np.array([0.9, 1.5, 2.99]))
    stopping.update(np.array([0.9, 1.5, 2.99]))
    assert stopping.stop_reason() == "early_stop"
    np.testing.assert_array_equal(stopping.best, [0.5, 1.0, 3.0])
    assert stopping.elites(2) == (0, 1)
    capped = EarlyStopping(3, 0.01, patience=5, max_epochs=1)
    capped.update(np.ones(3))
    assert capped.stop_reason() == "max_epochs"


def linear_task(n: int, seed: int) -> Dataset:
    """s' = s + 0.1 A [s, a] + noise, r = sum(s): a problem the ensemble can learn."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    a = np.random.default_rng(99).normal(size=(5, 3))
    nxt = obs + 0.1 * np.concatenate([obs, act], 1) @ a + 0.01 * rng.normal(size=(n, 3))
    return Dataset(
        observations=obs,
        actions=act,
        rewards=obs.sum(1),
        next_observations=nxt.astype(np.float32),
        terminals=np.zeros(n, bool),
        timeouts=np.arange(n) % 100 == 99,
    )


def test_training_restores_the_best_snapshots_and_picks_elites():
    config = dataclasses.replace(TINY, weight_decays=(2.5e-5, 5e-5, 1e-4), max_epochs=6, batch_size=64)
    source, target = linear_task(900, 0), linear_task(100, 1)
    history = []
    dynamics, info = gaussian.train_gaussian(config, source, target, seed=0, progress=history.append)
    assert (info.source_rows, info.target_rows) == (900, 100)
    assert len(info.holdout) == 200  # min(20% of 1000, 1000)
    assert info.stop_reason == "max_epochs" and info.epochs == 6 == len(history)
    assert info.grad_steps == 6 * math.ceil(800 / 64)
    val = np.asarray(info.val_history)
    assert val[-1].mean() < val[0].mean()  # it learns
    # the restored members are the snapshots with the recorded best holdout MSE
    inputs, targets, _, _ = gaussian.pooled_arrays(source, target)
    rows = np.asarray(info.holdout)
    hold_in = gaussian.standardise(dynamics.scaler, jnp.asarray(inputs[rows]))
    restored = gaussian.holdout_mse(dynamics.model, dynamics.params, hold_in, jnp.asarray(targets[rows]))
    np.testing.assert_allclose(np.asarray(restored), info.best_holdout_mse, rtol=1e-5)
    assert info.elites == tuple(np.argsort(info.best_holdout_mse, kind="stable")[:2].tolist())
    # the scaler is fitted on the training rows only
    train_rows = np.setdiff1d(np.arange(1000), rows)
    np.testing.assert_allclose(np.asarray(dynamics.scaler["mean"]), inputs[train_rows].mean(0), atol=1e-5)


def test_a_source_cap_trains_on_a_random_subset_and_keeps_uncapped_keys():
    """`max_source_rows`: MOBODY's CPU budget for MOPO too (a random source subset; the target
    whole); unset, the config's dict and so every cached model's key are as before it existed."""
    source, target = linear_task(900, 0), linear_task(100, 1)
    rng = np.random.default_rng(0)
    inputs, _, n_source, n_target = gaussian.pooled_arrays(source, target, 300, rng)
    assert (n_source, n_target, len(inputs)) == (300, 100, 400)
    source_pairs = {tuple(r) for r in np.concatenate([source.observations, source.actions], 1).round(5)}
    assert all(tuple(r) in source_pairs for r in inputs[:300].round(5))
    assert len({tuple(r) for r in inputs[:300].round(5)}) == 300  # without replacement
    config = dataclasses.replace(TINY, weight_decays=(2.5e-5, 5e-5, 1e-4), max_epochs=1, max_source_rows=300)
    _, info = gaussian.train_gaussian(config, source, target, seed=0)
    assert (info.source_rows, info.target_rows) == (300, 100)
    assert "max_source_rows" not in gaussian.Config().to_dict()
    assert config.to_dict()["max_source_rows"] == 300
    assert gaussian.Config.from_dict(config.to_dict()) == config


def test_training_is_deterministic_and_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path))
    config = SMOKE.dynamics
    first, info = gaussian.load_or_train(config, DATA["source"], DATA["target"], seed=4)
    (path,) = (tmp_path / "dynamics").glob("gaussian-*.msgpack")
    again, _ = gaussian.train_gaussian(config, DATA["source"], DATA["target"], seed=4)
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    loaded, loaded_info = gaussian.load_or_train(config, DATA["source"], DATA["target"], seed=4)
    assert loaded_info == info
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(loaded), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    other = gaussian.cache_path(config, DATA["source"], DATA["target"], seed=5)
    assert other != path and gaussian.cache_path(config, None, DATA["target"], 4) != path


def test_a_cut_off_training_resumes_and_ends_as_an_uninterrupted_one(tmp_path, monkeypatch):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path))
    config = dataclasses.replace(SMOKE.dynamics, max_epochs=4, max_epochs_since_update=10)
    source, target = DATA["source"], DATA["target"]
    whole, whole_info = gaussian.train_gaussian(config, source, target, seed=2)

    class CutOff(Exception):
        pass

    def cut(m):
        if m["epoch"] == 2:
            raise CutOff

    with pytest.raises(CutOff):
        gaussian.load_or_train(config, source, target, seed=2, progress=cut)
    path = gaussian.cache_path(config, source, target, seed=2)
    partial = path.with_name(path.name + ".partial")
    assert partial.exists() and not path.exists()
    epochs = []
    resumed, info = gaussian.load_or_train(
        config, source, target, seed=2, progress=lambda m: epochs.append(m["epoch"])
    )
    assert epochs == [3, 4] and path.exists() and not partial.exists()
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(resumed), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    timing = {"train_seconds": 0.0, "steps_per_second": 0.0}
    assert dataclasses.replace(info, **timing) == dataclasses.replace(whole_info, **timing)


# --- SAC as MOPO uses it ---


def random_rows(n: int, seed: int, obs_dim: int = 11, act_dim: int = 3) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "observations": jnp.asarray(rng.normal(size=(n, obs_dim)), jnp.float32),
        "actions": jnp.asarray(rng.uniform(-0.9, 0.9, (n, act_dim)), jnp.float32),
        "rewards": jnp.asarray(rng.normal(size=n), jnp.float32),
        "next_observations": jnp.asarray(rng.normal(size=(n, obs_dim)), jnp.float32),
        "terminals": jnp.asarray(rng.random(n) < 0.2, jnp.float32),
    }


def test_sac_losses_and_clamped_temperature_match_a_reference():
    agent = mopo._agent(SMOKE, SPEC)
    state = agent.init(jax.random.PRNGKey(0))
    state = state.replace(log_alpha=jnp.log(jnp.float32(3.0)))  # exp(log_alpha) = 3: clamped to 1
    batch = random_rows(32, 0)
    key = jax.random.PRNGKey(1)
    new, metrics = jax.jit(agent.update)(state, batch, key)
    critic_key, actor_key = jax.random.split(key)
    alpha, gamma = 1.0, SMOKE.sac.discount

    next_act, next_logp = agent.sample_actions(state.actor_params, batch["next_observations"], critic_key)
    next_q = np.asarray(agent.critic.apply(state.target_critic_params, batch["next_observations"], next_act))
    y = np.asarray(batch["rewards"]) + gamma * (1 - np.asarray(batch["terminals"])) * (
        next_q.min(0) - alpha * np.asarray(next_logp)
    )
    q = np.asarray(agent.critic.apply(state.critic_params, batch["observations"], batch["actions"]))
    assert float(metrics["critic_loss"]) == pytest.approx(((q - y) ** 2).mean(1).sum(), rel=1e-4)

    act, logp = agent.sample_actions(state.actor_params, batch["observations"], actor_key)
    q_pi = np.asarray(agent.critic.apply(new.critic_params, batch["observations"], act)).min(0)
    assert float(metrics["actor_loss"]) == pytest.approx(np.mean(alpha * np.asarray(logp) - q_pi), rel=1e-4)
    assert float(metrics["alpha"]) == 1.0

    gap = -float(np.mean(logp)) - (-SPEC.act_dim)
    assert float(metrics["alpha_loss"]) == pytest.approx(math.log(3.0) * gap, rel=1e-4)
    # Adam's first step moves log_alpha by lr against the sign of its gradient (the entropy gap)
    step = math.log(3.0) - float(new.log_alpha)
    assert step == pytest.approx(SMOKE.sac.alpha_lr * np.sign(gap), rel=1e-3)
    # the behaviour-policy SAC (no max_alpha) keeps the unclamped temperature
    plain = sac.SAC(sac.Config(hidden_dims=(32, 32)), 11, 3)
    assert float(plain.temperature(state.log_alpha)) == pytest.approx(3.0)


def test_actor_lr_is_a_cosine_stepped_per_epoch():
    config = mopo.Config()
    schedule = mopo.actor_lr(config, total_steps=10_000)  # 10 epochs of 1,000 steps
    for count in (0, 999, 1000, 5500, 9999):
        epoch = count // 1000
        expected = 1e-4 * 0.5 * (1 + math.cos(math.pi * epoch / 10))
        assert float(schedule(jnp.asarray(count))) == pytest.approx(expected, rel=1e-5)
    assert mopo.actor_lr(dataclasses.replace(config, actor_cosine=False), 10_000) == 1e-4


def test_batch_mixes_real_and_model_rows():
    config = mopo.Config()
    assert (config.real_batch, config.model_batch) == (12, 244)  # OfflineRL-Kit's int(256 * 0.05)
    assert mopo.draws(config) == {"real": ("real", 12)}
    balanced = dataclasses.replace(SMOKE, balanced_real=True)
    assert mopo.draws(dataclasses.replace(config, balanced_real=True)) == {
        "source": ("source", 6),
        "target": ("target", 6),
    }
    models = untrained_models(from_module(mopo), balanced, SPEC, jax.random.PRNGKey(0))
    buffers = mopo.setup(balanced, SPEC, buffers_from(DATA), models, jax.random.PRNGKey(0))
    assert {"source", "target", "real"} <= set(buffers) and set(models) == {"dynamics"}
    assert buffers["real"]["rewards"].shape[0] == 800  # source rows, then target rows
    assert set(mopo.setup(SMOKE, SPEC, buffers_from(DATA), models, jax.random.PRNGKey(0))) == {"real"}
    state = mopo.init(balanced, SPEC, jax.random.PRNGKey(1))
    state = jax.jit(lambda s, b, m, k: mopo.periodic(balanced, SPEC, s, b, m, k))(
        state, buffers, models, jax.random.PRNGKey(2)
    )
    batch = {name: random_rows(size, i) for i, (name, (_, size)) in enumerate(mopo.draws(balanced).items())}
    new, metrics = jax.jit(lambda s, b, k: mopo.update(balanced, SPEC, s, b, k))(
        state, batch, jax.random.PRNGKey(3)
    )
    assert float(metrics["model_rows"]) == SMOKE.rollout_starts
    # each refresh's mean uncertainty and penalty over the kept rows are logged
    assert float(metrics["rollout_uncertainty"]) > 0
    assert float(metrics["rollout_penalty"]) == pytest.approx(
        balanced.penalty * float(metrics["rollout_uncertainty"])
    )
    for name in ("actor_params", "critic_params", "target_critic_params"):
        before, after = jax.tree.leaves(getattr(state.agent, name)), jax.tree.leaves(getattr(new.agent, name))
        assert all(not np.allclose(a, b) for a, b in zip(before, after, strict=True)), name
    assert np.isfinite(float(metrics["model_reward"]))


# --- rollouts ---


def rollout_once(config):
    models = untrained_models(from_module(mopo), config, SPEC, jax.random.PRNGKey(0))
    buffers = mopo.setup(config, SPEC, buffers_from(DATA), models, jax.random.PRNGKey(0))
    state = mopo.init(config, SPEC, jax.random.PRNGKey(1))
    return jax.jit(lambda s, b, m, k: mopo.periodic(config, SPEC, s, b, m, k))(
        state, buffers, models, jax.random.PRNGKey(2)
    )


def test_rollouts_stop_terminated_branches_and_label_terminals_by_the_rule():
    config = dataclasses.replace(SMOKE, rollout_length=2)
    state = rollout_once(config)
    starts = config.rollout_starts
    assert state.buffer.capacity == starts * 2 * config.model_retain_epochs
    rows = {k: np.asarray(v[: int(state.buffer.size)]) for k, v in state.buffer.data.items()}
    done = np.asarray(dyn.termination(TASK)(jnp.asarray(rows["next_observations"])))
    np.testing.assert_array_equal(rows["terminals"].astype(bool), done)
    first = rows["terminals"][:starts].astype(bool)
    assert 0 < first.sum() < starts  # some branches end, some go on
    assert int(state.buffer.size) == starts + int((~first).sum())  # only live branches take step 2
    # step 2 starts where step 1's live branches ended
    np.testing.assert_array_equal(rows["observations"][starts:], rows["next_observations"][:starts][~first])
    # the real start states come from the pooled data
    pooled = {tuple(o) for o in np.concatenate([d.observations for d in DATA.values()]).round(5)}
    assert all(tuple(o) in pooled for o in rows["observations"][:starts].round(5))


# --- end to end ---


def metrics_of(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


TRAIN = TrainConfig(steps=200, eval_every=100, eval_episodes=1, final_eval_episodes=1)


def test_end_to_end_run_is_deterministic(tmp_path, monkeypatch):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    first = Run(tmp_path / "a", "mopo", TASK, SMOKE, TRAIN, DATA).run()
    lines = metrics_of(first.run_dir)
    assert [line["step"] for line in lines] == [0, 100, 200]
    assert lines[-1]["model_rows"] == 2 * SMOKE.rollout_starts  # rollouts at steps 0 and 100
    assert all(np.isfinite(v) for line in lines for v in line.values())
    assert len(list((tmp_path / "store" / "dynamics").glob("gaussian-*.msgpack"))) == 1
    second = Run(tmp_path / "b", "mopo", TASK, SMOKE, TRAIN, DATA).run()  # loads the cached model
    assert metrics_of(second.run_dir) == lines
    assert second.final_returns == first.final_returns


@pytest.mark.slow
def test_resume_with_the_model_buffer_equals_an_uninterrupted_run(tmp_path, monkeypatch):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    whole = Run(tmp_path / "whole", "mopo", TASK, SMOKE, TRAIN, DATA).run()

    class Interrupt(Exception):
        pass

    def stop(step, total, evaluation):
        if step == 100:
            raise Interrupt

    with pytest.raises(Interrupt):
        Run(tmp_path / "cut", "mopo", TASK, SMOKE, TRAIN, DATA).run(progress=stop)
    resumed = Run.resume(tmp_path / "cut", DATA).run()  # the model buffer comes from the checkpoint
    assert metrics_of(resumed.run_dir) == metrics_of(whole.run_dir)
    assert resumed.final_returns == whole.final_returns
