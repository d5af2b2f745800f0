# ruff: noqa: E501 - the case table reads best one case a line
"""Feed mobody bad inputs on every subcommand and check each is refused cleanly.

    python scripts/bad_inputs.py --work /tmp/bad-inputs            # every case
    python scripts/bad_inputs.py --work /tmp/bad-inputs --sample 8 # a spread of 8 cases

Each case runs `python -m mobody.cli ...` as a subprocess, in a fresh working directory, on a
private store under --work (smoke data of one task, made once) and read-only fixtures (a finished
run, damaged copies of it, a user's directory, bad HDF5 files). A case passes when:

- its exit code is 2 (or the case's documented one),
- stderr holds exactly one line (`mobody: error: ...`), and nothing prints a traceback,
- nothing changed in the store, the fixtures or its working directory (every path's type, size
  and modification time, before and after).

Prints each failing case and a summary line: cases, tracebacks, multi-line refusals, silent
acceptances (exit 0), other exit codes, cases that wrote something. Exit code 1 if any failed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

TASK = "hopper-gravity-2.0"
SMOKE = ["--task", TASK, "--preset", "smoke"]
TRAIN = ["train", "--algo", "td3bc", *SMOKE]
GRID = ["bench", "run", "--algos", "td3bc", "--tasks", TASK, "--seeds", "0", "--preset", "smoke"]


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    argv: tuple[str, ...]
    env: tuple[tuple[str, str], ...] = ()
    expect: int = 2


def case(name: str, *argv: str, expect: int = 2, **env: str) -> Case:
    return Case(name, tuple(argv), tuple(env.items()), expect)


LEAVES = [
    ["envs", "list"], ["envs", "show", TASK], ["envs", "check", TASK],
    ["data", "make", TASK], ["data", "import", "{fx}/odrl.hdf5", "--task", TASK, "--domain", "target"],
    ["data", "export", "smoke-s0", "--task", TASK, "--domain", "target", "--minari", "x/y-v0"],
    ["data", "list"], ["data", "inspect", "{fx}/odrl.hdf5"], ["data", "validate", "{fx}/odrl.hdf5", "--task", TASK],
    ["dynamics", "train", *SMOKE], ["dynamics", "eval", "{fx}/afile"], [*TRAIN], [*GRID, "--out", "{cwd}/g"],
    ["bench", "report", "{cwd}/none"], ["bench", "speed"], ["bench", "dynamics"], ["bench", "cost"],
    ["bench", "collect"], ["demo"], ["version"],
]  # fmt: skip
"""One command line per subcommand (each case adds its bad input to one)."""

INT_OPTIONS = {
    "envs check": "--steps", "data make": "--seed", "data import": "--max-episode-steps",
    "data inspect": "--max-episode-steps", "data validate": "--max-episode-steps", "dynamics train": "--seed",
    "dynamics eval": "--horizon", "train": "--steps", "bench run": "--steps", "bench report": "--reps",
    "bench speed": "--steps", "bench dynamics": "--steps", "bench cost": "--steps",
    "bench collect": "--transitions", "demo": "--steps",
}  # fmt: skip
"""An integer option of each subcommand."""

CHOICE_OPTIONS = {
    "train": "--algo", "bench run": "--preset", "dynamics train": "--variant", "bench report": "--metric",
    "bench dynamics": "--model", "bench cost": "--algo", "demo": "--data-preset", "dynamics eval": "--preset",
}  # fmt: skip
"""An option of fixed choices of each subcommand that has one."""


def cases() -> list[Case]:
    found = []
    for argv in LEAVES:  # the parser's own refusals, on every subcommand
        key = " ".join(a for a in argv[:2] if not a.startswith(("-", "{")) and a != TASK and a != "smoke-s0")
        found.append(case(f"{key}: unknown option", *argv, "--no-such-option", "1"))
        if key in ("envs list", "data list", "train", "bench run", "demo", "version"):
            found.append(case(f"{key}: stray positional", *argv, "stray-word-x"))
        if key in INT_OPTIONS:
            values = ("abc", "nan", "99999999999999999999999") if key == "train" else ("abc", "1e99999")
            for value in values:
                found.append(case(f"{key}: {INT_OPTIONS[key]} {value}", *argv, INT_OPTIONS[key], value))
        if key in CHOICE_OPTIONS:
            found.append(case(f"{key}: unknown choice", *argv, CHOICE_OPTIONS[key], "bogus-choice"))
    found += [
        case("no arguments"),
        case("unknown subcommand", "bogus"),
        case("unknown sub-subcommand", "data", "bogus"),
        case("bench without its subcommand", "bench"),
        case("envs show: unknown task", "envs", "show", "hopper-gravity-9.9"),
        case("envs list: unknown robot", "envs", "list", "--robot", "octopus"),
        case("envs check: --steps 0", "envs", "check", TASK, "--steps", "0"),
    ]
    # train: every kind of value, each refused before anything is written
    for option, values in {
        "--steps": ("0", "-5", "2000000000", "3000000000"),
        "--eval-every": ("0", "-1", "1000000001"),
        "--seed": ("-1", "1000000001", "4294967296"),
        "--eval-episodes": ("0", "100000"),
        "--final-eval-episodes": ("0", "1000000"),
        "--target-rows": ("0", "1", "5", "1000000000"),
        "--keep-checkpoints": ("0",),
        "--fqe-steps": ("-1",),
        "--td3bc.actor-lr": ("0", "-0.1", "1e300", "-1e300", "1e-300", "inf", "nan"),
        "--td3bc.critic-lr": ("1e39", "0"),
        "--td3bc.discount": ("1.5", "0", "-1"),
        "--td3bc.tau": ("2",),
        "--td3bc.bc-weight": ("-1", "1e40"),
        "--td3bc.source-batch": ("0", "-1", "100000000", "2147483648"),
        "--td3bc.target-batch": ("0", "60000000"),
        "--td3bc.hidden-dims": ("0", "-3", "1000000", "32 0"),
        "--td3bc.policy-noise": ("-0.1", "1e39"),
    }.items():
        found += [
            case(f"train: {option} {value}", *TRAIN, option, value, "--out", "{cwd}/r") for value in values
        ]
    found += [
        case("train: another algorithm's option", *TRAIN, "--iql.actor-lr", "0.1", "--out", "{cwd}/r"),
        case("train: another algorithm's nested option", *TRAIN, "--mobody.dynamics.max-epochs", "3"),
        case("train: an option of the algorithm not chosen (iql)", "train", "--algo", "iql", *SMOKE, "--cql.alpha", "2"),
        case("train: unknown dynamics variant", "train", "--algo", "mobody", *SMOKE, "--mobody.dynamics-variant", "bogus"),
        case("train: unknown task", "train", "--algo", "td3bc", "--task", "hopper-gravity-9.9"),
        case("train: no task", "train", "--algo", "td3bc"),
        case("train: unknown preset", *TRAIN, "--preset", "huge"),
        case("train: unknown logger", *TRAIN, "--logger", "paper"),
        case("train: missing logger package", *TRAIN, "--logger", "wandb", "--out", "{cwd}/r"),
        case("train: bad data name", *TRAIN, "--data", "../etc"),
        case("train: unknown data name", *TRAIN, "--data", "nope-s0", "--out", "{cwd}/r"),
        case("train: --out is a file", *TRAIN, "--out", "{fx}/afile"),
        case("train: --out a user's directory", *TRAIN, "--out", "{fx}/user"),
        case("train: --overwrite a user's directory", *TRAIN, "--out", "{fx}/user", "--overwrite"),
        case("train: --overwrite a run with a user's file in a checkpoint", *TRAIN, "--out", "{fx}/run-user-ckpt", "--overwrite"),
        case("train: --overwrite a run with a user's file in wandb/", *TRAIN, "--out", "{fx}/run-user-wandb", "--overwrite"),
        case("train: --overwrite a run with a symlink in it", *TRAIN, "--out", "{fx}/run-link", "--overwrite"),
        case("train: a previous run without --overwrite", *TRAIN, "--out", "{fx}/run"),
        case("train: --seeds empty item", *TRAIN, "--seeds", "0,,1"),
        case("train: --seeds trailing comma", *TRAIN, "--seeds", "0,1,"),
        case("train: --seeds not numbers", *TRAIN, "--seeds", "a,b"),
        case("train: --seeds negative", *TRAIN, "--seeds", "-1,2"),
        case("train: --seeds twice", *TRAIN, "--seeds", "1,1"),
        case("train: --seeds with --seed", *TRAIN, "--seeds", "0,1", "--seed", "3"),
        case("train: --resume nothing there", "train", "--resume", "{cwd}/none"),
        case("train: --resume a user's directory", "train", "--resume", "{fx}/user"),
        case("train: --resume a file", "train", "--resume", "{fx}/afile"),
        case("train: --resume with --steps", "train", "--resume", "{fx}/run", "--steps", "5"),
        case("train: --resume with another algorithm's option", "train", "--resume", "{fx}/run", "--iql.actor-lr", "1"),
        case("train: --resume a damaged metrics line", "train", "--resume", "{fx}/run-damaged-metrics"),
        case("train: --resume a damaged config.json", "train", "--resume", "{fx}/run-damaged-config"),
        case("train: --resume a config.json of nonsense values", "train", "--resume", "{fx}/run-bad-values"),
        case("train: --resume a run whose lock is a symlink", "train", "--resume", "{fx}/run-link-lock"),
        case("train: --resume a run whose lock is a hard link", "train", "--resume", "{fx}/run-hard-lock"),
        case("train: --resume a run whose metrics.jsonl is a symlink", "train", "--resume", "{fx}/run-link-metrics"),
        case("train: --resume a run whose checkpoints/ is a file", "train", "--resume", "{fx}/run-file-checkpoints"),
        case("train: MOBODY_DATA a regular file", *TRAIN, "--out", "{cwd}/r", MOBODY_DATA="{fx}/afile"),
        case("train: MOBODY_DATA empty", *TRAIN, "--out", "{cwd}/r", MOBODY_DATA=""),
        case("data list: MOBODY_DATA a regular file", "data", "list", MOBODY_DATA="{fx}/afile"),
        case("data list: MOBODY_DATA a dangling link", "data", "list", MOBODY_DATA="{fx}/dangling"),
        case("data make: MOBODY_DATA a regular file", "data", "make", TASK, "--preset", "smoke", MOBODY_DATA="{fx}/afile"),
    ]  # fmt: skip
    # data: sizes, names, files
    for option, value in [("--source-size", "0"), ("--source-size", "-1"), ("--target-size", "0"),
                          ("--source-size", "5000000000"), ("--seed", "-1"), ("--seed", "2000000000"),
                          ("--source-steps", "0"), ("--source-continue-steps", "0"), ("--preset", "huge")]:  # fmt: skip
        found.append(case(f"data make: {option} {value}", "data", "make", TASK, option, value))
    imp = ["data", "import", "--task", TASK, "--domain", "target", "--name", "x1"]
    found += [
        case("data make: unknown task", "data", "make", "hopper-gravity-9.9", "--preset", "smoke"),
        case("data import: no such file", *imp, "{cwd}/none.hdf5"),
        case("data import: a text file", *imp, "{fx}/text.txt"),
        case("data import: a directory", *imp, "{fx}/user"),
        case("data import: one row", *imp, "{fx}/one-row.hdf5"),
        case("data import: observations of 1e30", *imp, "{fx}/huge.hdf5"),
        case("data import: a NaN reward", *imp, "{fx}/nan.hdf5"),
        case("data import: rewards of -1e20", *imp, "{fx}/huge-reward.hdf5"),
        case("data import: other dims", *imp, "{fx}/dims.hdf5"),
        case("data import: actions out of bounds", *imp, "{fx}/actions.hdf5"),
        case("data import: unknown domain", "data", "import", "{fx}/odrl.hdf5", "--task", TASK, "--domain", "middle"),
        case("data import: a path as the name", *imp[:-1], "../../x", "{fx}/odrl.hdf5"),
        case("data import: a made name", *imp[:-1], "smoke-s0", "{fx}/odrl.hdf5"),
        case("data import: unknown layout", *imp, "{fx}/odrl.hdf5", "--layout", "csv"),
        case("data import: --max-episode-steps 0", *imp, "{fx}/odrl.hdf5", "--max-episode-steps", "0"),
        case("data import: unknown task", "data", "import", "{fx}/odrl.hdf5", "--task", "x-y-1", "--domain", "target"),
        case("data import: neither file nor minari", "data", "import", "--task", TASK, "--domain", "target"),
        case("data validate: observations of 1e30", "data", "validate", "{fx}/huge.hdf5", "--task", TASK),
        case("data validate: a NaN reward", "data", "validate", "{fx}/nan.hdf5", "--task", TASK),
        case("data validate: other dims", "data", "validate", "{fx}/dims.hdf5", "--task", TASK),
        case("data validate: a text file", "data", "validate", "{fx}/text.txt", "--task", TASK),
        case("data inspect: no such file", "data", "inspect", "{cwd}/none.hdf5"),
        case("data inspect: a text file", "data", "inspect", "{fx}/text.txt"),
        case("data inspect: a directory", "data", "inspect", "{fx}/user"),
        case("data export: unknown dataset", "data", "export", "nope-s9", "--task", TASK, "--domain", "target", "--minari", "a/b-v0"),
        case("data export: bad minari id", "data", "export", "smoke-s0", "--task", TASK, "--domain", "target", "--minari", "a.b"),
        case("data export: unknown domain", "data", "export", "smoke-s0", "--task", TASK, "--domain", "both", "--minari", "a/b-v0"),
    ]  # fmt: skip
    # dynamics
    for option, value in [("--max-epochs", "0"), ("--max-epochs", "-2"), ("--seed", "-1"),
                          ("--max-source-rows", "0"), ("--data", "../x")]:  # fmt: skip
        found.append(case(f"dynamics train: {option} {value}", "dynamics", "train", *SMOKE, option, value))
    found += [
        case("dynamics train: unknown task", "dynamics", "train", "--task", "nope", "--preset", "smoke"),
        case("dynamics eval: no such model", "dynamics", "eval", "{cwd}/none.msgpack", "--task", TASK),
        case("dynamics eval: a text file as a model", "dynamics", "eval", "{fx}/text.txt", "--task", TASK),
        case(
            "dynamics eval: --horizon 0",
            "dynamics",
            "eval",
            "{fx}/text.txt",
            "--task",
            TASK,
            "--horizon",
            "0",
        ),
    ]
    # bench run and the grid
    g = [*GRID, "--out", "{cwd}/g"]
    found += [
        case("bench run: unknown algorithm", *GRID[:3], "bogus", *GRID[4:], "--out", "{cwd}/g"),
        case("bench run: empty algorithm item", *GRID[:3], "td3bc,,iql", *GRID[4:], "--out", "{cwd}/g"),
        case("bench run: trailing comma in tasks", *GRID[:5], f"{TASK},", *GRID[6:], "--out", "{cwd}/g"),
        case("bench run: unknown task", *GRID[:5], "nope-1", *GRID[6:], "--out", "{cwd}/g"),
        case("bench run: empty seeds", *GRID[:7], "", *GRID[8:], "--out", "{cwd}/g"),
        case("bench run: empty seed item", *GRID[:7], "0,,1", *GRID[8:], "--out", "{cwd}/g"),
        case("bench run: empty sweep item", *g, "--sweep", "td3bc.bc-weight=1,,2"),
        case("bench run: trailing sweep comma", *g, "--sweep", "td3bc.bc-weight=1,2,"),
        case("bench run: sweep without values", *g, "--sweep", "td3bc.bc-weight="),
        case("bench run: sweep of another algorithm", *g, "--sweep", "iql.expectile=0.7,0.9"),
        case("bench run: sweep without an option", *g, "--sweep", "td3bc=1,2"),
        case("bench run: sweep of a nonsense value", *g, "--sweep", "td3bc.bc-weight=-1,2"),
        case("bench run: --set of another algorithm", *g, "--set", "iql.actor-lr=0.1"),
        case("bench run: --set unknown option", *g, "--set", "td3bc.no-such=1"),
        case("bench run: --set nonsense value", *g, "--set", "td3bc.actor-lr=1e300"),
        case("bench run: --set empty value", *g, "--set", "td3bc.actor-lr="),
        case("bench run: --set twice", *g, "--set", "td3bc.actor-lr=0.1", "--set", "td3bc.actor-lr=0.2"),
        case("bench run: --set a batch too big", *g, "--set", "td3bc.source-batch=100000000"),
        case("bench run: --workers 0", *g, "--workers", "0"),
        case("bench run: --workers -3", *g, "--workers", "-3"),
        case("bench run: --out a user's directory", *GRID, "--out", "{fx}/user"),
        case("bench run: --out a file", *GRID, "--out", "{fx}/afile"),
        case("bench run: --out a run directory", *GRID, "--out", "{fx}/run"),
        case("bench run: --cpus-per-cell 0", *g, "--backend", "ray", "--cpus-per-cell", "0"),
        case("bench run: --algos given twice", *g, "--algos", "iql"),
        case("train: --steps given twice", *TRAIN, "--steps", "5", "--steps", "6", "--out", "{cwd}/r"),
        case("train: a flag and its --no- form", *TRAIN, "--source-eval", "--no-source-eval", "--out", "{cwd}/r"),
        case("bench run: unknown grid", *g, "--grid", "paper-nope"),
        case("bench run: --target-rows 1", *g, "--target-rows", "1"),
        case("bench run: --steps 0", *g, "--steps", "0"),
        case("bench run: --eval-episodes 0", *g, "--eval-episodes", "0"),
        case("bench report: no such directory", "bench", "report", "{cwd}/none"),
        case("bench report: a user's directory", "bench", "report", "{fx}/user"),
        case("bench report: a file", "bench", "report", "{fx}/afile"),
        case("bench report: --reps 0", "bench", "report", "{fx}/user", "--reps", "0"),
        case("bench speed: unknown algorithm", "bench", "speed", "--algo", "bogus"),
        case("bench speed: empty algorithm item", "bench", "speed", "--algo", "td3bc,,iql"),
        case("bench speed: --steps 0", "bench", "speed", "--algo", "td3bc", "--steps", "0"),
        case("bench speed: unknown task", "bench", "speed", "--algo", "td3bc", "--task", "nope"),
        case("bench speed: --all with --algo", "bench", "speed", "--all", "--algo", "td3bc"),
        case("bench speed: missing torch script", "bench", "speed", "--algo", "td3bc", "--torch-script", "{cwd}/none.py"),
        case("bench dynamics: --steps 0", "bench", "dynamics", "--steps", "0"),
        case("bench dynamics: unknown task", "bench", "dynamics", "--task", "nope"),
        case("bench cost: --source-rows 0", "bench", "cost", "--source-rows", "0"),
        case("bench cost: --steps 0", "bench", "cost", "--steps", "0"),
        case("bench cost: unknown task", "bench", "cost", "--task", "nope"),
        case("bench collect: --num-envs 0", "bench", "collect", "--num-envs", "0"),
        case("bench collect: --transitions 0", "bench", "collect", "--transitions", "0"),
        case("bench collect: unknown task", "bench", "collect", "--task", "nope"),
        case("demo: --workers 0", "demo", "--out", "{cwd}/d", "--workers", "0"),
        case("demo: --workers -1", "demo", "--out", "{cwd}/d", "--workers", "-1"),
        case("demo: --steps 10", "demo", "--out", "{cwd}/d", "--steps", "10"),
        case("demo: unknown task", "demo", "--out", "{cwd}/d", "--task", "nope"),
        case("demo: unknown baseline", "demo", "--out", "{cwd}/d", "--baselines", "bogus"),
        case("demo: --out a user's directory", "demo", "--out", "{fx}/user"),
        case("demo: --dynamics-epochs 0", "demo", "--out", "{cwd}/d", "--dynamics-epochs", "0"),
    ]  # fmt: skip
    return found


# --- fixtures ---------------------------------------------------------------------------------


def _hdf5(path: Path, n: int = 30, obs_dim: int = 11, act: float = 1.0, obs=None, reward=None) -> None:
    import h5py
    import numpy as np

    rng = np.random.default_rng(0)
    timeouts = np.zeros(n, bool)
    timeouts[-1] = True
    with h5py.File(path, "w") as f:
        f["observations"] = rng.normal(size=(n, obs_dim)).astype(np.float32) if obs is None else obs
        f["actions"] = rng.uniform(-act, act, (n, 3)).astype(np.float32)
        f["rewards"] = np.ones(n, np.float32) if reward is None else reward
        f["terminals"], f["timeouts"] = np.zeros(n, bool), timeouts


def prepare(work: Path, env: dict, light: bool = False) -> Path:
    """The store (smoke data of TASK) and the fixtures, made once under `work`; the fixtures' path.
    `light`: the files alone (no data, no run: for the cases that need neither)."""
    import numpy as np

    fx = work / "fixtures"
    if (fx / ".ready").exists() or (light and (fx / ".light").exists()):
        return fx
    shutil.rmtree(fx, ignore_errors=True)
    fx.mkdir(parents=True)
    (fx / "afile").write_text("a user's file\n")
    (fx / "text.txt").write_text("not a dataset\n")
    (fx / "victim.txt").write_text("a user's file that a link points to\n")
    (fx / "user").mkdir()
    (fx / "user" / "notes.txt").write_text("mine\n")
    (fx / "dangling").symlink_to(fx / "no-such-target")
    if light:
        (fx / ".light").write_text("")
        return fx
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "env": env, "check": True}
    subprocess.run([sys.executable, "-m", "mobody.cli", "data", "make", TASK, "--preset", "smoke"], **quiet)
    run = fx / "run"
    train = [*TRAIN, "--steps", "20", "--eval-every", "10", "--out", str(run)]
    subprocess.run([sys.executable, "-m", "mobody.cli", *train], **quiet)
    step = sorted((run / "checkpoints").iterdir())[0].name

    def copy(name: str) -> Path:
        shutil.copytree(run, fx / name, symlinks=True)
        return fx / name

    (copy("run-user-ckpt") / "checkpoints" / step / "mine.txt").write_text("mine\n")
    (copy("run-user-wandb") / "wandb").mkdir()
    (fx / "run-user-wandb" / "wandb" / "notes.txt").write_text("mine\n")
    (copy("run-link") / "metrics-link.jsonl").symlink_to(fx / "victim.txt")
    damaged = copy("run-damaged-metrics") / "metrics.jsonl"
    damaged.write_text("{damaged\n" + damaged.read_text())
    (copy("run-damaged-config") / "config.json").write_text("{")
    config = json.loads((run / "config.json").read_text())
    config["algo_config"]["actor_lr"] = 1e300
    (copy("run-bad-values") / "config.json").write_text(json.dumps(config))
    for name in ("run-link-lock", "run-hard-lock"):
        copy(name)
        (fx / name / ".lock").unlink()
        (fx / name / "result.json").unlink()  # unfinished: a resume would train
    (fx / "run-link-lock" / ".lock").symlink_to(fx / "victim.txt")
    os.link(fx / "victim.txt", fx / "run-hard-lock" / ".lock")
    (copy("run-link-metrics") / "result.json").unlink()
    (fx / "run-link-metrics" / "metrics.jsonl").unlink()
    (fx / "run-link-metrics" / "metrics.jsonl").symlink_to(fx / "victim.txt")
    shutil.rmtree(copy("run-file-checkpoints") / "checkpoints")
    (fx / "run-file-checkpoints" / "checkpoints").write_text("not checkpoints\n")
    (fx / "run-file-checkpoints" / "result.json").unlink()
    _hdf5(fx / "odrl.hdf5")
    _hdf5(fx / "one-row.hdf5", n=1)
    _hdf5(fx / "huge.hdf5", obs=np.full((30, 11), 1e30, np.float32))
    _hdf5(fx / "nan.hdf5", reward=np.array([np.nan] + [1.0] * 29, np.float32))
    _hdf5(fx / "huge-reward.hdf5", reward=np.full(30, -1e20, np.float32))
    _hdf5(fx / "dims.hdf5", obs_dim=5)
    _hdf5(fx / "actions.hdf5", act=3.0)
    (fx / ".ready").write_text("")
    return fx


def snapshot(*roots: Path) -> dict:
    """Every path under `roots` (never following a link) -> (type, size, modification time)."""
    seen = {}
    for root in roots:
        for directory, names, files in os.walk(root):
            for name in names + files:
                path = os.path.join(directory, name)
                info = os.lstat(path)
                seen[path] = (info.st_mode >> 12, info.st_size, info.st_mtime_ns)
        if root.exists():
            info = os.lstat(root)
            seen[str(root)] = (info.st_mode >> 12, 0, 0)
    return seen


def run_case(item: Case, work: Path, fx: Path, env: dict, store: Path) -> dict:
    cwd = Path(tempfile.mkdtemp(prefix="case-", dir=work / "cases"))
    fill = {"{fx}": str(fx), "{cwd}": str(cwd)}

    def filled(text: str) -> str:
        for key, value in fill.items():
            text = text.replace(key, value)
        return text

    argv = [filled(a) for a in item.argv]
    case_env = dict(env) | {k: filled(v) for k, v in item.env}
    before = snapshot(store, fx, cwd)
    start = time.perf_counter()
    try:
        done = subprocess.run(
            [sys.executable, "-m", "mobody.cli", *argv], cwd=cwd, env=case_env, capture_output=True,
            text=True, timeout=300,
        )  # fmt: skip
        rc, out, err = done.returncode, done.stdout, done.stderr
    except subprocess.TimeoutExpired as expired:
        rc, out, err = "timeout", expired.stdout or "", expired.stderr or ""
        out, err = (x.decode(errors="replace") if isinstance(x, bytes) else x for x in (out, err))
    after = snapshot(store, fx, cwd)
    changed = sorted(p for p in set(before) | set(after) if before.get(p) != after.get(p))
    lines = [line for line in err.splitlines() if line.strip()]
    problems = []
    if "Traceback" in out + err:
        problems.append("traceback")
    if rc == 0:
        problems.append("accepted")
    elif rc != item.expect:
        problems.append(f"exit {rc}")
    if rc != 0 and len(lines) != 1:
        problems.append(f"{len(lines)} lines")
    if changed:
        problems.append("wrote " + ", ".join(os.path.relpath(p, work) for p in changed[:3]))
    shutil.rmtree(cwd, ignore_errors=True)
    return {"case": item.name, "argv": argv, "rc": rc, "stderr": lines[-3:], "problems": problems,
            "seconds": round(time.perf_counter() - start, 1)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, required=True, help="a directory of its own (store, fixtures)")
    parser.add_argument(
        "--sample", type=int, default=0, help="run only this many cases, spread over the list"
    )
    parser.add_argument("--seed", type=int, default=0, help="which sample")
    parser.add_argument("--jobs", type=int, default=1, help="cases at once")
    parser.add_argument("--match", default="", help="only the cases whose name holds this")
    parser.add_argument("--json", type=Path, help="write every case's outcome here")
    parser.add_argument(
        "--light", action="store_true", help="no data or run fixtures (cases needing neither)"
    )
    args = parser.parse_args(argv)
    work = args.work.absolute()
    (work / "cases").mkdir(parents=True, exist_ok=True)
    store = work / "store"
    env = dict(os.environ, MOBODY_DATA=str(store), MOBODY_COMPILE_CACHE="off", COLUMNS="80")
    env.pop("MOBODY_PARENT_PID", None)
    fx = prepare(work, env, args.light)
    chosen = [c for c in cases() if args.match in c.name]
    if args.sample:
        chosen = sorted(
            random.Random(args.seed).sample(chosen, min(args.sample, len(chosen))), key=chosen.index
        )
    with ThreadPoolExecutor(max(args.jobs, 1)) as pool:
        outcomes = list(pool.map(lambda c: run_case(c, work, fx, env, store), chosen))
    failed = [o for o in outcomes if o["problems"]]
    for o in failed:
        print(f"FAIL {o['case']}: {'; '.join(o['problems'])} | {' | '.join(o['stderr'])}")
    count = lambda word: sum(any(p.startswith(word) for p in o["problems"]) for o in outcomes)  # noqa: E731
    print(
        f"{len(outcomes)} cases: {len(outcomes) - len(failed)} refused cleanly; {count('traceback')} tracebacks,"
        f" {count('accepted')} silent acceptances, {sum(any(p.endswith(' lines') for p in o['problems']) for o in outcomes)}"
        f" multi-line refusals, {count('exit')} other exit codes, {count('wrote')} wrote something"
    )
    if args.json:
        args.json.write_text(json.dumps(outcomes, indent=1))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
