"""Whether a dataset in the store is one to keep: `mobody data make` collects again made data
collected in the order its episodes finished (mobody before 2026-12-24, which favoured short
episodes: `mobody.data.collect`) or by a behaviour policy mobody withdrew
(`mobody.data.policy_files.WITHDRAWN_POLICIES`), after moving it beside itself."""

from __future__ import annotations

import logging
from pathlib import Path

from mobody.data.collect import EPISODE_ORDER
from mobody.data.dataset import Dataset
from mobody.data.hdf5 import load_hdf5
from mobody.data.policy_files import WITHDRAWN_POLICIES

log = logging.getLogger(__name__)

STALE_SUFFIX = ".finished-order"
"""What a dataset collected in the order its episodes finished is renamed to (`collect`'s doc)."""
WITHDRAWN_SUFFIX = ".withdrawn"
"""What a stored policy mobody withdrew (`WITHDRAWN_POLICIES`), and data it collected, is renamed to."""


def collected_in_order(metadata: dict) -> bool:
    """Whether a dataset's metadata says made data was collected in `collect`'s length-independent
    episode order (data made before 2026-12-24 took episodes as they finished, which favours short
    ones). Imported data: True."""
    if not isinstance(metadata, dict) or metadata.get("origin") != "made":
        return True
    collection = metadata.get("collection")
    return isinstance(collection, dict) and collection.get("order") == EPISODE_ORDER


def move_aside(path: Path, suffix: str) -> Path:
    """Rename mobody's file `path` beside itself (`NAME<suffix>`, replacing an older copy there)."""
    aside = path.with_name(path.name + suffix)
    path.replace(aside)
    return aside


def stored_to_keep(path: Path, task: str, domain: str, built: list[str]) -> Dataset | None:
    """The stored dataset at `path` if there is one to keep, else None (to be collected; call under
    the entry's lock). Made data collected in the order its episodes finished, or by a withdrawn
    policy, is not kept: it is renamed beside itself (the rows a run trained on are not lost; a run
    resumed on the new rows is refused by its checksums), and `built` says so."""
    if not path.exists():
        return None
    dataset = load_hdf5(path, task=task, domain=domain)
    behavior = dataset.metadata.get("behavior") if isinstance(dataset.metadata, dict) else None
    digest = behavior.get("policy_sha256") if isinstance(behavior, dict) else None
    if digest in WITHDRAWN_POLICIES:
        aside = move_aside(path, WITHDRAWN_SUFFIX)
        log.warning("%s data %s was collected by %s: moved to %s", domain, path.name,
                    WITHDRAWN_POLICIES[digest], aside.name)  # fmt: skip
        built.append(f"{domain} data collected again (by a withdrawn policy: {aside.name})")
        return None
    if collected_in_order(dataset.metadata):
        return dataset
    aside = move_aside(path, STALE_SUFFIX)
    log.warning(
        "%s data %s was collected in the order its episodes finished (mobody before 2026-12-24),"
        " which favours short episodes: moved to %s, collecting it again from the same policy",
        domain, path.name, aside.name,
    )  # fmt: skip
    built.append(f"{domain} data collected again (the old rows: {aside.name})")
    return None
