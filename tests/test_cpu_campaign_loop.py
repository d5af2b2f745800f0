"""scripts/cpu_campaign.sh with a stand-in `mobody`: two copies of the loop share the blocks
(each block runs in one copy at a time, every block finishes, every cell is merged and kept), and
a fresh machine's loop merges the kept cells back into their blocks before running them."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

LOOP = Path(__file__).resolve().parent.parent / "scripts" / "cpu_campaign.sh"
TASKS = ("hopper-friction-0.1", "walker2d-gravity-0.1", "ant-gravity-5.0")
BLOCKS = [f"{task}-s{seed}" for seed in (0, 1, 2) for task in TASKS]  # the loop's order: seed-major

# `bench run` writes a record per algorithm (and sweep point) for its task and seed, noting a
# second driver in the same block; `merge` copies records; everything else succeeds silently
STAND_IN = textwrap.dedent(
    """\
    #!PYTHON
    import os, shutil, sys, time
    from pathlib import Path
    args = sys.argv[1:]
    log = Path(sys.argv[0]).with_name("calls.log")
    def value(flag):
        return args[args.index(flag) + 1]
    if args[:2] == ["bench", "run"]:
        out = Path(value("--out"))
        with open(log, "a") as f:
            f.write(f"bench run {out.name}\\n")
        out.mkdir(parents=True, exist_ok=True)
        busy = out / ".busy"
        if busy.exists():
            with open(log, "a") as f:
                f.write(f"OVERLAP {out.name}\\n")
        busy.touch()
        # the first block long enough that the second copy, started just after, finds it held
        time.sleep(2.0 if out.name == "hopper-friction-0.1-s0" else 0.2)
        algos = value("--algos").split(",")
        if "--sweep" in args:
            algos = [a + "_dynamics-variant=encoder_2025" for a in algos]
        if os.environ.get("KILL_CALL") == f"{out.name}:{value('--algos')}" and "--sweep" not in args:
            busy.unlink()  # this call killed (SIGTERM) before any of its cells finished
            sys.exit(143)
        failing = os.environ.get("FAIL_BLOCK") == out.name  # its MOPO cell fails (exit 1)
        if failing and os.environ.get("FAIL_CODE", "1") != "1":  # killed, or refused: no cell ran
            busy.unlink()
            sys.exit(int(os.environ["FAIL_CODE"]))
        if failing:
            algos = [a for a in algos if a != "mopo"]
        (out / "records").mkdir(exist_ok=True)
        (out / "grid.json").write_text("{}")
        for algo in algos:
            name = f"{algo}-{value('--tasks')}-s{value('--seeds')}"
            record = out / "records" / f"{name}.json"
            if not record.exists():
                record.write_text("{}")
                with open(log, "a") as f:
                    f.write(f"ran {name}\\n")
        busy.unlink()
        if failing and "mopo" in value("--algos"):
            sys.exit(1)
    elif args[:2] == ["bench", "models"]:  # the block's models scored (FAIL_MODELS: it fails)
        if os.environ.get("FAIL_MODELS"):
            sys.exit(1)
        (Path(args[2]) / "model-scores.json").write_text("{}")
    elif args[:2] == ["bench", "merge"]:
        if os.environ.get("FAIL_MERGE"):
            sys.exit(1)
        source, into = Path(args[2]), Path(args[3])
        (into / "records").mkdir(parents=True, exist_ok=True)
        (into / "grid.json").write_text("{}")
        for record in (source / "records").glob("*.json"):
            if not (into / "records" / record.name).exists():
                shutil.copy(record, into / "records" / record.name)
    """
).replace("PYTHON", sys.executable)


@pytest.fixture()
def stand_in(tmp_path):
    if shutil.which("flock") is None:
        pytest.skip("no flock(1) on this machine")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    mobody = bin_dir / "mobody"
    mobody.write_text(STAND_IN)
    mobody.chmod(0o755)
    env = dict(os.environ, PATH=f"{bin_dir}:{os.environ['PATH']}", CAMPAIGN_OUT=str(tmp_path / "out"))
    env["CAMPAIGN_KEEP"] = str(tmp_path / "keep")
    # the blocks alone (six `bench run` calls each, one per cell); the first pass has its own tests
    env["CAMPAIGN_FIRST"] = ""
    return tmp_path, env


def _start(env):
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.STDOUT, "text": True}
    return subprocess.Popen(["bash", str(LOOP)], env=env, **pipes)


def test_two_copies_share_the_blocks_and_finish_every_one(stand_in):
    root, env = stand_in
    first, second = _start(env), _start(env)
    outputs = [p.communicate(timeout=120)[0] for p in (first, second)]
    assert [first.returncode, second.returncode] == [0, 0], outputs
    calls = (root / "bin" / "calls.log").read_text().splitlines()
    assert not [c for c in calls if c.startswith("OVERLAP")], calls
    ran = [c.split()[1] for c in calls if c.startswith("ran ")]
    assert len(ran) == len(set(ran)) == 54  # every cell once
    for block in BLOCKS:  # (a block's directory may also hold the kept cells merged into it)
        assert len(list((root / "out" / "blocks" / block / "records").glob(f"*-{block}.json"))) == 6
        assert (root / "out" / "blocks" / block / "model-scores.json").is_file()  # its models scored
    for summary in (root / "out" / "all", root / "keep"):
        assert len(list((summary / "records").glob("*.json"))) == 54
    # a copy skipped a block the other held, then waited for it and found it finished: its
    # .done file holds its commands, so it was not checked again (six `bench run` calls a block)
    assert "=== block hopper-friction-0.1 seed 0: another copy of this loop runs it" in "".join(outputs)
    assert "=== waiting for block hopper-friction-0.1 seed 0" in "".join(outputs)
    assert "=== block hopper-friction-0.1 seed 0: finished" in "".join(outputs)
    runs = [c for c in calls if c.startswith("bench run ")]
    assert sorted(runs) == sorted(f"bench run {block}" for block in BLOCKS for _ in range(6))
    for output in outputs:
        assert output.rstrip().splitlines()[-1].startswith("=== campaign done")
    # the loop again on this machine: every block finished, no `bench run` at all
    again = _start(env)
    assert again.communicate(timeout=120)[0] and again.returncode == 0
    assert (root / "bin" / "calls.log").read_text().splitlines() == calls
    # a block whose commands changed (here: its .done no longer matches) is run again
    done = root / "out" / "blocks" / "ant-gravity-5.0-s2.done"
    done.write_text(done.read_text().replace("--steps 100000", "--steps 200000"))
    again = _start(env)
    assert again.communicate(timeout=120)[0] and again.returncode == 0
    added = (root / "bin" / "calls.log").read_text().splitlines()[len(calls) :]
    assert added == ["bench run ant-gravity-5.0-s2"] * 6
    # so is a block whose .done lists a record that is gone (here the kept copy has it back)
    records = root / "out" / "blocks" / "hopper-friction-0.1-s1" / "records"
    (records / "iql-hopper-friction-0.1-s1.json").unlink()
    calls = (root / "bin" / "calls.log").read_text().splitlines()
    again = _start(env)
    assert again.communicate(timeout=120)[0] and again.returncode == 0
    added = (root / "bin" / "calls.log").read_text().splitlines()[len(calls) :]
    assert added == ["bench run hopper-friction-0.1-s1"] * 6
    assert (records / "iql-hopper-friction-0.1-s1.json").exists()


def test_a_fresh_machine_merges_the_kept_cells_back_and_runs_none_again(stand_in):
    root, env = stand_in
    loop = _start(env)
    assert loop.communicate(timeout=120)[0] and loop.returncode == 0
    shutil.rmtree(root / "out")  # the machine is gone; the kept cells remain
    (root / "bin" / "calls.log").unlink()
    again = _start(env)
    output = again.communicate(timeout=120)[0]
    assert again.returncode == 0, output
    calls = (root / "bin" / "calls.log").read_text().splitlines()
    assert not [c for c in calls if not c.startswith("bench run ")], calls  # no cell ran, no overlap
    assert len(calls) == 6 * len(BLOCKS)  # each block checked once: no .done on a fresh machine
    assert calls == [f"bench run {block}" for block in BLOCKS for _ in range(6)]  # seed-major
    assert len(list((root / "out" / "all" / "records").glob("*.json"))) == 54


def test_a_block_with_a_failed_cell_lets_the_others_run_and_is_tried_again(stand_in):
    """A failed cell (`bench run` exits 1) is its block's trouble: the loop merges the block's
    finished cells, goes on with the other blocks, and ends with exit 1 naming the block, which
    has no .done; the next run of the loop runs that block only."""
    root, env = stand_in
    loop = _start(env | {"FAIL_BLOCK": "walker2d-gravity-0.1-s1"})
    output = loop.communicate(timeout=120)[0]
    assert loop.returncode == 1, output
    assert "=== campaign not done: a cell failed in block walker2d-gravity-0.1 seed 1" in output
    assert "=== block ant-gravity-5.0 seed 2 (" in output  # the blocks after it ran
    kept = {p.name for p in (root / "keep" / "records").glob("*.json")}
    assert len(kept) == 53 and "mopo-walker2d-gravity-0.1-s1.json" not in kept  # its 5 others kept
    assert not (root / "out" / "blocks" / "walker2d-gravity-0.1-s1.done").exists()
    assert len(list((root / "out" / "blocks").glob("*.done"))) == 8
    before = (root / "bin" / "calls.log").read_text().splitlines()
    again = _start(env)
    output = again.communicate(timeout=120)[0]
    assert again.returncode == 0, output
    added = (root / "bin" / "calls.log").read_text().splitlines()[len(before) :]
    block = "bench run walker2d-gravity-0.1-s1"
    assert added == [block] * 4 + ["ran mopo-walker2d-gravity-0.1-s1", block, block]  # 6 calls, 1 cell
    assert len(list((root / "keep" / "records").glob("*.json"))) == 54


@pytest.mark.parametrize("code", [2, 143])
def test_a_kill_or_a_refused_command_ends_the_loop(stand_in, code):
    """Any other exit status of `bench run` (143: killed by SIGTERM; 2: a refused command) would
    hit every block, or means someone stopped it: the loop stops there, with that status."""
    root, env = stand_in
    loop = _start(env | {"FAIL_BLOCK": "walker2d-gravity-0.1-s0", "FAIL_CODE": str(code)})
    output = loop.communicate(timeout=120)[0]
    assert loop.returncode == code, output
    command = "mobody bench run --algos iql --tasks walker2d-gravity-0.1 --seeds 0"
    assert f"=== stopped: `{command}" in output
    runs = [c for c in (root / "bin" / "calls.log").read_text().splitlines() if c.startswith("bench run")]
    assert runs == ["bench run hopper-friction-0.1-s0"] * 6 + ["bench run walker2d-gravity-0.1-s0"]


def test_a_failed_merge_stops_the_loop_and_writes_no_done(stand_in):
    """A merge (or report) that fails would fail for every block: the loop stops at the first,
    with its status, and that block gets no .done (the next run of the loop does it again)."""
    root, env = stand_in
    loop = _start(env | {"FAIL_MERGE": "1"})
    output = loop.communicate(timeout=120)[0]
    assert loop.returncode == 1, output
    assert "=== stopped: `merging finish_block" in output  # the first block's cells, merged out
    assert not list((root / "out" / "blocks").glob("*.done"))
    runs = [c for c in (root / "bin" / "calls.log").read_text().splitlines() if c.startswith("bench run")]
    assert runs == ["bench run hopper-friction-0.1-s0"]  # merged after its first call: no call after it


def test_a_failed_scoring_of_the_models_is_reported_and_the_campaign_goes_on(stand_in):
    """The models' scores are a diagnostic: when `bench models` fails, the loop says so and goes
    on; every block still finishes, is merged and gets its .done."""
    root, env = stand_in
    loop = _start(env | {"FAIL_MODELS": "1"})
    output = loop.communicate(timeout=120)[0]
    assert loop.returncode == 0, output
    assert "=== block hopper-friction-0.1 seed 0: scoring its dynamics models failed (above)" in output
    assert len(list((root / "out" / "blocks").glob("*.done"))) == 9
    assert len(list((root / "keep" / "records").glob("*.json"))) == 54


def test_a_held_task_waits_and_the_others_run(stand_in):
    """CAMPAIGN_HOLD (e.g. while a task's data is rebuilt): neither its data nor its blocks are
    touched; the other blocks run and finish, and the loop ends with exit 1 naming the held ones."""
    root, env = stand_in
    loop = _start(env | {"CAMPAIGN_HOLD": "walker2d-gravity-0.1,nothing-else"})
    output = loop.communicate(timeout=120)[0]
    assert loop.returncode == 1, output
    for seed in (0, 1, 2):
        assert f"=== campaign not done: block walker2d-gravity-0.1 seed {seed} held (CAMPAIGN_HOLD)" in output
    assert "data for walker2d" not in output and "cell failed" not in output
    calls = (root / "bin" / "calls.log").read_text().splitlines()
    assert not [c for c in calls if "walker2d" in c]
    assert len([c for c in calls if c.startswith("ran ")]) == 36
    assert len(list((root / "out" / "blocks").glob("*.done"))) == 6
    # without the hold, only its blocks run
    again = _start(env)
    assert again.communicate(timeout=120)[0] and again.returncode == 0
    added = (root / "bin" / "calls.log").read_text().splitlines()[len(calls) :]
    assert sorted({c.split()[-1] for c in added if c.startswith("bench run")}) == [
        f"walker2d-gravity-0.1-s{seed}" for seed in (0, 1, 2)
    ]


MODEL_FREE = ("iql", "td3bc", "dara")


def _ran(root):
    return [
        c.split()[1] for c in (root / "bin" / "calls.log").read_text().splitlines() if c.startswith("ran ")
    ]


def test_the_model_free_cells_of_every_block_run_before_any_dynamics_model(stand_in):
    """By default (CAMPAIGN_FIRST=iql,td3bc,dara) every block's model-free cells run first, each
    merged and kept; then the blocks whole, each of its cells once."""
    root, env = stand_in
    loop = _start({k: v for k, v in env.items() if k != "CAMPAIGN_FIRST"})
    output = loop.communicate(timeout=120)[0]
    assert loop.returncode == 0, output
    ran = _ran(root)
    assert len(ran) == len(set(ran)) == 54
    first = [name for name in ran if name.split("-")[0] in MODEL_FREE]
    assert ran[: len(first)] == first and len(first) == 27  # all 27 before any model's cell
    runs = [c for c in (root / "bin" / "calls.log").read_text().splitlines() if c.startswith("bench run")]
    assert len(runs) == 3 * 9 + 6 * 9  # three first calls per block (a cell each), then its six
    assert "=== block hopper-friction-0.1 seed 0: its iql,td3bc,dara cells first" in output
    assert len(list((root / "keep" / "records").glob("*.json"))) == 54
    assert len(list((root / "out" / "blocks").glob("*.done"))) == 9


def test_two_copies_share_the_model_free_cells_too(stand_in):
    root, env = stand_in
    env = {k: v for k, v in env.items() if k != "CAMPAIGN_FIRST"}
    first, second = _start(env), _start(env)
    outputs = [p.communicate(timeout=120)[0] for p in (first, second)]
    assert [first.returncode, second.returncode] == [0, 0], outputs
    calls = (root / "bin" / "calls.log").read_text().splitlines()
    assert not [c for c in calls if c.startswith("OVERLAP")], calls
    ran = _ran(root)
    assert len(ran) == len(set(ran)) == 54
    assert len(list((root / "keep" / "records").glob("*.json"))) == 54


def test_kept_model_free_cells_are_not_run_or_checked_again(stand_in):
    """A fresh machine whose kept cells include a block's model-free ones makes no `bench run`
    call for them; a held task's model-free cells wait too."""
    root, env = stand_in
    env = {k: v for k, v in env.items() if k != "CAMPAIGN_FIRST"}
    keep = root / "keep" / "records"
    keep.mkdir(parents=True)
    for algo in MODEL_FREE:
        (keep / f"{algo}-hopper-friction-0.1-s1.json").write_text("{}")
    loop = _start(env | {"CAMPAIGN_HOLD": "ant-gravity-5.0"})
    output = loop.communicate(timeout=120)[0]
    assert loop.returncode == 1, output  # ant's blocks held
    calls = (root / "bin" / "calls.log").read_text().splitlines()
    first = [c for c in calls if c.startswith("bench run")][:15]  # first pass: 6 blocks, 1 kept
    expected = [b for b in BLOCKS if "ant-gravity" not in b and b != "hopper-friction-0.1-s1"]
    assert first == [f"bench run {b}" for b in expected for _ in range(3)]
    ran = _ran(root)
    kept = [f"{algo}-hopper-friction-0.1-s1" for algo in MODEL_FREE]
    assert not [name for name in ran if "ant-gravity" in name or name in kept]
    assert len(ran) == 36 - 3


def test_each_model_s_cells_are_kept_before_the_next_model_trains(stand_in):
    """A block runs one model at a time, the cheapest first, and keeps each one's cells as soon as
    they finish: killed while MOBODY's default model trains, the block's other five cells are kept."""
    root, env = stand_in
    loop = _start(env | {"KILL_CALL": "walker2d-gravity-0.1-s0:mobody"})
    output = loop.communicate(timeout=120)[0]
    assert loop.returncode == 143, output
    kept = sorted(p.name for p in (root / "keep" / "records").glob("*walker2d-gravity-0.1-s0.json"))
    algos = ["dara", "iql", "mobody_dynamics-variant=encoder_2025", "mopo", "td3bc"]
    assert kept == [f"{algo}-walker2d-gravity-0.1-s0.json" for algo in algos]


def test_a_first_pass_cell_is_kept_as_soon_as_it_finishes(stand_in):
    """The first pass runs a block's model-free cells one call each: killed in TD3-BC's, the
    block's IQL cell is kept already."""
    root, env = stand_in
    env = {k: v for k, v in env.items() if k != "CAMPAIGN_FIRST"}
    loop = _start(env | {"KILL_CALL": "hopper-friction-0.1-s0:td3bc"})
    output = loop.communicate(timeout=120)[0]
    assert loop.returncode == 143, output
    kept = [p.name for p in (root / "keep" / "records").glob("*.json")]
    assert kept == ["iql-hopper-friction-0.1-s0.json"]
