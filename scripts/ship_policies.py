"""Copy a task's medium-level behaviour policies from the store into mobody's shipped ones.

    python scripts/ship_policies.py halfcheetah-gravity-5.0 [--train] [--seed 0]

With --train it first builds the task's `demo` datasets with `mobody data make --preset demo
--force` semantics (SAC trained anew, about an hour per task on 2 cores); without it the
policies must already be in the store (`mobody data make TASK --preset demo`). The copies are
actor-only (what collects data) and land in `src/mobody/data/policies/`, named like their store
files, so the next build of that task on any machine collects instead of training. Refuses a
policy that missed its band: a shipped policy has to be at the level it claims.
"""

from __future__ import annotations

import argparse
import sys

from mobody.data import make, policy_files
from mobody.envs import get_task


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("task")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--train", action="store_true", help="train the policies anew first")
    parser.add_argument(
        "--domain", choices=("source", "target", "both"), default="both",
        help="ship only this domain's policy (a robot's source policy while a target one missed its band)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    task = get_task(args.task).name
    config = make.PRESETS["demo"]
    if args.train:
        make.make_datasets(task, "demo", args.seed, config=config, force=True)
    build = make._Build(task, "demo", args.seed, config, False, None)
    policy_files.SHIPPED_POLICIES.mkdir(exist_ok=True)
    for domain in ("source", "target") if args.domain == "both" else (args.domain,):
        stored = build._policy_path(domain)
        if not stored.exists():
            print(f"no {domain} policy in the store ({stored}); run with --train", file=sys.stderr)
            return 2
        _, behavior = policy_files.load_policy(build.agent(domain), stored)
        if not behavior["in_band"]:
            print(f"the {domain} policy missed its band ({behavior['level_definition']})", file=sys.stderr)
            return 2
        shipped = policy_files.SHIPPED_POLICIES / stored.name
        shipped.write_bytes(policy_files.actor_only(stored))
        size = shipped.stat().st_size // 1024
        print(f"{shipped} ({size} KiB, normalized {behavior['normalized_score']:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
