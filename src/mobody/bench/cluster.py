"""The cluster contract of a Ray grid (docs/cluster.md), checked on every node before any cell
starts: each node runs the driver's mobody (the same code, by a hash of its files) and sees the
driver's data store and results directory at the same paths (a shared file system). A node that
does not is refused with one line naming it.

The check: the driver writes a one-off token file into the store and the results directory, then
asks every alive node, by a zero-CPU task pinned to it, to read both tokens back and hash its own
mobody; the tokens are removed whatever the answers.
"""

from __future__ import annotations

import os
import secrets
import socket
from pathlib import Path

from mobody.errors import MobodyError
from mobody.versions import code_fingerprint

TOKEN_PREFIX = ".mobody-cluster-check-"
CHECK_SECONDS = 120.0
"""How long the driver waits for every node's answer."""


def node_report(paths: dict[str, str], token: str, fingerprint: str) -> dict:
    """On one node: what of the contract it breaks (an empty list: nothing)."""
    problems = []
    if code_fingerprint() != fingerprint:
        problems.append("runs another mobody (its code differs from the driver's)")
    for what, root in paths.items():
        try:
            seen = (Path(root) / (TOKEN_PREFIX + token)).read_text()
        except OSError:
            seen = None
        if seen != token:
            problems.append(f"cannot see the {what} {root}")
    return {"host": socket.gethostname(), "pid": os.getpid(), "problems": problems}


def check_cluster(ray, store: Path, results: Path) -> int:
    """Refuse (MobodyError, one line) if any alive node breaks the contract; the number of nodes."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    token = secrets.token_hex(16)
    paths = {"data store": str(store), "results directory": str(results)}
    written = []
    try:
        for root in (store, results):
            root.mkdir(parents=True, exist_ok=True)
            path = root / (TOKEN_PREFIX + token)
            path.write_text(token)
            written.append(path)
        nodes = [node for node in ray.nodes() if node.get("Alive")]
        remote = ray.remote(num_cpus=0, max_retries=0)(node_report)
        answers = {}
        for node in nodes:
            pinned = NodeAffinitySchedulingStrategy(node["NodeID"], soft=False)
            ref = remote.options(scheduling_strategy=pinned).remote(paths, token, code_fingerprint())
            answers[ref] = node
        for ref, node in answers.items():
            name = f"{node.get('NodeManagerAddress', '?')} ({node['NodeID'][:8]})"
            try:
                report = ray.get(ref, timeout=CHECK_SECONDS)
            except Exception as error:  # noqa: BLE001 - a node that cannot even run the check
                raise MobodyError(
                    f"cluster check: node {name} did not answer ({type(error).__name__})"
                ) from None
            if report["problems"]:
                raise MobodyError(
                    f"cluster check: node {name} {'; '.join(report['problems'])}: every node needs the"
                    " driver's mobody and the store and results directory at the same paths (docs/cluster.md)"
                )
        return len(nodes)
    finally:
        for path in written:
            path.unlink(missing_ok=True)
