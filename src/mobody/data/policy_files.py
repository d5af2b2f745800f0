"""Behaviour-policy files: how `mobody data make` saves and loads the SAC policies that collect its
data, and the actor-only policies that ship with mobody.

A saved policy is flax msgpack of `{"state": full SAC training state, "behavior": JSON metadata}`;
a shipped one (`actor_only`) keeps only `actor_params` (the actor is what collects; a tenth of the
bytes) and says so in its metadata (`actor_only`). Where a policy file is stored, and under which
name, is the build's business (`mobody.data.make`, `mobody.data.store.policy_path`).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import flax.serialization
import jax

from mobody import sac
from mobody.checks import from_dict
from mobody.data import store
from mobody.errors import MobodyError

SHIPPED_POLICIES = Path(__file__).parent / "policies"
"""Behaviour policies that come with mobody, named like their store files (actor only)."""

WITHDRAWN_POLICIES = {
    "7a8bf3ce6efa97f96f908d2c26eb4220810f099dfd875bfe17485c251abf290a": (
        "walker2d's campaign source policy shipped on 2026-12-21, chosen by a lucky 5-episode"
        " evaluation (its data at normalized 49.8 for a band of 57.1-67.1)"
    ),
    "7024d7fcd1070c9c00fdbcc4271cab65dbdadd1a866061c306c08468d4576185": (
        "walker2d-gravity-0.1's campaign target policy shipped on 2026-12-21, chosen by a lucky"
        " 5-episode evaluation (50 new episodes at normalized 20.3 for a band of 40-60)"
    ),
}
"""sha256 of policy files mobody shipped and withdrew -> why. A store copied them under the names
their confirmed replacements ship with now, so the name alone does not tell them apart."""


def withdrawn_policy(path: Path) -> str | None:
    """Why the policy file at `path` was withdrawn, if it is one mobody shipped and withdrew."""
    return WITHDRAWN_POLICIES.get(hashlib.sha256(path.read_bytes()).hexdigest()) if path.is_file() else None


def shipped_policy(store_path: Path) -> Path | None:
    """The shipped copy of the behaviour policy stored at `store_path`, if mobody has one."""
    path = SHIPPED_POLICIES / store_path.name
    return path if path.is_file() else None


def save_policy(state: sac.State, behavior: dict, path: Path) -> bytes:
    """Write the policy file atomically; the bytes written."""
    payload = {"state": flax.serialization.to_state_dict(state), "behavior": json.dumps(behavior)}
    data = flax.serialization.msgpack_serialize(payload)
    with store.atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return data


def load_policy(agent: sac.SAC, path: Path) -> tuple[sac.State, dict]:
    """The SAC state and metadata of the policy file at `path` (an actor-only file: the actor
    loaded, critics fresh), the metadata with the file it came from (`with_file`)."""
    data = path.read_bytes()
    try:
        payload = flax.serialization.msgpack_restore(data)
        fresh = agent.init(jax.random.PRNGKey(0))
        if "state" in payload:
            state = flax.serialization.from_state_dict(fresh, payload["state"])
        else:  # an actor-only (shipped) policy: what collects data; critics start fresh
            actor = flax.serialization.from_state_dict(fresh.actor_params, payload["actor_params"])
            state = fresh.replace(actor_params=actor)
        behavior = json.loads(payload["behavior"])
    except Exception as error:  # a file we did not write, or another network size
        raise MobodyError(f"{path}: not a behaviour policy for this task and config ({error})") from None
    return state, with_file(behavior, path, data)


def with_file(behavior: dict, path: Path, data: bytes) -> dict:
    """The policy's metadata with the file it is stored in and the sha256 of its bytes `data`
    (what the data's metadata records of the policy that collected it)."""
    digest = hashlib.sha256(data).hexdigest()
    return behavior | {"policy_file": path.name, "policy_sha256": digest}


def actor_only(path: Path, extra: dict | None = None) -> bytes:
    """The bytes of an actor-only copy of the behaviour policy saved at `path` (what ships: the
    actor is what collects; a tenth of the full training state), `extra` added to its metadata."""
    payload = flax.serialization.msgpack_restore(path.read_bytes())
    behavior = json.loads(payload["behavior"]) | {"actor_only": True} | (extra or {})
    slim = {"actor_params": payload["state"]["actor_params"], "behavior": json.dumps(behavior)}
    return flax.serialization.msgpack_serialize(slim)


def collecting_policy(dataset, seed: int):
    """The policy that collected `dataset` (a `mobody data make` dataset), sampling as it did:
    (host policy obs[n, d] -> actions[n, a], the policy file it was loaded from).

    The file is the one the data's metadata names, in the store or shipped with mobody, and only
    if its sha256 is the one the metadata recorded (the policy that really collected the rows).
    MobodyError for data that names no such policy (imported data) or whose policy is gone."""
    from mobody.data.behavior import BehaviorConfig, sampling_policy

    metadata = dataset.metadata
    label = metadata.get("dataset_name", "the dataset")
    behavior, make = metadata.get("behavior"), metadata.get("make")
    config = make.get("config") if isinstance(make, dict) else None
    domain = metadata.get("domain", "target")
    training = config.get(f"{domain}_training") if isinstance(config, dict) else None
    name = behavior.get("policy_file") if isinstance(behavior, dict) else None
    digest = behavior.get("policy_sha256") if isinstance(behavior, dict) else None
    if not (isinstance(name, str) and isinstance(digest, str) and isinstance(training, dict)):
        raise MobodyError(
            f"{label} names no behaviour policy of `mobody data make` (imported data?):"
            " its collecting policy cannot be run"
        )
    try:
        sac_config = from_dict(BehaviorConfig, training).sac
    except (TypeError, ValueError, AttributeError, MobodyError) as error:
        raise MobodyError(f"{label}: its behaviour policy's recorded training is damaged ({error})") from None
    stored = store.policy_file(name)
    found = [p for p in (stored, shipped_policy(stored)) if p is not None and p.is_file()]
    for path in found:
        if hashlib.sha256(path.read_bytes()).hexdigest() == digest:
            agent = sac.SAC(sac_config, dataset.obs_dim, dataset.act_dim)
            state, _ = load_policy(agent, path)
            return sampling_policy(agent, state.actor_params, jax.random.PRNGKey(seed)), path
    where = ", ".join(str(p) for p in found) + " (other bytes)" if found else "neither stored nor shipped"
    raise MobodyError(f"{label} was collected by {name} (sha256 {digest[:12]}…), which is gone: {where}")
