"""A real two-node Ray cluster on this machine (a head and a worker node on 127.0.0.1, one CPU
each): a grid survives its worker node killed mid-grid, and the cluster check refuses a node that
cannot see the data store. Needs `pip install ".[ray]"`; stops every Ray process on the machine
when it ends (`ray stop --force`).

    python scripts/ray_cluster_check.py --work /tmp/ray-cluster
    python scripts/ray_cluster_check.py --work /tmp/ray-throughput --throughput 8

Scenarios (smoke data and a private store under --work):

- reference:  the grid (TD3-BC, 4 seeds, 2,000 steps) on the local backend, uninterrupted.
- lost-node:  the same grid in a fresh results directory on the two-node cluster; once a cell
              running on the worker node has a checkpoint, every process of that node (its raylet,
              workers and their `mobody train`) is killed with SIGKILL. The grid must finish, the
              lost cell run again on the head from its checkpoint, and every record equal the
              reference's (the whole metrics.jsonl and the final evaluation's returns).
- blind-node: a worker node started in its own mount namespace with an empty tmpfs over the
              store; `bench run --backend ray` must refuse with one line naming the node, before
              any cell starts (no record, no run directory).
- throughput (`--throughput N`): N smoke cells with 1, 2 and 4 local workers and on the two-node
              cluster; cells per minute, as a Markdown table.

Prints a Markdown table; exit 0 when every scenario holds.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil

TASK = "hopper-gravity-2.0"
PORT, WORKER_MANAGER_PORT = 6391, 6392
GRID = ["--algos", "td3bc", "--tasks", TASK, "--seeds", "0,1,2,3", "--preset", "smoke"]
GRID += ["--steps", "2000", "--eval-every", "250", "--no-report"]
RAY = str(Path(sys.executable).parent / "ray")


def mobody(*args: str) -> list[str]:
    return [sys.executable, "-m", "mobody.cli", *args]


def run(command: list[str], env: dict, log: Path) -> int:
    with open(log, "ab") as out:
        return subprocess.run(command, env=env, stdout=out, stderr=subprocess.STDOUT).returncode


def records(root: Path) -> dict:
    """Per cell: (metrics lines, final returns) of its run, from the grid's records."""
    out = {}
    for path in sorted((root / "records").glob("*.json")) if (root / "records").exists() else []:
        run_dir = root / "runs" / path.stem
        metrics = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x]
        out[path.stem] = (metrics, json.loads((run_dir / "result.json").read_text())["final_returns"])
    return out


def start_head(env: dict, log: Path) -> None:
    command = [RAY, "start", "--head", f"--port={PORT}", "--num-cpus=1", "--include-dashboard=false"]
    if run(command + ["--disable-usage-stats"], env, log) != 0:
        sys.exit(f"ray start --head failed: see {log}")


def start_worker(env: dict, log: Path, blind_store: Path | None = None) -> subprocess.Popen:
    """A worker node in the foreground (`--block`), its own session; with `blind_store`, in a mount
    namespace where that directory is an empty tmpfs."""
    command = [RAY, "start", f"--address=127.0.0.1:{PORT}", "--num-cpus=1", "--block"]
    command += [f"--node-manager-port={WORKER_MANAGER_PORT}", "--disable-usage-stats"]
    if blind_store is not None:
        inner = f"mount -t tmpfs tmpfs {blind_store} && exec {' '.join(command)}"
        command = ["unshare", "--mount", "--propagation", "private", "sh", "-c", inner]
    out = open(log, "ab")  # noqa: SIM115 - closed with the process
    return subprocess.Popen(command, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)


def wait_for_nodes(count: int, env: dict, timeout: float = 120.0) -> None:
    probe = f"import ray; ray.init(address='127.0.0.1:{PORT}', log_to_driver=False); "
    probe += "print(sum(1 for n in ray.nodes() if n['Alive']))"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        answer = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True)
        if answer.stdout.strip().splitlines()[-1:] == [str(count)]:
            return
        time.sleep(2)
    sys.exit(f"the cluster did not reach {count} nodes in {timeout:.0f} s")


def tree(process: subprocess.Popen) -> list[psutil.Process]:
    try:
        root = psutil.Process(process.pid)
        return [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def kill_node(process: subprocess.Popen) -> int:
    """SIGKILL every process of the worker node; how many there were."""
    victims = tree(process)
    for victim in victims:
        with contextlib.suppress(psutil.NoSuchProcess):
            victim.send_signal(signal.SIGKILL)
    process.wait()
    return len(victims)


def cell_on_node(process: subprocess.Popen) -> Path | None:
    """The run directory of a `mobody train` running on the node, once it has a checkpoint."""
    for child in tree(process)[1:]:
        try:
            line = child.cmdline()
        except psutil.Error:
            continue
        if "train" in line and "--resume" in line:
            run_dir = Path(line[line.index("--resume") + 1])
            steps = [p for p in (run_dir / "checkpoints").glob("*") if p.name.isdigit()]
            if steps:
                return run_dir
    return None


def stop_ray(env: dict, log: Path) -> None:
    run([RAY, "stop", "--force"], env, log)


def lost_node(work: Path, env: dict, logs: Path, reference: dict) -> tuple[bool, str]:
    out = work / "lost-node"
    start_head(env, logs / "head.log")
    worker = start_worker(env, logs / "worker.log")
    try:
        wait_for_nodes(2, env)
        command = mobody("bench", "run", *GRID, "--out", str(out), "--backend", "ray")
        command += ["--address", f"127.0.0.1:{PORT}"]
        log = open(logs / "lost-node.log", "ab")  # noqa: SIM115 - closed with the driver
        driver = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT)
        killed, victim = 0, None
        while driver.poll() is None and victim is None:
            victim = cell_on_node(worker)
            time.sleep(0.5)
        if victim is not None:
            killed = kill_node(worker)
        code = driver.wait()
    finally:
        if worker.poll() is None:
            kill_node(worker)
        stop_ray(env, logs / "head.log")
    got = records(out)
    same = code == 0 and got == reference and len(got) == 4
    during = victim.name if victim else "no cell"
    return same, f"killed {killed} processes of the worker node during {during}; rc {code}"


def blind_node(work: Path, env: dict, logs: Path) -> tuple[bool, str]:
    out = work / "blind-node"
    start_head(env, logs / "head.log")
    worker = start_worker(env, logs / "blind-worker.log", blind_store=Path(env["MOBODY_DATA"]))
    try:
        wait_for_nodes(2, env)
        command = mobody("bench", "run", *GRID, "--out", str(out), "--backend", "ray")
        answer = subprocess.run(
            command + ["--address", f"127.0.0.1:{PORT}"], env=env, capture_output=True, text=True
        )
    finally:
        kill_node(worker)
        stop_ray(env, logs / "head.log")
    lines = [line for line in answer.stderr.splitlines() if "error" in line]
    refused = answer.returncode == 2 and len(lines) == 1 and "cannot see the data store" in lines[0]
    nothing = not (out / "records").exists() or not any((out / "records").iterdir())
    return refused and nothing and "Traceback" not in answer.stderr, (lines or [answer.stderr[-200:]])[0]


TIMED = ("compile_seconds", "train_seconds", "eval_seconds", "final_eval_seconds")
"""The parts of a cell's time its own process measures; the rest of its wall time is overhead
(starting Python and JAX, loading the data, the driver's bookkeeping)."""


def cell_times(root: Path) -> tuple[float, float]:
    """(mean wall seconds per cell, mean of the timed parts) over a grid's records."""
    walls, timed = [], []
    for path in (root / "records").glob("*.json"):
        timings = json.loads(path.read_text())["timings"]
        walls.append(timings["cell_wall_seconds"])
        timed.append(sum(timings.get(k, 0.0) for k in TIMED))
    return sum(walls) / len(walls), sum(timed) / len(timed)


def throughput(work: Path, env: dict, logs: Path, cells: int, steps: int) -> list[tuple]:
    """(where, cells per minute, mean cell wall seconds, its timed part) for each backend."""
    grid = ["--algos", "td3bc", "--tasks", TASK, "--seeds", ",".join(map(str, range(cells)))]
    grid += ["--preset", "smoke", "--steps", str(steps), "--eval-every", str(steps), "--no-report"]
    rows = []

    def measure(where: str, out: Path, extra: list[str]) -> None:
        start = time.perf_counter()
        run(mobody("bench", "run", *grid, "--out", str(out), *extra), env, logs / "throughput.log")
        rate = cells / (time.perf_counter() - start) * 60
        rows.append((where, rate, *cell_times(out)))

    for workers in (1, 2, 4):
        measure(f"local, {workers} worker(s)", work / f"t-local-{workers}", ["--workers", str(workers)])
    start_head(env, logs / "head.log")
    worker = start_worker(env, logs / "worker.log")
    try:
        wait_for_nodes(2, env)
        ray_args = ["--backend", "ray", "--address", f"127.0.0.1:{PORT}"]
        measure("Ray, two nodes of 1 CPU", work / "t-ray", ray_args)
    finally:
        kill_node(worker)
        stop_ray(env, logs / "head.log")
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--work", default="/tmp/mobody-ray-cluster", help="scratch directory (made fresh)")
    parser.add_argument(
        "--throughput", type=int, default=0, help="measure cells per minute on N smoke cells instead"
    )
    parser.add_argument("--steps", type=int, default=2_000, help="training steps of each throughput cell")
    args = parser.parse_args()
    if shutil.which(RAY) is None:
        sys.exit('ray is not installed: pip install ".[ray]"')
    work = Path(args.work)
    if work.exists() and any(work.iterdir()):
        sys.exit(f"{work} is not empty; choose another --work")
    logs = work / "logs"
    logs.mkdir(parents=True)
    env = dict(os.environ, MOBODY_DATA=str(work / "store"), RAY_DEDUP_LOGS="0")
    (work / "store").mkdir()
    if run(mobody("data", "make", TASK, "--preset", "smoke"), env, logs / "data.log") != 0:
        sys.exit(f"smoke data failed: see {logs / 'data.log'}")
    if args.throughput:
        print(
            "| where | cells per minute | wall per cell (s) | of it timed in the cell (s) | overhead share |"
        )
        print("|---|---|---|---|---|")
        for where, rate, wall, timed in throughput(work, env, logs, args.throughput, args.steps):
            print(f"| {where} | {rate:.1f} | {wall:.1f} | {timed:.1f} | {1 - timed / wall:.0%} |")
        return 0
    if run(mobody("bench", "run", *GRID, "--out", str(work / "reference")), env, logs / "reference.log") != 0:
        sys.exit(f"the reference grid failed: see {logs / 'reference.log'}")
    reference = records(work / "reference")
    results = [
        ("lost-node", *lost_node(work, env, logs, reference)),
        ("blind-node", *blind_node(work, env, logs)),
    ]
    print("| scenario | holds | what happened |\n|---|---|---|")
    for name, holds, what in results:
        print(f"| {name} | {'yes' if holds else 'NO'} | {what} |")
    return 0 if all(holds for _, holds, _ in results) else 1


if __name__ == "__main__":
    sys.exit(main())
