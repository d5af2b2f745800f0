"""Copy a task's medium-level behaviour policies from the store into mobody's shipped ones.

    python scripts/ship_policies.py halfcheetah-gravity-5.0 [--train] [--seed 0]

`--preset medium --target-eval-every 1000` (or `--source-continue-steps N`) ships the policy a
`data make` with those options built (its name has their hash; with a continuation, the policy
it continued when that one was already in its band). With --train it first builds the task's
`demo` datasets with `mobody data make --preset demo --force` semantics (SAC trained anew, about
an hour per task on 2 cores); without it the policies must already be in the store (`mobody data
make TASK --preset demo`). The copies are actor-only (what collects data) and land in
`src/mobody/data/policies/`, named like their store files, so the next build of that task on any
machine collects instead of training. Refuses a policy that missed its band: a shipped policy
has to be at the level it claims. `--outside-band REASON` ships one anyway where data was
already built from it (the CPU campaign's hopper target): its metadata keeps `in_band: false`
and its level, so `data list` says MISSED for every rebuild, and records REASON as
`shipped_outside_band`.
"""

from __future__ import annotations

import argparse
import sys

from mobody.cli.data import DataMake
from mobody.data import make, policy_files, store
from mobody.envs import get_task
from mobody.errors import MobodyError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("task")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--train", action="store_true", help="train the policies anew first")
    parser.add_argument(
        "--domain", choices=("source", "target", "both"), default="both",
        help="ship only this domain's policy (a robot's source policy while a target one missed its band)",
    )  # fmt: skip
    parser.add_argument(
        "--preset", default="demo",
        help="the preset whose policies to ship (demo and medium share theirs); with --*-eval-every, medium",
    )  # fmt: skip
    for domain in ("source", "target"):
        parser.add_argument(
            f"--{domain}-eval-every", type=int, default=None,
            help=f"the {domain} policy was built with `data make --{domain}-eval-every N` (its own name)",
        )  # fmt: skip
        parser.add_argument(
            f"--{domain}-continue-steps", type=int, default=None,
            help=f"the {domain} policy was built with `data make --{domain}-continue-steps N` (its own name)",
        )  # fmt: skip
    parser.add_argument(
        "--outside-band", metavar="REASON", default=None,
        help="ship a policy that missed its band, recording why (its metadata still says MISSED)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.outside_band is not None and not args.outside_band.strip():
        parser.error("--outside-band needs a reason (it is recorded in the shipped policy)")
    task = get_task(args.task).name
    try:
        built_with = {
            f"{domain}_{option}": getattr(args, f"{domain}_{option}")
            for domain in ("source", "target")
            for option in ("eval_every", "continue_steps")
        }
        config = DataMake(task, preset=args.preset, **built_with).make_config()
    except MobodyError as error:
        parser.error(str(error))
    if args.train:
        make.make_datasets(task, args.preset, args.seed, config=config, force=True)
    build = make._Build(task, args.preset, args.seed, config, False, None)
    policy_files.SHIPPED_POLICIES.mkdir(exist_ok=True)
    for domain in ("source", "target") if args.domain == "both" else (args.domain,):
        stored = build._policy_path(domain)
        continued = build._training(domain).continue_steps
        if continued and not stored.exists():  # the policy was in its band before any continuation
            stored = build._policy_path(domain, build._with_continuation(domain, 0))
        if not stored.exists():
            print(f"no {domain} policy in the store ({stored}); run with --train", file=sys.stderr)
            return 2
        _, behavior = policy_files.load_policy(build.agent(domain), stored)
        missed = not behavior["in_band"]
        if missed and args.outside_band is None:
            print(f"the {domain} policy missed its band ({behavior['level_definition']})", file=sys.stderr)
            return 2
        extra = {"shipped_outside_band": args.outside_band.strip()} if missed else {}
        shipped = policy_files.SHIPPED_POLICIES / stored.name
        with store.atomic_path(shipped) as tmp:
            tmp.write_bytes(policy_files.actor_only(stored, extra))
        size = shipped.stat().st_size // 1024
        level = f"normalized {behavior['normalized_score']:.1f}" + (", outside its band" if missed else "")
        print(f"{shipped} ({size} KiB, {level})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
