"""MOBODY latent dynamics: losses vs NumPy, stop-gradients, shapes, training bookkeeping, step, cache.

Tiny networks and a toy linear system keep compilation and training to seconds; all training
tests share one network config and one pair of datasets so the compiled passes are reused.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mobody.artifacts import cached
from mobody.data.dataset import Dataset
from mobody.dynamics import termination
from mobody.dynamics.fitting import split_holdout, subsample_rows, usable_rows
from mobody.dynamics.latent import (
    Config,
    LatentDynamics,
    LatentModel,
    Noise,
    artifact,
    batch_loss,
    cache,
    holdout_mse,
    load_or_train,
    loss_terms,
    make_dynamics,
    pairwise_diff_uncertainty,
    step,
    step_actions,
    step_details,
    train_latent,
    variant_config,
)
from mobody.dynamics.latent.training import (
    device_arrays,
    finetune_start,
    init_optimiser,
    pass_model,
    train_passes,
)
from mobody.dynamics.scoring import one_step_mse, rollout_mse, rollout_starts
from mobody.errors import MobodyError

OBS, ACT = 3, 2
TINY = Config(
    num_members=3,
    num_elites=2,
    latent_dim=4,
    encoder_hidden=(16,),
    action_encoder_hidden=(8,),
    transition_hidden=(16,),
    reward_hidden=(16,),
    batch_size=32,
    max_epochs=3,
)


def linear_system(rows: int, seed: int, action_gain: float, episode: int = 20) -> Dataset:
    """s' = 0.9 s + action_gain * a B, episodes of `episode` steps ending in timeouts."""
    rng = np.random.default_rng(seed)
    b = np.random.default_rng(99).normal(size=(ACT, OBS)) * 0.5
    obs = np.zeros((rows, OBS))
    next_obs = np.zeros((rows, OBS))
    actions = rng.uniform(-1, 1, (rows, ACT))
    state = rng.normal(size=OBS)
    for i in range(rows):
        if i % episode == 0:
            state = rng.normal(size=OBS)
        obs[i] = state
        state = 0.9 * state + action_gain * actions[i] @ b
        next_obs[i] = state
    timeouts = (np.arange(rows) % episode) == episode - 1
    rewards = -0.1 * np.sum(next_obs**2, axis=1) + actions[:, 0]
    return Dataset(obs, actions, rewards, next_obs, np.zeros(rows, bool), timeouts)


LOSS_TERMS = jax.jit(loss_terms, static_argnums=(0, 4, 5))
BATCH_LOSS = jax.jit(batch_loss, static_argnums=(0, 4))

SOURCE = linear_system(600, seed=0, action_gain=1.0)
TARGET = linear_system(200, seed=1, action_gain=1.5)


FIXTURE = dataclasses.replace(TINY, max_epochs=12)


@pytest.fixture(scope="module")
def trained():
    return train_latent(FIXTURE, SOURCE, TARGET, seed=0)


def random_batch(model: LatentModel, rows: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    e = model.config.num_members

    def normal(*shape):
        return jnp.asarray(rng.normal(size=shape), jnp.float32)

    return {
        "observations": normal(e, rows, model.obs_dim),
        "actions": jnp.asarray(rng.uniform(-1, 1, (e, rows, model.act_dim)), jnp.float32),
        "next_observations": normal(e, rows, model.obs_dim),
        "rewards": normal(e, rows),
        "mask": jnp.asarray([1.0] * (rows - 2) + [0.0, 0.0]),
    }


def random_noise(model: LatentModel, rows: int, seed: int) -> Noise:
    rng = np.random.default_rng(seed)
    e, dz = model.config.num_members, model.config.latent_dim
    fields = [rng.normal(size=(e, rows, dz)) for _ in range(6)] + [rng.normal(size=(e, rows, model.obs_dim))]
    return Noise(*(jnp.asarray(f, jnp.float32) for f in fields))


def masked(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per-member mean over real rows and all features."""
    keep = mask.astype(bool)
    return np.stack([member[keep].mean() for member in x])


def np_block(params, name: str, x: np.ndarray) -> np.ndarray:
    """A block of every member in NumPy: Dense layers (x W + b) with Swish between them."""
    layers = params[name]["params"]
    for i in range(len(layers)):
        kernel, bias = (np.asarray(layers[f"Dense_{i}"][k], np.float64) for k in ("kernel", "bias"))
        x = np.einsum("ebi,eio->ebo", x, kernel) + bias[:, None, :]
        if i < len(layers) - 1:
            x = x / (1 + np.exp(-x))
    return x


def np_predict(model: LatentModel, params, obs: np.ndarray, act: np.ndarray, domain: str = "target"):
    """Inference-mode next state of every member, (E, B, obs)."""
    e, dz = model.config.num_members, model.config.latent_dim
    obs, act = np.broadcast_to(obs, (e, *obs.shape)), np.broadcast_to(act, (e, *act.shape))
    mu = np_block(params, "encoder", obs)[..., :dz]
    effect = np_block(params, model.action_block(domain), np.concatenate([mu, act], -1))[..., :dz]
    return np_block(params, "transition", mu + effect)


def np_reward(params, obs, act, next_obs) -> np.ndarray:
    """Every member's reward mean; 2-D inputs go to every member."""
    e = len(next(iter(params["reward"]["params"].values()))["bias"])
    parts = [np.broadcast_to(x, (e, *x.shape[-2:])) for x in (obs, act, next_obs)]
    return np_block(params, "reward", np.concatenate(parts, -1))[..., 0]


def numpy_terms(model: LatentModel, params, batch: dict, noise: Noise, domain: str) -> dict:
    """The losses computed in NumPy from the parameters."""
    o, a, n, r = (
        np.asarray(batch[k], np.float64) for k in ("observations", "actions", "next_observations", "rewards")
    )
    mask = np.asarray(batch["mask"])
    dz = model.config.latent_dim
    enc_s, enc_n = np_block(params, "encoder", o), np_block(params, "encoder", n)
    mu_s, lv_s, mu_n, lv_n = enc_s[..., :dz], enc_s[..., dz:], enc_n[..., :dz], enc_n[..., dz:]

    def sample(mu, lv, eps):
        return mu + np.exp(0.5 * lv) * np.asarray(eps)

    def step_latent(z):
        return z + np_block(params, model.action_block(domain), np.concatenate([z, a], -1))[..., :dz]

    def decode(z):
        return np_block(params, "transition", z)

    out = {"transition": masked((decode(step_latent(sample(mu_s, lv_s, noise.transition))) - n) ** 2, mask)}
    pred = decode(step_latent(sample(mu_s, lv_s, noise.reward_latent)))
    fake = pred + np.asarray(noise.reward_next_obs) * np.std(pred, axis=0, ddof=1)
    r_fake, r_true = np_reward(params, o, a, fake), np_reward(params, o, a, n)
    out["reward_predicted"] = masked((r_fake - r) ** 2, mask)
    out["reward_true"] = masked((r_true - r) ** 2, mask)
    out["reward"] = out["reward_predicted"] + out["reward_true"]
    out["recon_s"] = masked((decode(sample(mu_s, lv_s, noise.recon_s)) - o) ** 2, mask)
    out["recon_next"] = masked((decode(sample(mu_n, lv_n, noise.recon_next)) - n) ** 2, mask)
    out["kl_s"] = -0.5 * masked(1 + lv_s - mu_s**2 - np.exp(lv_s), mask)
    out["kl_next"] = -0.5 * masked(1 + lv_n - mu_n**2 - np.exp(lv_n), mask)
    rep_pred = step_latent(sample(mu_s, lv_s, noise.rep_s))
    out["representation"] = masked((rep_pred - sample(mu_n, lv_n, noise.rep_next)) ** 2, mask)
    c = model.config
    out["encoder"] = (
        c.reconstruction_weight * (out["recon_s"] + out["recon_next"])
        + c.kl_weight * (out["kl_s"] + out["kl_next"])
        + out["representation"]
    )
    return out


# ---------------------------------------------------------------- architecture


def test_default_blocks_have_the_authors_shapes_and_init():
    model = LatentModel(Config(), obs_dim=17, act_dim=6)
    params = model.init(jax.random.PRNGKey(0))
    layers = {
        name: [(p["kernel"].shape, p["bias"].shape) for p in params[name]["params"].values()]
        for name in params
    }
    assert layers == {
        "encoder": [((7, 17, 256), (7, 256)), ((7, 256, 256), (7, 256)), ((7, 256, 32), (7, 32))],
        "action_source": [((7, 22, 32), (7, 32)), ((7, 32, 32), (7, 32))],
        "action_target": [((7, 22, 32), (7, 32)), ((7, 32, 32), (7, 32))],
        "transition": [((7, 16, 256), (7, 256)), ((7, 256, 256), (7, 256)), ((7, 256, 17), (7, 17))],
        "reward": [((7, 40, 256), (7, 256)), ((7, 256, 256), (7, 256)), ((7, 256, 2), (7, 2))],
    }
    kernel = np.asarray(params["reward"]["params"]["Dense_1"]["kernel"])
    assert kernel.std() == pytest.approx(1 / (2 * np.sqrt(256)), rel=0.02)
    assert np.abs(kernel).max() <= 2.0
    assert not np.allclose(kernel[0], kernel[1])  # members are initialised independently
    assert all(float(jnp.abs(p["bias"]).max()) == 0 for p in params["encoder"]["params"].values())

    # output shapes, traced only: 2-D inputs go to every member
    obs, act = jnp.zeros((5, 17)), jnp.zeros((5, 6))
    shapes = jax.eval_shape(
        lambda p: (
            model.encode(p, obs),
            model.action_effect(p, jnp.zeros((7, 5, 16)), act, "source"),
            model.predict(p, obs, act),
            model.reward(p, obs, act, obs),
        ),
        params,
    )
    (mu, logvar), effect, prediction, reward = shapes
    assert mu.shape == logvar.shape == effect.shape == (7, 5, 16)
    assert prediction.shape == (7, 5, 17)
    assert reward.shape == (7, 5)


def test_single_action_encoder_shares_one_block():
    model = LatentModel(dataclasses.replace(TINY, single_action_encoder=True), OBS, ACT)
    assert set(model.init(jax.random.PRNGKey(0))) == {"encoder", "action", "transition", "reward"}
    assert model.action_block("source") == model.action_block("target") == "action"


def test_variant_configs():
    assert variant_config("mobody") == Config()
    assert not variant_config("no_cycle").cycle_loss
    for name in ("target_only", "combined", "pretrain_finetune"):
        config = variant_config(name)
        assert (config.train_domains, config.single_action_encoder, config.cycle_loss) == (name, True, False)
    with pytest.raises(MobodyError):
        Config(train_domains="mixed")
    assert Config.from_dict(Config().to_dict()) == Config()


# ---------------------------------------------------------------- losses


@pytest.mark.parametrize("domain", ["source", "target"])
def test_loss_terms_match_numpy(domain):
    model = LatentModel(TINY, OBS, ACT)
    params = model.init(jax.random.PRNGKey(1))
    batch, noise = random_batch(model, 6, seed=2), random_noise(model, 6, seed=3)
    terms = LOSS_TERMS(model, params, batch, noise, domain)
    expected = numpy_terms(model, params, batch, noise, domain)
    assert set(terms) == set(expected)
    for name, value in expected.items():
        np.testing.assert_allclose(np.asarray(terms[name]), value, rtol=2e-4, atol=1e-6, err_msg=name)
    assert np.all(expected["kl_s"] > 0)

    # totals: members summed; source T + 1 E + 0.01 R, target T + 5 E + 1 R
    loss, metrics = BATCH_LOSS(model, params, batch, noise, domain)
    w_e, w_r = (5.0, 1.0) if domain == "target" else (1.0, 0.01)
    total = sum(expected[k].sum() * w for k, w in (("transition", 1.0), ("encoder", w_e), ("reward", w_r)))
    assert float(loss) == pytest.approx(total, rel=1e-4)
    assert float(metrics["transition"]) == pytest.approx(expected["transition"].sum(), rel=1e-4)

    # cycle_loss=False (--no_vae 1) drops the whole encoder loss
    no_cycle = LatentModel(dataclasses.replace(TINY, cycle_loss=False), OBS, ACT)
    loss, metrics = BATCH_LOSS(no_cycle, params, batch, noise, domain)
    assert float(loss) == pytest.approx(
        expected["transition"].sum() + w_r * expected["reward"].sum(), rel=1e-4
    )
    assert "encoder" not in metrics

    # A3 as the paper states it: reconstruction and KL dropped, the representation loss kept
    paper_a3 = LatentModel(variant_config("no_cycle_paper", TINY), OBS, ACT)
    loss, _ = BATCH_LOSS(paper_a3, params, batch, noise, domain)
    expected_a3 = sum(
        expected[k].sum() * w for k, w in (("transition", 1), ("representation", w_e), ("reward", w_r))
    )
    assert float(loss) == pytest.approx(expected_a3, rel=1e-4)

    # the code published with the paper (D24): the encoder loss is 0.01 x 5e-5 x sum ||W||^2 / 2
    published = LatentModel(variant_config("encoder_2025", TINY), OBS, ACT)
    loss, metrics = BATCH_LOSS(published, params, batch, noise, domain)
    kernels = [np.asarray(leaf, np.float64) for path, leaf in jax.tree_util.tree_leaves_with_path(params)
               if path[-1].key == "kernel"]  # fmt: skip
    decay = 0.01 * 5e-5 * 0.5 * sum(float((k**2).sum()) for k in kernels)  # summed over members too
    expected_2025 = expected["transition"].sum() + w_r * expected["reward"].sum() + w_e * decay
    assert float(loss) == pytest.approx(expected_2025, rel=1e-4)
    assert float(metrics["encoder"]) == pytest.approx(decay, rel=1e-4)


def test_encoder_forms_are_named_variants_and_keep_old_cache_keys():
    from mobody.dynamics.latent.cache import key_config

    assert (
        variant_config("mobody").encoder_loss == "full" and variant_config("no_cycle").encoder_loss == "none"
    )
    assert variant_config("encoder_2025").encoder_loss == "decay_2025"
    assert "encoder_form" not in key_config(Config())  # models cached before the option keep their key
    assert key_config(variant_config("encoder_2025"))["encoder_form"] == "decay_2025"
    assert key_config(variant_config("encoder_2025"))["decay_2025_form"] == 2  # the authors' 1/2 form
    assert "decay_2025_form" not in key_config(variant_config("no_cycle_paper"))
    with pytest.raises(MobodyError, match="encoder_form"):
        Config(encoder_form="sideways")
    with pytest.raises(MobodyError, match="cycle_loss"):
        Config(cycle_loss=False, encoder_form="representation_only")


def test_padding_rows_do_not_change_the_losses():
    model = LatentModel(TINY, OBS, ACT)
    params = model.init(jax.random.PRNGKey(1))
    batch, noise = random_batch(model, 6, seed=2), random_noise(model, 6, seed=3)
    changed = dict(batch, observations=batch["observations"].at[:, -2:].set(50.0))
    a = LOSS_TERMS(model, params, batch, noise, "target")
    b = LOSS_TERMS(model, params, changed, noise, "target")
    for name in a:
        np.testing.assert_allclose(np.asarray(a[name]), np.asarray(b[name]), rtol=1e-5, err_msg=name)


def test_representation_term_stops_the_gradient_at_the_next_state_latent():
    model = LatentModel(TINY, OBS, ACT)
    params = model.init(jax.random.PRNGKey(4))
    batch, noise = random_batch(model, 6, seed=5), random_noise(model, 6, seed=6)

    def term(name, p, b):
        return jnp.sum(loss_terms(model, p, b, noise, "target")[name])

    def with_constant_target(p, b):
        """The representation term with z_s' computed outside the differentiated function."""
        mu_n, lv_n = model.encode(params, b["next_observations"])
        z_target = mu_n + jnp.exp(0.5 * lv_n) * noise.rep_next
        mu, lv = model.encode(p, b["observations"])
        z = mu + jnp.exp(0.5 * lv) * noise.rep_s
        mask = b["mask"][None, :, None]
        diff = (model.next_latent(p, z, b["actions"], "target") - z_target) ** 2
        return jnp.sum(jnp.sum(diff * mask, axis=(1, 2)) / (jnp.sum(mask) * TINY.latent_dim))

    @jax.jit
    def gradients(p, b):
        return (
            jax.grad(lambda x: term("representation", p, x))(b),
            jax.grad(lambda x: term("recon_next", p, x))(b),
            jax.grad(lambda q: term("representation", q, b))(p),
            jax.grad(lambda q: with_constant_target(q, b))(p),
        )

    grad_inputs, recon_grad, grads, reference = gradients(params, batch)
    assert float(jnp.abs(grad_inputs["next_observations"]).max()) == 0.0  # z_s' is a constant target
    assert float(jnp.abs(grad_inputs["observations"]).max()) > 0.0
    # the s' path is differentiable elsewhere (reconstruction), so the zero above is the stop-gradient
    assert float(jnp.abs(recon_grad["next_observations"]).max()) > 0.0

    norms = {k: float(sum(jnp.abs(x).sum() for x in jax.tree.leaves(v))) for k, v in grads.items()}
    assert norms["transition"] == norms["reward"] == norms["action_source"] == 0.0
    assert norms["encoder"] > 0 and norms["action_target"] > 0
    # the encoder gradient equals that of the same term with z_s' precomputed as a constant
    for got, want in zip(
        jax.tree.leaves(grads["encoder"]), jax.tree.leaves(reference["encoder"]), strict=True
    ):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-7)


def test_reward_loss_is_not_detached_from_the_transition_model():
    model = LatentModel(TINY, OBS, ACT)
    params = model.init(jax.random.PRNGKey(7))
    batch, noise = random_batch(model, 6, seed=8), random_noise(model, 6, seed=9)

    @jax.jit
    def transition_grads(p):
        def grad(name):
            return jax.grad(lambda q: jnp.sum(loss_terms(model, q, batch, noise, "source")[name]))(p)

        return [sum(jnp.abs(x).sum() for x in jax.tree.leaves(grad(n)["transition"])) for n in names]

    names = ("reward_predicted", "reward_true")
    predicted, true = transition_grads(params)
    assert float(predicted) > 0  # through s'_fake and its ensemble std
    assert float(true) == 0


# ---------------------------------------------------------------- inference


def test_pairwise_diff_uncertainty_matches_numpy():
    means = np.random.default_rng(0).normal(size=(5, 7, 4))
    for drop_last in (True, False):
        x = means[..., :-1] if drop_last else means
        expected = np.linalg.norm(x - x.mean(axis=0), axis=-1).max(axis=0)
        got = jax.jit(pairwise_diff_uncertainty, static_argnums=1)(jnp.asarray(means), drop_last)
        np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-5)


def test_step_samples_elites_with_ensemble_std_noise():
    model = LatentModel(TINY, OBS, ACT)
    dynamics = LatentDynamics(model.init(jax.random.PRNGKey(10)), jnp.asarray([0, 2], jnp.int32), model)
    rng = np.random.default_rng(11)
    rows = 4000
    obs = jnp.asarray(rng.normal(size=(rows, OBS)), jnp.float32)
    act = jnp.asarray(rng.uniform(-1, 1, (rows, ACT)), jnp.float32)
    key = jax.random.PRNGKey(12)
    d = jax.jit(step_details)(dynamics, obs, act, key, penalty=0.1)

    means = np_predict(model, dynamics.params, np.asarray(obs), np.asarray(act))
    reward_heads = np_reward(dynamics.params, np.asarray(obs), np.asarray(act), np.asarray(d.next_obs))
    np.testing.assert_allclose(np.asarray(d.means), means, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(d.std), means.std(axis=0, ddof=1), rtol=1e-4, atol=1e-6)
    member = np.asarray(d.member)
    assert set(np.unique(member)) == {0, 2}  # elites only, both used
    assert abs((member == 0).mean() - 0.5) < 0.05
    chosen = means[member, np.arange(rows)]
    np.testing.assert_allclose(
        np.asarray(d.next_obs), chosen + np.asarray(d.std * d.noise), rtol=1e-5, atol=1e-5
    )
    noise = np.asarray(d.noise)
    assert abs(noise.mean()) < 0.03 and abs(noise.std() - 1) < 0.03
    np.testing.assert_allclose(np.asarray(d.raw_reward), reward_heads.mean(axis=0), rtol=1e-5, atol=1e-6)
    x = means[..., :-1]
    u = np.linalg.norm(x - x.mean(axis=0), axis=-1).max(axis=0)
    np.testing.assert_allclose(np.asarray(d.uncertainty), u, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(d.reward), np.asarray(d.raw_reward) - 0.1 * u, rtol=1e-5, atol=1e-6)

    jit_step = jax.jit(functools.partial(step, block_rows=rows))  # one block: step_details' draws
    next_obs, reward, uncertainty = jit_step(dynamics, obs, act, key, penalty=0.1)
    np.testing.assert_allclose(np.asarray(next_obs), np.asarray(d.next_obs), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(reward), np.asarray(d.reward), rtol=1e-5, atol=1e-6)
    raw = jit_step(dynamics, obs, act, key, penalty=0.0)[1]  # penalty = 0: the raw reward
    np.testing.assert_allclose(np.asarray(raw), np.asarray(d.raw_reward), rtol=1e-5, atol=1e-6)
    other = jit_step(dynamics, obs, act, jax.random.PRNGKey(13), penalty=0.1)[0]
    assert not np.allclose(np.asarray(other), np.asarray(next_obs))


def test_step_actions_shares_the_encoder_and_blocks_large_batches():
    """Several action sets from the same states, and rows beyond `block_rows` in padded blocks with
    their own keys: each block equals `step_details` on that block."""
    model = LatentModel(TINY, OBS, ACT)
    dynamics = LatentDynamics(model.init(jax.random.PRNGKey(10)), jnp.asarray([0, 2], jnp.int32), model)
    rng = np.random.default_rng(3)
    rows, block = 10, 4
    obs = jnp.asarray(rng.normal(size=(rows, OBS)), jnp.float32)
    acts = tuple(jnp.asarray(rng.uniform(-1, 1, (rows, ACT)), jnp.float32) for _ in range(2))
    key = jax.random.PRNGKey(4)
    results = jax.jit(functools.partial(step_actions, block_rows=block, penalty=5.0))(
        dynamics, obs, acts, key
    )
    assert len(results) == 2 and all(r[0].shape == (rows, OBS) and r[1].shape == (rows,) for r in results)
    padded_obs = jnp.pad(obs, ((0, 2), (0, 0)))
    for b, block_key in enumerate(jax.random.split(key, 3)):
        for i, act_key in enumerate(jax.random.split(block_key, 2)):
            cut = slice(b * block, (b + 1) * block)
            d = step_details(
                dynamics, padded_obs[cut], jnp.pad(acts[i], ((0, 2), (0, 0)))[cut], act_key, penalty=5.0
            )
            n = min(block, rows - b * block)
            for got, want in zip(results[i], (d.next_obs, d.reward, d.uncertainty), strict=True):
                np.testing.assert_allclose(
                    np.asarray(got[cut][:n]), np.asarray(want[:n]), rtol=1e-5, atol=1e-6
                )
    # a single action set in one block is `step` with the key itself
    single = step(dynamics, obs, acts[0], key, penalty=0.1)
    d = step_details(dynamics, obs, acts[0], key, penalty=0.1)
    np.testing.assert_allclose(np.asarray(single[0]), np.asarray(d.next_obs), rtol=1e-6)


def test_termination_divergence_guard():
    ok = jnp.asarray([[1.2, 0.1] + [0.0] * 15])
    far = ok.at[0, 5].set(150.0)
    walker = termination("walker2d")
    assert not bool(walker(ok)[0]) and bool(walker(far)[0])  # the authors' |s'| < 100 bound
    assert not bool(termination("walker2d", divergence_guard=False)(far)[0])
    cheetah = jnp.zeros((2, 17)).at[1, 3].set(-100.0)
    np.testing.assert_array_equal(np.asarray(termination("halfcheetah")(cheetah)), [False, True])
    assert not bool(jnp.any(termination("halfcheetah", divergence_guard=False)(cheetah)))
    assert not bool(jax.jit(termination("halfcheetah"))(jnp.zeros((1, 17)))[0])


def test_step_inside_a_scanned_rollout(trained):
    """How a policy trainer uses the model: step + termination inside jit/lax.scan."""
    dynamics = make_dynamics(*trained)
    done_fn = termination("halfcheetah")

    @jax.jit
    def rollout(dynamics, obs, key):
        def body(carry, k):
            state, alive = carry
            act = jnp.tanh(state[:, :ACT])  # stand-in policy
            next_obs, reward, u = step(dynamics, state, act, k, penalty=0.1)
            done = done_fn(next_obs)
            return (next_obs, alive & ~done), (next_obs, reward, u, done)

        return jax.lax.scan(body, (obs, jnp.ones(obs.shape[0], bool)), jax.random.split(key, 4))[1]

    next_obs, reward, u, done = rollout(
        dynamics, jnp.asarray(TARGET.observations[:10]), jax.random.PRNGKey(0)
    )
    assert next_obs.shape == (4, 10, OBS) and reward.shape == u.shape == done.shape == (4, 10)
    assert bool(jnp.all(jnp.isfinite(next_obs))) and bool(jnp.all(u >= 0))


def test_one_step_and_rollout_mse(trained):
    dynamics = make_dynamics(*trained)
    key = jax.random.PRNGKey(0)
    one = one_step_mse(dynamics, TARGET, key, mode="elite_mean")
    h1 = rollout_mse(dynamics, TARGET, 1, key, mode="elite_mean")
    assert h1["num_starts"] == len(TARGET) and h1["mse"] == pytest.approx(one, rel=1e-5)
    h5 = rollout_mse(dynamics, TARGET, 5, key, max_starts=50)
    assert h5["num_starts"] == 50 and h5["per_step"].shape == (5,)

    # windows never cross an episode end or a missing next observation
    data = linear_system(10, seed=0, action_gain=1.0, episode=5)
    data.next_observation_missing[7] = True
    np.testing.assert_array_equal(rollout_starts(data, 2), [0, 1, 2, 3, 5, 8])


# ---------------------------------------------------------------- training


def test_holdout_split_leaves_out_rows_without_next_observation():
    data = linear_system(100, seed=0, action_gain=1.0)
    data.next_observation_missing[:10] = True
    rows = usable_rows(data)
    train, hold = split_holdout(rows, 0.2, 1000, np.random.default_rng(0))
    assert len(hold) == 18 and len(train) == 72
    assert set(train) | set(hold) == set(range(10, 100)) and not set(train) & set(hold)
    assert len(split_holdout(np.arange(10_000), 0.2, 500, np.random.default_rng(0))[1]) == 500


def replay_early_stopping(history, threshold, patience, max_epochs):
    """The authors' bookkeeping, on the recorded per-epoch holdout MSEs."""
    best = np.full(len(history[0]), 1e10)
    since = 0
    for epoch, val in enumerate(np.asarray(history), start=1):
        improved = (best - val) / best > threshold
        best = np.where(improved, val, best)
        since = 0 if improved.any() else since + 1
        if since >= patience:
            return best, epoch, "early_stop"
        if max_epochs is not None and epoch >= max_epochs:
            return best, epoch, "max_epochs"
    raise AssertionError("training ran past its stopping point")


def test_a_model_knows_the_target_data_it_was_trained_on(trained):
    _, info = trained
    assert info.target_rows == len(TARGET) and info.trained_target(TARGET) is TARGET
    assert info.trained_target(TARGET.first(150)) is None  # fewer rows
    assert info.trained_target(linear_system(200, seed=2, action_gain=1.5)) is None  # other rows
    cut = dataclasses.replace(info, target_rows=150, target_checksum=TARGET.first(150).checksum())
    rows = cut.trained_target(TARGET)  # trained with --target-rows 150 on this data: those rows
    assert len(rows) == 150 and rows.checksum() == TARGET.first(150).checksum()
    older = dataclasses.replace(info, target_rows=0, target_checksum="")  # a file without a checksum
    assert older.trained_target(TARGET) is TARGET
    assert older.trained_target(TARGET.first(max(info.target_holdout))) is None


def test_training_restores_snapshots_and_picks_elites(trained):
    params, info = trained
    best, epochs, reason = replay_early_stopping(info.target_val_history, 0.01, 5, 12)
    assert (info.epochs, info.stop_reason) == (epochs, reason)
    # per epoch ceil(480/32) source steps + 3 passes x ceil(160/32) target steps
    assert info.grad_steps == info.epochs * (15 + 3 * 5)
    assert info.steps_per_second > 0 and len(info.source_val_history) == info.epochs
    np.testing.assert_allclose(info.best_holdout_mse, best, rtol=1e-6)
    assert info.elites == tuple(np.argsort(best, kind="stable")[:2])
    # the restored parameters are the snapshots: they reproduce each member's best holdout MSE
    holdout = device_arrays(TARGET, np.asarray(info.target_holdout))
    model = LatentModel(TINY, OBS, ACT)
    np.testing.assert_allclose(np.asarray(holdout_mse(model, params, holdout, "target")), best, rtol=1e-5)
    assert len(info.target_holdout) == 40 and len(info.source_holdout) == 120
    # it learned: every member beats the untrained model
    untrained = np.asarray(holdout_mse(model, model.init(jax.random.PRNGKey(0)), holdout, "target"))
    assert np.all(best < 0.5 * untrained.min())


def test_early_stopping_on_a_toy_problem():
    config = dataclasses.replace(TINY, improvement_threshold=0.3, max_epochs_since_update=2, max_epochs=30)
    epochs = []
    _, info = train_latent(config, SOURCE, TARGET, seed=0, progress=lambda m: epochs.append(m["epoch"]))
    assert info.stop_reason == "early_stop" and info.epochs < 30
    assert epochs == list(range(1, info.epochs + 1))
    best, epoch, reason = replay_early_stopping(info.target_val_history, 0.3, 2, 30)
    assert (epoch, reason) == (info.epochs, "early_stop")
    np.testing.assert_allclose(info.best_holdout_mse, best, rtol=1e-6)
    assert info.elites == tuple(np.argsort(best, kind="stable")[:2])


def test_training_is_deterministic_for_a_seed():
    config = dataclasses.replace(TINY, max_epochs=1)
    a, info_a = train_latent(config, SOURCE, TARGET, seed=3)
    b, info_b = train_latent(config, SOURCE, TARGET, seed=3)
    c, _ = train_latent(config, SOURCE, TARGET, seed=4)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert info_a.target_val_history == info_b.target_val_history
    assert info_a.target_holdout == info_b.target_holdout
    assert not np.allclose(
        np.asarray(a["encoder"]["params"]["Dense_0"]["kernel"]), c["encoder"]["params"]["Dense_0"]["kernel"]
    )


VARIANTS = {
    # the schedules on the fixture's networks (the compiled passes are shared)
    "target_only": dataclasses.replace(TINY, train_domains="target_only", max_epochs=1),
    "combined": dataclasses.replace(TINY, train_domains="combined", max_epochs=1),
    "pretrain_finetune": dataclasses.replace(TINY, train_domains="pretrain_finetune", max_epochs=1),
    # the Table-3 form: one action encoder, no cycle loss
    "table3_target_only": variant_config("target_only", dataclasses.replace(TINY, max_epochs=1)),
}


@pytest.mark.parametrize("name", list(VARIANTS))
def test_variants_train_one_epoch(name):
    config = VARIANTS[name]
    phases = []
    source = None if config.train_domains == "target_only" else SOURCE
    params, info = train_latent(config, source, TARGET, seed=0, progress=lambda m: phases.append(m["phase"]))
    assert set(params) == set(LatentModel(config, OBS, ACT).blocks())
    assert np.all(np.isfinite(info.best_holdout_mse)) and len(info.elites) == 2
    # target: 3 passes x 5 batches; source: 15 batches; combined: one pass over 480 + 160 rows
    steps = {"target_only": 15, "combined": 20, "pretrain_finetune": 15 + 15, "table3_target_only": 15}
    assert info.grad_steps == steps[name]
    if name == "pretrain_finetune":
        assert phases == ["pretrain", "finetune"] and info.pretrain_epochs == 1
    else:
        assert phases == [config.train_domains]
    if config.train_domains == "target_only":
        assert info.source_holdout == () and info.source_val_history == ()
    else:
        assert len(info.source_holdout) == 120 and len(info.source_val_history) == 1


def test_max_source_rows_trains_on_a_subset_and_keeps_the_holdouts():
    full_config = dataclasses.replace(TINY, max_epochs=1)
    _, full = train_latent(full_config, SOURCE, TARGET, seed=0)
    _, capped = train_latent(dataclasses.replace(full_config, max_source_rows=96), SOURCE, TARGET, seed=0)
    # ceil(96/32) source steps instead of ceil(480/32), then the same 3 x 5 target steps
    assert (full.grad_steps, capped.grad_steps) == (15 + 15, 3 + 15)
    assert capped.source_holdout == full.source_holdout and capped.target_holdout == full.target_holdout
    rows = subsample_rows(np.arange(100, 600), 96, np.random.default_rng(0))
    assert len(np.unique(rows)) == 96 and np.all(np.diff(rows) > 0) and rows.min() >= 100
    np.testing.assert_array_equal(subsample_rows(np.arange(50), 96, np.random.default_rng(0)), np.arange(50))
    with pytest.raises(MobodyError, match="max-source-rows"):
        Config(max_source_rows=0)


def test_a_source_pass_leaves_the_target_encoder_and_its_adam_state_alone(trained):
    """torch's Adam skips parameters whose gradient is None; so does a pass for the other domain."""
    model = pass_model(LatentModel(TINY, OBS, ACT))
    params = model.init(jax.random.PRNGKey(0))
    opt_state = init_optimiser(TINY, params)
    data = device_arrays(SOURCE, np.arange(480))  # the fixture's source shapes: the pass is compiled
    order = jnp.asarray(np.random.default_rng(0).integers(0, 480, (3, 480)), jnp.int32)
    new_params, new_opt, metrics = train_passes(
        model, params, opt_state, data, order, jax.random.PRNGKey(1), "source", 1
    )
    for name in params:
        same = all(
            np.array_equal(a, b)
            for a, b in zip(jax.tree.leaves(params[name]), jax.tree.leaves(new_params[name]), strict=True)
        )
        assert same == (name == "action_target"), name
    for a, b in zip(
        jax.tree.leaves(opt_state["action_target"]), jax.tree.leaves(new_opt["action_target"]), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(new_opt["action_source"][0].count) == int(new_opt["encoder"][0].count) == 15
    assert np.isfinite(float(metrics["loss"]))

    # the 2025 code's decay covers every layer: there the target encoder moves on a source pass
    published = pass_model(LatentModel(variant_config("encoder_2025", TINY), OBS, ACT))
    decayed, decayed_opt, _ = train_passes(
        published, params, opt_state, data, order, jax.random.PRNGKey(1), "source", 1
    )
    moved = jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - np.asarray(b)).max()),
                         params["action_target"], decayed["action_target"])  # fmt: skip
    assert max(jax.tree.leaves(moved)) > 0 and int(decayed_opt["action_target"][0].count) == 15


def test_finetune_starts_the_target_action_encoder_from_the_source_one():
    params = LatentModel(TINY, OBS, ACT).init(jax.random.PRNGKey(0))
    started = finetune_start(TINY, params)
    assert started["action_target"] is params["action_source"]
    assert started["encoder"] is params["encoder"] and params["action_target"] is not params["action_source"]


# ---------------------------------------------------------------- cache


def test_cache_round_trip(tmp_path, monkeypatch, trained):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path))
    config = dataclasses.replace(TINY, max_epochs=1)
    params, info = load_or_train(config, SOURCE, TARGET, seed=0)
    path = cache.cache_path(config, SOURCE, TARGET, 0)
    assert path.parent == tmp_path / "dynamics" and path.exists()
    left = [p.name for p in path.parent.iterdir() if p.suffix != ".lock"]  # the lock stays, by design
    assert left == [path.name]  # no temporary files left

    def no_training(*args, **kwargs):
        raise AssertionError("should have loaded the cached model")

    monkeypatch.setattr(artifact, "train_latent", no_training)
    loaded, loaded_info = load_or_train(config, SOURCE, TARGET, seed=0)
    assert loaded_info == info
    for x, y in zip(jax.tree.leaves(params), jax.tree.leaves(loaded), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert cache.cache_path(config, SOURCE, TARGET, 1) != path
    assert cache.cache_path(dataclasses.replace(config, kl_weight=0.1), SOURCE, TARGET, 0) != path
    assert cache.cache_path(dataclasses.replace(config, max_source_rows=100), SOURCE, TARGET, 0) != path
    # fields added after cache format 1 stay out of the key while None: old models keep their keys
    assert "max_source_rows" not in cache.key_config(config)
    changed = TARGET.select(np.arange(len(TARGET) - 1))
    assert cache.cache_path(config, SOURCE, changed, 0) != path

    # a torn cache file (a crash mid-copy, a full disk) is trained again, not a traceback
    path.write_bytes(path.read_bytes()[:1000])
    monkeypatch.undo()
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path))
    again, again_info = load_or_train(config, SOURCE, TARGET, seed=0)
    assert again_info.best_holdout_mse == info.best_holdout_mse
    for x, y in zip(jax.tree.leaves(params), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert load_or_train(config, SOURCE, TARGET, seed=0)[1] == again_info  # the file is whole again


def test_concurrent_users_of_one_model_train_it_once(tmp_path):
    import concurrent.futures
    import time

    calls = []

    def train():
        calls.append(1)
        time.sleep(0.3)
        return ("model",)

    def save(path, result):  # mobody.artifacts.cached passes the whole result
        (model,) = result
        path.write_text(model)

    def load(path):
        return (path.read_text(),)

    path = tmp_path / "dynamics" / "m.msgpack"
    with concurrent.futures.ThreadPoolExecutor(4) as pool:  # flock is per open file: threads count
        results = list(pool.map(lambda _: cached(path, load, train, save), range(4)))
    assert results == [("model",)] * 4 and len(calls) == 1


class CutOff(Exception):
    """Stands for a killed process: raised from the progress callback after an epoch."""


def cut_after(epochs: int, phase: str | None = None):
    def progress(m):
        if (phase is None or m.get("phase") == phase) and m["epoch"] >= epochs:
            raise CutOff

    return progress


def assert_same_training(a, b):
    (params_a, info_a), (params_b, info_b) = a, b
    for x, y in zip(jax.tree.leaves(params_a), jax.tree.leaves(params_b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    timing = ("train_seconds", "steps_per_second")
    assert dataclasses.replace(info_a, **{k: 0.0 for k in timing}) == dataclasses.replace(
        info_b, **{k: 0.0 for k in timing}
    )


@pytest.mark.parametrize("train_domains", ["both", "pretrain_finetune"])
def test_a_cut_off_training_resumes_and_ends_as_an_uninterrupted_one(tmp_path, monkeypatch, train_domains):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path))
    config = dataclasses.replace(TINY, max_epochs=4, train_domains=train_domains)
    uninterrupted = train_latent(config, SOURCE, TARGET, seed=5)
    path = cache.cache_path(config, SOURCE, TARGET, 5)
    partial = path.with_name(path.name + ".partial")
    # pretrain_finetune is cut in each phase: after pretraining epoch 2, then after finetuning epoch 1
    cuts = [cut_after(2)] if train_domains == "both" else [cut_after(2, "pretrain"), cut_after(1, "finetune")]
    for cut in cuts:
        with pytest.raises(CutOff):
            load_or_train(config, SOURCE, TARGET, seed=5, progress=cut)
        assert partial.exists() and not path.exists()
    epochs = []
    resumed = load_or_train(config, SOURCE, TARGET, seed=5, progress=lambda m: epochs.append(m["epoch"]))
    assert epochs == ([3, 4] if train_domains == "both" else [2, 3, 4])  # only the epochs left ran
    assert_same_training(resumed, uninterrupted)
    assert path.exists() and not partial.exists()  # the finished model replaces its checkpoint
    assert_same_training(load_or_train(config, SOURCE, TARGET, seed=5), uninterrupted)


def test_a_damaged_checkpoint_or_a_retrain_starts_over(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path))
    config = dataclasses.replace(TINY, max_epochs=2)
    uninterrupted = train_latent(config, SOURCE, TARGET, seed=6)
    path = cache.cache_path(config, SOURCE, TARGET, 6)
    partial = path.with_name(path.name + ".partial")
    partial.parent.mkdir(parents=True)
    partial.write_bytes(b"not a checkpoint")
    epochs = []
    trained_model = load_or_train(
        config, SOURCE, TARGET, seed=6, progress=lambda m: epochs.append(m["epoch"])
    )
    assert epochs == [1, 2] and "starting over" in caplog.text
    assert_same_training(trained_model, uninterrupted)
    with pytest.raises(CutOff):
        load_or_train(config, SOURCE, TARGET, seed=6, progress=cut_after(1), retrain=True)
    epochs.clear()  # a retrain does not resume: it trains every epoch, then replaces the checkpoint
    load_or_train(config, SOURCE, TARGET, seed=6, progress=lambda m: epochs.append(m["epoch"]), retrain=True)
    assert epochs == [1, 2] and not partial.exists()


def test_error_parts_by_hand_for_both_latent_forms():
    """`scoring.error_parts` (dynamics eval --breakdown): each part is the MSE of that prediction
    computed by hand; one action encoder for both domains gives no `source_action_encoder`."""
    from mobody.dynamics.scoring import error_parts

    data = linear_system(50, seed=3, action_gain=1.0)
    obs, act, nxt = (jnp.asarray(getattr(data, f)) for f in ("observations", "actions", "next_observations"))
    for single in (False, True):
        model = LatentModel(dataclasses.replace(TINY, single_action_encoder=single), OBS, ACT)
        dynamics = LatentDynamics(
            params=model.init(jax.random.PRNGKey(1)), elites=jnp.asarray([2, 0]), model=model
        )
        parts = error_parts(dynamics, data, chunk=16)  # chunks summed as one pass
        elites = dynamics.elites

        def mse(prediction):
            return float(jnp.mean((prediction - nxt) ** 2))

        assert parts["rows"] == 50 and parts["rows_checksum"] == data.checksum()
        assert parts["model"] == pytest.approx(
            mse(model.predict(dynamics.params, obs, act)[elites].mean(0)), rel=1e-5
        )
        assert parts["no_change"] == pytest.approx(mse(obs), rel=1e-5)
        mu, _ = model.encode(dynamics.params, nxt)
        assert parts["reconstruction"] == pytest.approx(
            mse(model.decode(dynamics.params, mu)[elites].mean(0)), rel=1e-5
        )
        assert np.mean(parts["per_dim"]) == pytest.approx(parts["model"]) and len(parts["per_dim"]) == OBS
        if single:
            assert "source_action_encoder" not in parts
        else:
            source = model.predict(dynamics.params, obs, act, "source")[elites].mean(0)
            assert parts["source_action_encoder"] == pytest.approx(mse(source), rel=1e-5)
            assert parts["source_action_encoder"] != parts["model"]
