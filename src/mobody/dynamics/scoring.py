"""How well a trained dynamics model predicts next states, for either kind: MOBODY's latent
ensemble or MOPO's Gaussian one (`predict`), on a dataset's rows (`one_step_mse`), open loop along
its trajectories (`rollout_mse`), or along new target-domain transitions of a policy
(`policy_mse`: the run's own policy, the paper's Table 3 measure, or the policy that collected the
target data, whose new rows no model trained on, so every model of a task is scored on the same
rows). The MSE is over the next state only (MOPO's reward column left out), so the two kinds
compare.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from mobody.data.dataset import Dataset
from mobody.dynamics.gaussian import cache as gaussian_files
from mobody.dynamics.gaussian import inference as gaussian
from mobody.dynamics.latent import cache as latent_files
from mobody.dynamics.latent import inference as latent
from mobody.errors import MobodyError

Dynamics = latent.LatentDynamics | gaussian.GaussianDynamics

MODES = ("sample", "elite_mean")

BEHAVIOUR_SEED_OFFSET = 1_000_000
"""Added to a seed for new episodes of the policy that collected a task's target data, away from
the seeds that collected the data (so the rows are new): `mobody dynamics eval
--behaviour-transitions` and `mobody bench models`."""


def _check_mode(mode: str) -> None:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


def predict(dynamics: Dynamics, obs, act, key, mode: str) -> jax.Array:
    """Next states (B, obs) of either kind of model (`mode`: sample or elite_mean, see each kind's
    `predict`)."""
    if isinstance(dynamics, latent.LatentDynamics):
        return latent.predict(dynamics, obs, act, key, mode)
    if isinstance(dynamics, gaussian.GaussianDynamics):
        return gaussian.predict(dynamics, obs, act, key, mode)
    raise TypeError(f"not a dynamics model: {type(dynamics).__name__}")


@functools.partial(jax.jit, static_argnames="mode")
def _one_step_chunk(dynamics: Dynamics, obs, act, next_obs, key, mode: str):
    return jnp.sum((predict(dynamics, obs, act, key, mode) - next_obs) ** 2)


def one_step_mse(
    dynamics: Dynamics,
    dataset: Dataset,
    key: jax.Array,
    mode: str = "sample",
    chunk: int = 8192,
) -> float:
    """Next-state MSE (mean over rows and dims) on a dataset's rows with a next observation.

    `mode="sample"` scores what the model's `step` returns (a noisy elite sample, as the authors'
    eval diagnostics); `"elite_mean"` the mean of the elites' predictions.
    """
    _check_mode(mode)
    rows = np.flatnonzero(~dataset.next_observation_missing)
    total = 0.0
    for i, start in enumerate(range(0, len(rows), chunk)):
        part = rows[start : start + chunk]
        total += float(
            _one_step_chunk(
                dynamics,
                jnp.asarray(dataset.observations[part]),
                jnp.asarray(dataset.actions[part]),
                jnp.asarray(dataset.next_observations[part]),
                jax.random.fold_in(key, i),
                mode,
            )
        )
    return total / (len(rows) * dataset.obs_dim)


def rollout_starts(dataset: Dataset, horizon: int) -> np.ndarray:
    """Rows i whose next `horizon` transitions i..i+h-1 stay in one episode, all with a next state."""
    n = len(dataset)
    if horizon < 1 or n < horizon:
        return np.zeros(0, dtype=np.int64)
    bad_next = np.concatenate([[0], np.cumsum(dataset.next_observation_missing)])
    ends = np.concatenate([[0], np.cumsum(dataset.terminals | dataset.timeouts)])
    starts = np.arange(n - horizon + 1)
    no_missing = bad_next[starts + horizon] - bad_next[starts] == 0
    # an episode end may only be at the window's last row
    no_end_inside = ends[starts + horizon - 1] - ends[starts] == 0
    return starts[no_missing & no_end_inside]


@functools.partial(jax.jit, static_argnames="mode")
def _rollout_chunk(dynamics: Dynamics, obs0, actions, true_next, key, mode: str):
    """Open-loop rollout of the dataset's actions; squared error summed over (rows, dims) per step."""

    def body(state, xs):
        act, target, k = xs
        nxt = predict(dynamics, state, act, k, mode)
        return nxt, jnp.sum((nxt - target) ** 2)

    keys = jax.random.split(key, actions.shape[0])
    _, errors = jax.lax.scan(body, obs0, (actions, true_next, keys))
    return errors


def rollout_mse(
    dynamics: Dynamics,
    dataset: Dataset,
    horizon: int,
    key: jax.Array,
    mode: str = "sample",
    max_starts: int | None = None,
    chunk: int = 4096,
) -> dict[str, np.ndarray | float | int]:
    """Model rollouts along the dataset's own trajectories (its actions, open loop) vs its states.

    From every start whose next `horizon` transitions stay in one episode (or `max_starts` of them
    at random), the model is stepped with the logged actions; returns `mse` (mean over steps, starts
    and dims), `per_step` (h,) and `num_starts`. Termination is ignored: the data says where the
    real episode went. For the paper's Table 3 MSE on held-out target data.
    """
    _check_mode(mode)
    starts = rollout_starts(dataset, horizon)
    if len(starts) == 0:
        raise MobodyError(
            f"no {horizon} consecutive transitions lie inside one episode of the data:"
            " use a shorter --horizon"
        )
    key, pick_key = jax.random.split(key)
    if max_starts is not None and len(starts) > max_starts:
        picked = np.asarray(jax.random.choice(pick_key, len(starts), (max_starts,), replace=False))
        starts = np.sort(starts[picked])
    offsets = np.arange(horizon)
    per_step = np.zeros(horizon)
    for i, begin in enumerate(range(0, len(starts), chunk)):
        part = starts[begin : begin + chunk]
        window = part[None, :] + offsets[:, None]  # (h, M)
        errors = _rollout_chunk(
            dynamics,
            jnp.asarray(dataset.observations[part]),
            jnp.asarray(dataset.actions[window]),
            jnp.asarray(dataset.next_observations[window]),
            jax.random.fold_in(key, i),
            mode,
        )
        per_step += np.asarray(errors, dtype=np.float64)
    per_step /= len(starts) * dataset.obs_dim
    return {"mse": float(per_step.mean()), "per_step": per_step, "num_starts": len(starts)}


def dataset_scores(
    dynamics: Dynamics, dataset: Dataset, horizon: int, key: jax.Array, mode: str = "sample"
) -> dict:
    """The one-step MSE on a dataset's rows and the `horizon`-step open-loop rollout MSE along
    them (`key` as `policy_mse` uses it)."""
    along = rollout_mse(dynamics, dataset, horizon, jax.random.fold_in(key, 1), mode)
    return {
        "transitions": len(dataset),
        "transitions_checksum": dataset.checksum(),
        "one_step": one_step_mse(dynamics, dataset, key, mode),
        "rollout": float(along["mse"]),
        "horizon": horizon,
        "rollout_starts": int(along["num_starts"]),
    }


def new_transitions(task: str, policy, transitions: int, seed: int, domain: str = "target") -> Dataset:
    """`transitions` new rows of `policy` (obs -> actions, NumPy) in one domain of the task, on 10
    envs from `seed`: the rows depend only on the task, the domain, the policy and the seed."""
    from mobody.data.collect import collect

    return collect(task, domain, policy, transitions, num_envs=min(10, transitions), seed=seed)


@jax.jit
def _squared_errors(prediction, truth):
    """Per-dim squared error summed over rows, (obs,)."""
    return jnp.sum((prediction - truth) ** 2, axis=0)


def error_parts(dynamics: Dynamics, dataset: Dataset, chunk: int = 8192) -> dict:
    """Where a model's one-step next-state error comes from, on a dataset's rows with a next
    observation (every number an MSE over rows and dims, of elites' means: no sampling noise):
    `model`, the prediction the model's rollouts are centred on; `no_change`, predicting s' = s
    (the scale of the task's motion); `per_dim`, the model's MSE per state dim. A latent model
    also gives `source_action_encoder` (the same latent transition with the source domain's
    action encoder, which its rollouts never use) and `reconstruction` (phi_T(phi_E(s')) against
    s', how much its latent loses of a state, not a bound on its predictions); a latent model with one action
    encoder for both domains (the Table-3 variants) gives only `reconstruction`."""
    latent_model = isinstance(dynamics, latent.LatentDynamics)
    two_encoders = latent_model and not dynamics.model.config.single_action_encoder
    names = ["model", "no_change"] + (["reconstruction"] if latent_model else [])
    names += ["source_action_encoder"] if two_encoders else []
    sums = {name: np.zeros(dataset.obs_dim) for name in names}
    rows = np.flatnonzero(~dataset.next_observation_missing)
    if len(rows) == 0:
        raise MobodyError("no rows with a next observation to score")
    key = jax.random.PRNGKey(0)  # elites' means: the key is not used
    for start in range(0, len(rows), chunk):
        part = rows[start : start + chunk]
        obs, act, nxt = (
            jnp.asarray(getattr(dataset, f)[part]) for f in ("observations", "actions", "next_observations")
        )
        predictions = {"model": predict(dynamics, obs, act, key, "elite_mean"), "no_change": obs}
        if latent_model:
            model, params, elites = dynamics.model, dynamics.params, dynamics.elites
            if two_encoders:
                source_encoder = model.predict(params, obs, act, "source")
                predictions["source_action_encoder"] = jnp.mean(source_encoder[elites], 0)
            mu, _ = model.encode(params, nxt)
            predictions["reconstruction"] = jnp.mean(model.decode(params, mu)[elites], 0)
        for name, prediction in predictions.items():
            sums[name] += np.asarray(_squared_errors(prediction, nxt), dtype=np.float64)
    parts = {name: float(total.sum() / (len(rows) * dataset.obs_dim)) for name, total in sums.items()}
    parts["per_dim"] = [float(x) for x in sums["model"] / len(rows)]
    return {"rows": len(rows), "rows_checksum": dataset.checksum(), **parts}


def policy_mse(
    dynamics: Dynamics,
    task: str,
    policy,
    transitions: int,
    horizon: int,
    key: jax.Array,
    seed: int = 0,
    mode: str = "sample",
) -> dict:
    """The model's MSE along new target-domain transitions of `policy` (`new_transitions`), then
    `dataset_scores` on them. With a run's own policy it is the paper's Table 3 measure. Models
    scored with the same task, policy and seed are scored on the same rows (their checksum is
    returned)."""
    return dataset_scores(dynamics, new_transitions(task, policy, transitions, seed), horizon, key, mode)


def load_model(path) -> tuple[str, Dynamics, object]:
    """(kind, dynamics, info) of a cached model file of either kind: latent or gaussian."""
    errors = []
    for kind, module in (("latent", latent_files), ("gaussian", gaussian_files)):
        try:
            loaded, info = module.load(path)
        except Exception as error:  # a file of the other kind, or not a model at all
            errors.append(f"as a {kind} model: {error}")
            continue
        return kind, (latent.make_dynamics(loaded, info) if kind == "latent" else loaded), info
    raise MobodyError(f"{path}: not a dynamics model ({'; '.join(errors)})")
