"""Kill mobody at random points and check that nothing is lost: every interrupted run resumes to
results identical to an uninterrupted one.

    python scripts/fault_check.py --kills 20 --work /tmp/faults

Scenarios (all on smoke data in a private store under --work, so a user's store is untouched):

- run:        `mobody train` killed with SIGKILL at a random moment (up to twice), then continued
              (`--resume` once config.json exists, else the same command again) until it ends.
- truncate:   as `run`, and the newest checkpoint is then cut to half its size before resuming.
- grid:       a 2-cell `mobody bench run` driver killed with SIGKILL at a random moment; its cells
              must die with it (no orphan `mobody train`), then the same command is rerun.
- two-drivers: two `bench run` on one results directory at once: one refused, one finishes.
- overwrite:  `mobody train` killed at a random moment, then a user's file put in a random
              directory of the run (at any depth: inside a checkpoint too) and its `.lock` made a
              symlink to a user's file: `--overwrite` must be refused in one line with both files
              untouched; with them gone, `--overwrite` must train a run identical to the reference.
- dynamics:   `mobody dynamics train` (smoke, 40 epochs) killed with SIGKILL at a random moment
              after its first epoch checkpoint (`<model>.partial`), then the same command again:
              the model file must hold the parameters and info of an uninterrupted training.

"Identical" means the whole metrics.jsonl (every loss and evaluation) and the final evaluation's
returns equal the uninterrupted reference's (for a dynamics model: every parameter array and
every field of its info but the timings). Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

TASK = "hopper-gravity-2.0"
TRAIN = ["--task", TASK, "--preset", "smoke", "--steps", "300", "--eval-every", "50"]
GRID = ["--algos", "td3bc,iql", "--tasks", TASK, "--seeds", "0", "--preset", "smoke"]
GRID += ["--steps", "300", "--eval-every", "50"]
DYNAMICS = ["dynamics", "train", "--task", TASK, "--preset", "smoke", "--max-epochs", "40"]
TIMINGS = ("train_seconds", "steps_per_second")


def mobody(*args: str) -> list[str]:
    return [sys.executable, "-m", "mobody.cli", *args]


def run(command: list[str], env: dict, log: Path) -> int:
    with open(log, "ab") as out:
        return subprocess.run(command, env=env, stdout=out, stderr=subprocess.STDOUT).returncode


def start(command: list[str], env: dict, log: Path) -> subprocess.Popen:
    out = open(log, "ab")  # noqa: SIM115 - closed with the process
    return subprocess.Popen(command, env=env, stdout=out, stderr=subprocess.STDOUT)


def kill_if_running(process: subprocess.Popen) -> bool:
    """SIGKILL the process if it has not ended yet, then reap it; whether it was killed."""
    alive = process.poll() is None
    if alive:
        process.send_signal(signal.SIGKILL)
    process.wait()
    return alive


def outcome(run_dir: Path) -> tuple | None:
    """(metrics lines, final returns) of a finished run, or None."""
    result = run_dir / "result.json"
    if not result.exists():
        return None
    metrics = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line]
    return metrics, json.loads(result.read_text())["final_returns"]


def truncate_newest_checkpoint(run_dir: Path) -> bool:
    steps = sorted(
        (p for p in (run_dir / "checkpoints").glob("*") if p.name.isdigit()), key=lambda p: int(p.name)
    )
    if not steps:
        return False
    for path in steps[-1].rglob("*"):
        if path.is_file() and path.stat().st_size > 1:
            path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return True


def train_processes(marker: str) -> list[int]:
    """Pids of live `mobody train` processes whose command line mentions `marker`."""
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            state = (proc / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if "mobody.cli train" in cmdline and marker in cmdline and state != "Z":
            found.append(int(proc.name))
    return found


def killed_run(index: int, work: Path, env: dict, rng: random.Random, reference_wall: float, damage: bool):
    run_dir = work / "runs" / f"{'truncate' if damage else 'run'}-{index}"
    log = work / "logs" / f"{run_dir.name}.log"
    fresh = mobody("train", "--algo", "td3bc", *TRAIN, "--out", str(run_dir))
    kills = 0
    for attempt in range(2 + rng.randint(0, 1)):
        command = mobody("train", "--resume", str(run_dir)) if (run_dir / "config.json").exists() else fresh
        process = start(command, env, log)
        if attempt < 2:  # the last attempt runs to the end
            if damage:  # a damaged checkpoint needs one: kill soon after the first one appears
                deadline = time.time() + 120
                while not list((run_dir / "checkpoints").glob("[0-9]*")) and time.time() < deadline:
                    time.sleep(0.05)
                time.sleep(rng.uniform(0.0, 1.0))
            else:
                time.sleep(rng.uniform(0.5, reference_wall))
            kills += kill_if_running(process)
            if damage and kills:
                truncate_newest_checkpoint(run_dir)
        else:
            process.wait()
        if outcome(run_dir) is not None:
            break
    if outcome(run_dir) is None:  # finish whatever is left
        command = mobody("train", "--resume", str(run_dir)) if (run_dir / "config.json").exists() else fresh
        run(command, env, log)
    return kills, outcome(run_dir)


def killed_overwrite(index: int, work: Path, env: dict, rng: random.Random, reference_wall: float):
    """(kills, refused with the user's files untouched, the outcome of the `--overwrite` after)."""
    run_dir = work / "runs" / f"overwrite-{index}"
    log = work / "logs" / f"{run_dir.name}.log"
    fresh = mobody("train", "--algo", "td3bc", *TRAIN, "--out", str(run_dir))
    process = start(fresh, env, log)
    time.sleep(rng.uniform(0.5, reference_wall))
    killed = kill_if_running(process)
    run_dir.mkdir(parents=True, exist_ok=True)
    places = sorted(p for p in run_dir.rglob("*") if p.is_dir() and not p.is_symlink()) + [run_dir]
    mine = rng.choice(places) / "user-notes.txt"
    mine.write_text("a user's file\n")
    victim = work / f"victim-{index}.txt"
    victim.write_text("a user's file a link points to\n")
    (run_dir / ".lock").unlink(missing_ok=True)
    (run_dir / ".lock").symlink_to(victim)
    with open(log, "ab") as out:
        refused = subprocess.run([*fresh, "--overwrite"], env=env, stdout=out, stderr=subprocess.PIPE)
        out.write(refused.stderr)
    lines = [line for line in refused.stderr.decode(errors="replace").splitlines() if line.strip()]
    kept = mine.read_text() == "a user's file\n" and victim.read_text() == "a user's file a link points to\n"
    safe = refused.returncode == 2 and len(lines) == 1 and kept
    print(
        f"overwrite {index}: user's file at {mine.relative_to(run_dir)}, refused cleanly {safe}", flush=True
    )
    mine.unlink()
    (run_dir / ".lock").unlink()
    run([*fresh, "--overwrite"], env, log)
    return int(killed), safe, outcome(run_dir)


def dynamics_outcome(store: Path) -> tuple | None:
    """(info without timings, parameter arrays) of the one finished model in `store`, or None."""
    import flax.serialization
    import jax

    models = list((store / "dynamics").glob("*.msgpack"))
    if len(models) != 1:
        return None
    state = flax.serialization.msgpack_restore(models[0].read_bytes())
    info = {k: v for k, v in json.loads(state["info"]).items() if k not in TIMINGS}
    return info, [leaf.tobytes() for leaf in jax.tree.leaves(state["params"])]


def set_model_aside(store: Path, name: str) -> None:
    """Move the finished model (mobody's own file in the scenario's private store) out of the
    cache, so that the next training of the same model trains again."""
    for model in (store / "dynamics").glob("*.msgpack"):
        model.rename(store / f"{name}-{model.name}")


def killed_dynamics(index: int, work: Path, env: dict, rng: random.Random) -> tuple[int, bool, tuple | None]:
    """(kills, whether the kill left a checkpoint and no model, the finished model)."""
    store = Path(env["MOBODY_DATA"])
    log = work / "logs" / f"dynamics-{index}.log"
    process = start(mobody(*DYNAMICS), env, log)
    deadline = time.time() + 300
    while not list((store / "dynamics").glob("*.partial")) and time.time() < deadline:
        time.sleep(0.02)
    time.sleep(rng.uniform(0.0, 2.0))
    killed = kill_if_running(process)
    cut = bool(list((store / "dynamics").glob("*.partial"))) and dynamics_outcome(store) is None
    run(mobody(*DYNAMICS), env, log)
    result = dynamics_outcome(store)
    set_model_aside(store, f"killed-{index}")
    return int(killed), cut, result


def killed_grid(index: int, work: Path, env: dict, rng: random.Random, reference_wall: float):
    root = work / "grids" / f"grid-{index}"
    log = work / "logs" / f"grid-{index}.log"
    command = mobody("bench", "run", *GRID, "--out", str(root), "--workers", "2")
    driver = start(command, env, log)
    time.sleep(rng.uniform(1.0, reference_wall))
    killed = kill_if_running(driver)
    deadline = time.time() + 15
    while train_processes(str(root)) and time.time() < deadline:
        time.sleep(0.2)
    orphans = len(train_processes(str(root)))
    for pid in train_processes(str(root)):  # do not let an orphan spoil later scenarios
        os.kill(pid, signal.SIGKILL)
    code = run(command, env, log)
    return killed, orphans, code, grid_outcome(root)


def grid_outcome(root: Path) -> dict | None:
    records = sorted((root / "records").glob("*.json")) if (root / "records").exists() else []
    if len(records) != 2:
        return None
    return {p.name: outcome(root / "runs" / p.stem) for p in records}


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--kills",
        type=int,
        default=20,
        help="killed runs (plus a quarter as many each of truncated runs and killed grids)",
    )
    parser.add_argument("--work", default="/tmp/mobody-faults", help="scratch directory (made fresh)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--scenarios",
        default="run,truncate,overwrite,dynamics,grid,two-drivers",
        help="comma-separated subset to run",
    )
    args = parser.parse_args()
    scenarios = set(args.scenarios.split(","))
    work = Path(args.work)
    if work.exists() and any(work.iterdir()):
        sys.exit(f"{work} is not empty; choose another --work")
    (work / "logs").mkdir(parents=True)
    env = dict(os.environ, MOBODY_DATA=str(work / "store"), PYTHONUNBUFFERED="1")
    rng = random.Random(args.seed)
    rows = []

    start_time = time.perf_counter()
    reference_dir = work / "runs" / "reference"
    run(
        mobody("train", "--algo", "td3bc", *TRAIN, "--out", str(reference_dir)),
        env,
        work / "logs" / "ref.log",
    )
    start_time = time.perf_counter()  # the first call also built the smoke data: time a plain run
    run(
        mobody("train", "--algo", "td3bc", *TRAIN, "--out", str(work / "runs" / "timed")),
        env,
        work / "logs" / "ref.log",
    )
    run_wall = time.perf_counter() - start_time
    reference = outcome(reference_dir)
    assert reference is not None, "the reference run failed; see logs/ref.log"
    print(f"reference run: {run_wall:.1f} s", flush=True)

    for name, count, damage in (("run", args.kills, False), ("truncate", max(1, args.kills // 4), True)):
        if name not in scenarios:
            continue
        same = kills = 0
        for i in range(count):
            k, result = killed_run(i, work, env, rng, run_wall, damage)
            kills += k
            same += result == reference
            print(f"{name} {i}: {k} kills, {'identical' if result == reference else 'DIFFERENT'}", flush=True)
        fallbacks = sum(
            log.read_text(errors="replace").count("does not restore")
            for log in (work / "logs").glob(f"{name}-*.log")
        )
        rows.append(
            (name, count, kills, same, f"fell back past a damaged checkpoint {fallbacks}x" if damage else "-")
        )

    if "overwrite" in scenarios:
        count = max(1, args.kills // 4)
        same = kills = safe = 0
        for i in range(count):
            k, refused, result = killed_overwrite(i, work, env, rng, run_wall)
            kills, safe = kills + k, safe + refused
            same += refused and result == reference
        rows.append(
            ("overwrite after a kill, a user's file inside", count, kills, same, f"refused cleanly {safe}x")
        )

    if "dynamics" in scenarios:
        store = Path(env["MOBODY_DATA"])
        run(mobody(*DYNAMICS), env, work / "logs" / "dynamics-ref.log")
        dynamics_reference = dynamics_outcome(store)
        assert dynamics_reference is not None, "the reference training failed; see logs/dynamics-ref.log"
        set_model_aside(store, "reference")
        count = max(1, args.kills // 4)
        same = kills = cuts = 0
        for i in range(count):
            k, cut, result = killed_dynamics(i, work, env, rng)
            kills, cuts = kills + k, cuts + cut
            same += result == dynamics_reference
            print(f"dynamics {i}: {k} kills, {'identical' if result == dynamics_reference else 'DIFFERENT'}")
        notes = f"cut mid-training (checkpoint, no model) {cuts}x"
        rows.append(("dynamics training", count, kills, same, notes))

    if not scenarios & {"grid", "two-drivers"}:
        return _table(rows, run_wall, None)
    grid_reference_root = work / "grids" / "reference"
    start_time = time.perf_counter()
    run(
        mobody("bench", "run", *GRID, "--out", str(grid_reference_root), "--workers", "2"),
        env,
        work / "logs" / "grid-ref.log",
    )
    grid_wall = time.perf_counter() - start_time
    grid_reference = grid_outcome(grid_reference_root)
    assert grid_reference is not None, "the reference grid failed; see logs/grid-ref.log"
    same = kills = orphans = 0
    grids = max(1, args.kills // 4) if "grid" in scenarios else 0
    for i in range(grids):
        killed, orphan_count, code, result = killed_grid(i, work, env, rng, grid_wall)
        kills += killed
        orphans += orphan_count
        same += code == 0 and result == grid_reference
        print(
            f"grid {i}: killed {killed}, orphans {orphan_count}, rerun rc {code},"
            f" {'identical' if result == grid_reference else 'DIFFERENT'}",
            flush=True,
        )
    if grids:
        rows.append(("grid (2 cells)", grids, kills, same, f"orphan cells after the kill: {orphans}"))
    if "two-drivers" in scenarios:
        rows.append(two_drivers(work, env, grid_reference))
    return _table(rows, run_wall, grid_wall)


def two_drivers(work: Path, env: dict, grid_reference: dict) -> tuple:
    root = work / "grids" / "two-drivers"
    command = mobody("bench", "run", *GRID, "--out", str(root), "--workers", "2")
    first = start(command, env, work / "logs" / "two-1.log")
    time.sleep(3.0)
    second = run(command, env, work / "logs" / "two-2.log")
    first.wait()
    refused = second == 2 and "in use by another mobody process" in (work / "logs" / "two-2.log").read_text()
    identical = first.returncode == 0 and grid_outcome(root) == grid_reference
    return ("two drivers, one directory", 1, 0, int(identical), f"second refused: {refused}")


def _table(rows: list, run_wall: float, grid_wall: float | None) -> int:
    print("\n| scenario | runs | SIGKILLs | ended identical to the reference | notes |")
    print("|---|---|---|---|---|")
    for name, count, kills, same, notes in rows:
        print(f"| {name} | {count} | {kills} | {same}/{count} | {notes} |")
    total_kills = sum(row[2] for row in rows)
    grid_text = "" if grid_wall is None else f", reference grid {grid_wall:.1f} s"
    print(f"\n{total_kills} kills in all; reference run {run_wall:.1f} s{grid_text}")
    return 0 if all(row[3] == row[1] for row in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
