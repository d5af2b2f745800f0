"""Nothing a user owns is lost: store names and replacement, data identity, locks, file modes,
config validation, run directories, checkpoints and grids read defensively (issue 19)."""

from __future__ import annotations

import json
import multiprocessing
import os
import stat
import time

import h5py
import numpy as np
import pytest

from mobody.cli import main
from mobody.cli.data import DataMake
from mobody.data import Dataset, load_hdf5, save_hdf5, store
from mobody.data.make import PRESETS, dataset_name, policy_name
from mobody.errors import MobodyError
from mobody.locks import exclusive_lock, waiting_lock

HOPPER = "hopper-gravity-0.5"  # obs 11, act 3
CHEETAH = "halfcheetah-gravity-0.5"  # obs 17, act 6
WALKER = "walker2d-gravity-0.5"  # obs 17, act 6: the same dims as HalfCheetah


@pytest.fixture()
def data_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    return tmp_path / "store"


def episode_dataset(obs_dim: int, act_dim: int, n: int = 20, **metadata) -> Dataset:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n + 1, obs_dim)).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[-1] = True
    return Dataset(
        observations=obs[:-1],
        actions=rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        rewards=np.ones(n, np.float32),
        next_observations=obs[1:],
        terminals=np.zeros(n, bool),
        timeouts=timeouts,
        metadata=dict(metadata),
    )


def odrl_file(path, obs_dim: int = 11, act_dim: int = 3, n: int = 30, obs_dtype=np.float32) -> str:
    rng = np.random.default_rng(1)
    timeouts = np.zeros(n, bool)
    timeouts[-1] = True
    with h5py.File(path, "w") as f:
        f["observations"] = rng.normal(size=(n, obs_dim)).astype(obs_dtype)
        f["actions"] = rng.uniform(-1, 1, (n, act_dim)).astype(np.float32)
        f["rewards"], f["terminals"], f["timeouts"] = np.ones(n, np.float32), np.zeros(n, bool), timeouts
    return str(path)


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("mobody: error:") and "\n" not in err and "Traceback" not in err, err
    return err


# --- the dataset store ---


@pytest.mark.parametrize("name", ["x/../../../../elsewhere", "../up", "a/b", "..", ".hidden", "", "a" * 101])
def test_import_refuses_names_that_are_not_plain_entry_names(name, data_dir, tmp_path, capsys):
    path = odrl_file(tmp_path / "in.hdf5")
    assert main(["data", "import", path, "--task", HOPPER, "--domain", "target", "--name", name]) == 2
    assert "bad dataset name" in one_line_error(capsys)
    assert not (tmp_path / "elsewhere").exists()
    assert not data_dir.exists() or not any(data_dir.rglob("*.hdf5"))


def test_import_never_takes_a_made_name_and_never_replaces_without_force(data_dir, tmp_path, capsys):
    path = odrl_file(tmp_path / "in.hdf5")
    argv = ["data", "import", path, "--task", HOPPER, "--domain", "target"]
    assert main([*argv, "--name", "smoke-s0"]) == 2
    assert "mobody data make" in one_line_error(capsys)
    assert main([*argv, "--name", "mine"]) == 0
    stored = store.dataset_path(HOPPER, "hopper", "target", "mine")
    first = stored.read_bytes()
    assert main([*argv, "--name", "mine"]) == 2
    assert "--force" in one_line_error(capsys)
    assert stored.read_bytes() == first
    assert main([*argv, "--name", "mine", "--force"]) == 0  # an import may replace an import
    capsys.readouterr()
    # a store entry that no import wrote is never replaced, even with --force
    made = episode_dataset(11, 3, origin="made", task=HOPPER, domain="target")
    save_hdf5(made, store.dataset_path(HOPPER, "hopper", "target", "built-by-hand"))
    before = store.dataset_path(HOPPER, "hopper", "target", "built-by-hand").read_bytes()
    assert main([*argv, "--name", "built-by-hand", "--force"]) == 2
    assert "only replaces imports" in one_line_error(capsys)
    assert store.dataset_path(HOPPER, "hopper", "target", "built-by-hand").read_bytes() == before


def test_data_for_another_robot_or_domain_is_refused(data_dir, tmp_path, capsys):
    cheetah = tmp_path / "cheetah.hdf5"
    save_hdf5(
        episode_dataset(17, 6, origin="made", task=CHEETAH, domain="source", robot="halfcheetah"), cheetah
    )
    assert main(["data", "import", str(cheetah), "--task", WALKER, "--domain", "source"]) == 2
    assert "halfcheetah data, not walker2d" in one_line_error(capsys)
    assert main(["data", "validate", str(cheetah), "--task", WALKER]) == 2
    assert "halfcheetah data" in one_line_error(capsys)
    assert main(["data", "import", str(cheetah), "--task", CHEETAH, "--domain", "target"]) == 2
    assert "source data, not target" in one_line_error(capsys)
    assert main(["data", "validate", str(cheetah), "--task", CHEETAH, "--domain", "target"]) == 2
    one_line_error(capsys)
    # target data of one task is not target data of another task of the same robot
    target = tmp_path / "target.hdf5"
    save_hdf5(episode_dataset(17, 6, origin="made", task=CHEETAH, domain="target"), target)
    assert (
        main(["data", "import", str(target), "--task", "halfcheetah-friction-0.5", "--domain", "target"]) == 2
    )
    assert f"target data of {CHEETAH}" in one_line_error(capsys)
    assert main(["data", "validate", str(target), "--task", CHEETAH, "--domain", "target"]) == 0
    assert not (data_dir / "datasets").exists() or not any((data_dir / "datasets").rglob("*.hdf5"))


def test_boolean_observations_are_not_data(tmp_path, capsys):
    path = odrl_file(tmp_path / "bools.hdf5", obs_dtype=bool)
    assert main(["data", "validate", path, "--task", HOPPER]) == 2
    assert "dtype bool" in one_line_error(capsys)


def test_store_files_get_the_umask_mode_not_0600(data_dir):
    old = os.umask(0o022)
    try:
        path = save_hdf5(episode_dataset(11, 3), data_dir / "datasets" / HOPPER / "target-x.hdf5")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_make_names_say_what_made_the_data():
    smoke = DataMake(HOPPER, preset="smoke").make_config()
    # the build `train --preset smoke` triggers and `data make --preset smoke` are one dataset
    assert smoke == PRESETS["smoke"] and dataset_name("smoke", 0, smoke) == "smoke-s0"
    budget = DataMake(HOPPER, preset="medium", source_steps=250_000).make_config()
    name = dataset_name("medium", 0, budget)
    assert name.startswith("medium-s0-") and name != dataset_name("medium", 0, PRESETS["medium"])
    assert store.MADE_NAME_PATTERN.fullmatch(name)
    # a policy trained on another budget never passes for the preset's
    assert policy_name("medium", 0, budget, "source") != "medium-s0"
    assert policy_name("medium", 0, budget, "target") != "medium-s0"  # warm-started from that source
    bigger = DataMake(HOPPER, preset="medium", source_size=2_000_000).make_config()
    assert policy_name("medium", 0, bigger, "source") == "medium-s0"  # sizes change data, not policies
    warm = DataMake(HOPPER, preset="smoke", warm_start=True).make_config()
    assert dataset_name("smoke", 0, warm) != "smoke-s0"


@pytest.mark.parametrize("option", ["--target-steps", "--source-steps", "--source-size", "--target-size"])
@pytest.mark.parametrize("value", ["-1", "0"])
def test_make_refuses_non_positive_counts(option, value, data_dir, capsys):
    assert main(["data", "make", HOPPER, "--preset", "smoke", option, value]) == 2
    assert option in one_line_error(capsys)
    assert not data_dir.exists()


# --- locks ---


def _hold(lock_path: str, ready, seconds: float) -> None:
    with waiting_lock(lock_path, "a test entry"):
        ready.set()
        time.sleep(seconds)


def test_a_second_maker_waits_and_says_so(tmp_path, capfd):
    lock_path = str(tmp_path / ".entry.lock")
    context = multiprocessing.get_context("spawn")
    ready = context.Event()
    holder = context.Process(target=_hold, args=(lock_path, ready, 1.5))
    holder.start()
    assert ready.wait(60)
    start = time.perf_counter()
    with waiting_lock(lock_path, "a test entry"):
        waited = time.perf_counter() - start
    holder.join()
    assert waited > 0.5
    assert (
        f"waiting for another mobody process (pid {holder.pid}) making a test entry" in capfd.readouterr().err
    )


def test_an_exclusive_lock_refuses_a_second_holder(tmp_path):
    lock_path = tmp_path / ".lock"
    context = multiprocessing.get_context("spawn")
    ready = context.Event()
    holder = context.Process(target=_hold, args=(str(lock_path), ready, 1.0))
    holder.start()
    assert ready.wait(60)
    refused = pytest.raises(MobodyError, match=f"in use by another mobody process \\(pid {holder.pid}\\)")
    with refused, exclusive_lock(lock_path, "the thing"):
        pass
    holder.join()
    with exclusive_lock(lock_path, "the thing"):  # free again once the holder is gone
        pass


def _import_into_store(store_dir: str, source: str, name: str, queue) -> None:
    os.environ["MOBODY_DATA"] = store_dir
    queue.put(main(["data", "import", source, "--task", HOPPER, "--domain", "target", "--name", name]))


def test_two_imports_of_one_name_write_it_once(data_dir, tmp_path):
    path = odrl_file(tmp_path / "in.hdf5")
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    workers = [
        context.Process(target=_import_into_store, args=(str(data_dir), path, "same", queue))
        for _ in range(2)
    ]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()
    assert sorted(queue.get() for _ in workers) == [0, 2]  # one wrote it, the other was refused
    assert len(load_hdf5(store.dataset_path(HOPPER, "hopper", "target", "same"))) > 0


# --- configs ---


@pytest.mark.parametrize(
    "option",
    [
        ["--td3bc.discount", "1.5"],
        ["--td3bc.source-batch", "-5"],
        ["--td3bc.target-batch", "0"],
        ["--td3bc.actor-lr", "0"],
        ["--td3bc.tau", "nan"],
    ],
)
def test_nonsense_config_values_are_refused_before_anything_is_written(option, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--algo", "td3bc", "--task", HOPPER, "--out", str(out), *option]) == 2
    assert option[0].removeprefix("--td3bc.") in one_line_error(capsys)
    assert not out.exists()


def test_nested_config_values_are_checked():
    from mobody.algos.registry import ALGORITHMS
    from mobody.dynamics import gaussian

    with pytest.raises(MobodyError, match="hidden-dims"):
        gaussian.Config(hidden_dims=(0,), weight_decays=(0.0, 0.0))
    with pytest.raises(MobodyError, match="expectile"):
        ALGORITHMS["iql"].Config(expectile=1.0)
    assert (
        ALGORITHMS["mobody"].Config(source_starts=0).source_starts == 0
    )  # zero allowed where it means "now"


# --- runs ---

RUN_TASK = "hopper-gravity-2.0"


def run_inputs():
    from mobody.algos import td3bc
    from mobody.train import TrainConfig

    sys_path_tests()
    from test_train import DATA

    config = td3bc.Config(hidden_dims=(16, 16), source_batch=16, target_batch=16)
    return config, TrainConfig(steps=30, eval_every=10, eval_episodes=1, final_eval_episodes=2), DATA


def sys_path_tests() -> None:
    import sys

    here = os.path.dirname(__file__)
    if here not in sys.path:
        sys.path.insert(0, here)


def metrics_lines(run_dir) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_a_corrupt_newest_checkpoint_falls_back_to_the_previous_one(tmp_path, capfd):
    from mobody.train import Run

    config, train, data = run_inputs()
    whole = Run(tmp_path / "whole", "td3bc", RUN_TASK, config, train, data).run()
    damaged = Run(tmp_path / "damaged", "td3bc", RUN_TASK, config, train, data).run()
    (damaged.run_dir / "result.json").unlink()
    newest = damaged.run_dir / "checkpoints" / "30"
    for path in newest.rglob("*"):
        if path.is_file():
            path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])  # truncated
    resumed = Run.resume(damaged.run_dir, data).run()
    assert f"checkpoint {newest} does not restore" in capfd.readouterr().err
    assert metrics_lines(resumed.run_dir) == metrics_lines(whole.run_dir)
    assert resumed.final_returns == whole.final_returns
    assert any((damaged.run_dir / "corrupt-checkpoints").iterdir())  # kept aside, not deleted


def test_a_torn_last_metrics_line_is_dropped_a_damaged_middle_one_named(tmp_path):
    from mobody.train import read_metrics

    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 0, "eval_score": 1.0}\n{"step": 10, "eval_sc')
    assert read_metrics(path) == [{"step": 0, "eval_score": 1.0}]
    path.write_text('{"step": 0}\ngarbage\n{"step": 10}\n')
    with pytest.raises(MobodyError, match="metrics.jsonl: line 2 is damaged"):
        read_metrics(path)


@pytest.mark.parametrize(
    "text",
    [
        "",
        "{not json",
        '{"algo": "td3bc"}',
        "[1, 2]",
        '{"algo": "zzz", "task": 1, "algo_config": {}, "train": {}, "data": {}}',
        '{"algo": "td3bc", "task": "hopper-gravity-2.0", "algo_config": {"tau": 7}, "train": {}, "data": {}}',
    ],
)
def test_a_damaged_config_json_is_one_line_naming_it(text, tmp_path, capsys, data_dir):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(text)
    assert main(["train", "--resume", str(run)]) == 2
    assert "config.json" in one_line_error(capsys)


def test_a_second_process_on_a_run_directory_is_refused(tmp_path):
    from mobody.train import RUN_LOCK, Run

    config, train, data = run_inputs()
    run = Run(tmp_path / "run", "td3bc", RUN_TASK, config, train, data)
    context = multiprocessing.get_context("spawn")
    ready = context.Event()
    (tmp_path / "run").mkdir(exist_ok=True)
    holder = context.Process(target=_hold, args=(str(tmp_path / "run" / RUN_LOCK), ready, 2.0))
    holder.start()
    assert ready.wait(60)
    with pytest.raises(MobodyError, match="in use by another mobody process"):
        run.run()
    holder.join()
    assert not (tmp_path / "run" / "metrics.jsonl").exists()


def test_ctrl_c_names_the_resume_command(tmp_path, monkeypatch, capsys, data_dir):
    from mobody.train import Run

    def interrupted(self, progress=None):
        raise KeyboardInterrupt

    monkeypatch.setattr(Run, "run", interrupted)
    out = tmp_path / "run"
    assert (
        main(["train", "--algo", "td3bc", "--task", RUN_TASK, "--preset", "smoke", "--out", str(out)]) == 130
    )
    assert f"mobody train --resume {out}" in capsys.readouterr().err


@pytest.mark.parametrize("where", ["file", "proc"])
def test_an_out_that_cannot_be_a_directory_is_one_line(where, tmp_path, capsys, data_dir):
    out = tmp_path / "a-file" if where == "file" else "/proc/mobody-cannot-be-here"
    if where == "file":
        out.write_text("mine")
    assert main(["train", "--algo", "td3bc", "--task", RUN_TASK, "--preset", "smoke", "--out", str(out)]) == 2
    one_line_error(capsys)
    assert not data_dir.exists()  # refused before any dataset was built
    if where == "file":
        assert out.read_text() == "mine"


# --- grids ---


def smoke_grid(root, cells=None):
    from mobody.bench.grid import Cell
    from mobody.bench.runner import GridOptions

    cells = cells or [Cell("td3bc", RUN_TASK, 0)]
    options = GridOptions(
        preset="smoke", data_preset="smoke", train={"steps": 20, "eval_every": 10, "final_eval_episodes": 1}
    )
    return root, cells, options


def test_a_grid_never_overwrites_a_foreign_directory_at_a_cell(tmp_path, data_dir):
    from mobody.bench.results import ResultsDir
    from mobody.bench.runner import run_grid

    root, cells, options = smoke_grid(tmp_path / "results")
    foreign = ResultsDir(root).run_dir(cells[0])
    foreign.mkdir(parents=True)
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(MobodyError, match="not a mobody (run|results) directory"):
        run_grid(root, cells, options)
    assert (foreign / "notes.txt").read_text() == "mine"


def test_a_finished_cell_is_recorded_before_the_grid_ends(tmp_path, data_dir, monkeypatch):
    from mobody.bench import runner
    from mobody.bench.grid import Cell
    from mobody.bench.results import ResultsDir

    root, cells, options = smoke_grid(
        tmp_path / "results", [Cell("td3bc", RUN_TASK, 0), Cell("iql", RUN_TASK, 0)]
    )
    real = runner.execute

    def dies_on_the_second(group, *args):
        if group[0].algo == "iql":  # dies once the first cell has ended
            first = ResultsDir(root).run_dir(cells[0]) / "result.json"
            deadline = time.time() + 300
            while not first.exists() and time.time() < deadline:
                time.sleep(0.2)
            time.sleep(3.0)
            raise RuntimeError("the driver was killed")
        return real(group, *args)

    monkeypatch.setattr(runner, "execute", dies_on_the_second)
    with pytest.raises(RuntimeError):
        runner.run_grid(root, cells, options, workers=2)
    assert ResultsDir(root).record_path(cells[0]).exists()
    assert not ResultsDir(root).record_path(cells[1]).exists()


def test_a_second_driver_on_one_results_directory_is_refused(tmp_path, data_dir):
    from mobody.bench.runner import run_grid

    root, cells, options = smoke_grid(tmp_path / "results")
    root.mkdir()
    context = multiprocessing.get_context("spawn")
    ready = context.Event()
    holder = context.Process(target=_hold, args=(str(root / ".lock"), ready, 2.0))
    holder.start()
    assert ready.wait(60)
    with pytest.raises(MobodyError, match="in use by another mobody process"):
        run_grid(root, cells, options)
    holder.join()
    assert not (root / "grid.json").exists() and not (root / "runs").exists()


def test_damaged_grid_files_are_one_line_errors(tmp_path, data_dir, capsys):
    root = tmp_path / "results"
    root.mkdir()
    (root / "grid.json").write_text("{torn")
    argv = ["bench", "run", "--algos", "td3bc", "--tasks", RUN_TASK, "--seeds", "0", "--preset", "smoke"]
    assert main([*argv, "--out", str(root)]) == 2
    assert "grid.json" in one_line_error(capsys)
    (root / "records").mkdir()
    (root / "records" / "td3bc-x-s0.json").write_text('{"cell": {"algo": "td3bc"}}')
    assert main(["bench", "report", str(root)]) == 2
    assert "td3bc-x-s0.json: damaged record" in one_line_error(capsys)
    (root / "grid.json").write_text('{"format": 1, "options": []}')
    assert main([*argv, "--out", str(root)]) == 2
    assert "damaged grid.json" in one_line_error(capsys)
    record = {"cell": {"algo": "td3bc", "task": RUN_TASK, "seed": 0}, "final_score": "abc"}
    record |= {"last5_score": 1.0, "final_returns": [1.0], "steps": 10, "curve": [[0, 1.0]], "config": {}}
    (root / "records" / "td3bc-x-s0.json").write_text(json.dumps(record))
    assert main(["bench", "report", str(root)]) == 2
    assert "damaged record (bad final_score)" in one_line_error(capsys)


def _child_of_a_driver(queue) -> None:
    import subprocess
    import sys

    code = "import time; from mobody.cli import follow_parent; follow_parent(); time.sleep(120)"
    env = dict(os.environ, MOBODY_PARENT_PID=str(os.getpid()))
    child = subprocess.Popen([sys.executable, "-c", code], env=env)
    queue.put(child.pid)
    time.sleep(120)


def test_a_cell_process_dies_with_its_killed_driver():
    import signal

    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    driver = context.Process(target=_child_of_a_driver, args=(queue,))
    driver.start()
    child = queue.get(timeout=60)
    time.sleep(8)  # the child has imported mobody.cli and armed its death signal
    os.kill(driver.pid, signal.SIGKILL)
    driver.join()
    deadline = time.time() + 20
    while alive(child) and time.time() < deadline:
        time.sleep(0.2)
    assert not alive(child)


def alive(pid: int) -> bool:
    """Whether `pid` runs (a zombie waiting for init to reap it does not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_ctrl_c_waits_for_the_write_in_progress():
    import signal

    from mobody.train import deferred_interrupt

    written = []
    # pytest started in the background by a non-interactive shell inherits SIGINT ignored
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt), deferred_interrupt():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.1)
            written.append("the whole file")  # still runs: the interrupt waits for the block
        assert written == ["the whole file"]
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        # a process told to ignore Ctrl-C still ignores it inside the block
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        with deferred_interrupt():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.1)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, inherited)


@pytest.mark.parametrize(
    "argv",
    [
        ["data", "make", HOPPER, "--preset", "smoke"],
        ["data", "import", "IN", "--task", HOPPER, "--domain", "target", "--name", "x"],
    ],
)
def test_an_unwritable_store_is_one_line(argv, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MOBODY_DATA", "/proc/mobody-store")
    argv = [str(odrl_file(tmp_path / "in.hdf5")) if a == "IN" else a for a in argv]
    assert main(argv) == 2
    assert "/proc/mobody-store" in one_line_error(capsys)


def test_unwritable_grid_and_report_outputs_are_one_line(tmp_path, data_dir, capsys):
    a_file = tmp_path / "a-file"
    a_file.write_text("mine")
    argv = ["bench", "run", "--algos", "td3bc", "--tasks", RUN_TASK, "--seeds", "0", "--preset", "smoke"]
    assert main([*argv, "--out", str(a_file)]) == 2
    one_line_error(capsys)
    assert a_file.read_text() == "mine"
    results = tmp_path / "results"
    (results / "records").mkdir(parents=True)
    record = {"cell": {"algo": "td3bc", "task": RUN_TASK, "seed": 0}, "final_score": 1.0, "last5_score": 1.0}
    record |= {
        "final_returns": [1.0],
        "steps": 10,
        "curve": [[0, 1.0], [10, 1.0]],
        "timings": {},
        "config": {},
    }
    (results / "records" / f"td3bc-{RUN_TASK}-s0.json").write_text(json.dumps(record))
    assert main(["bench", "report", str(results), "--out", str(tmp_path / "report")]) == 0  # a valid record
    capsys.readouterr()
    assert main(["bench", "report", str(results), "--out", "/proc/mobody-report"]) == 2
    assert "/proc/mobody-report" in one_line_error(capsys)


def test_resume_takes_preset_and_data_from_the_run_itself(tmp_path, data_dir, capsys):
    out = tmp_path / "run"
    fresh = ["train", "--algo", "td3bc", "--task", RUN_TASK, "--preset", "smoke", "--steps", "20"]
    assert main([*fresh, "--eval-every", "10", "--out", str(out)]) == 0
    (out / "result.json").unlink()
    made = sorted(p.name for p in data_dir.rglob("*.hdf5"))
    assert main(["train", "--resume", str(out)]) == 0  # no --preset, no --data: the run's own
    assert (out / "result.json").exists()
    assert sorted(p.name for p in data_dir.rglob("*.hdf5")) == made  # nothing else was built
    assert all("smoke-s0" in name for name in made)
    # options that --resume would ignore (the run's config.json decides) are refused, not dropped
    capsys.readouterr()
    assert main(["train", "--resume", str(out), "--steps", "50", "--td3bc.discount", "0.5"]) == 2
    assert "no --steps, --td3bc with it" in one_line_error(capsys)


def test_a_logger_without_its_package_is_refused_before_the_run_directory(tmp_path, data_dir, capsys):
    import importlib.util

    if importlib.util.find_spec("wandb") is not None:
        pytest.skip("wandb is installed")
    out = tmp_path / "run"
    argv = ["train", "--algo", "td3bc", "--task", RUN_TASK, "--preset", "smoke", "--steps", "20"]
    assert main([*argv, "--logger", "wandb", "--out", str(out)]) == 2
    assert "pip install 'mobody[wandb]'" in one_line_error(capsys)  # the extra, not eaten as markup
    assert not out.exists()


def _make_into_store(store_dir: str, queue) -> None:
    os.environ["MOBODY_DATA"] = store_dir
    sys_path_tests()
    from mobody.data.make import make_datasets
    from test_data_make import TASK, TINY

    made = make_datasets(TASK, preset="tiny", seed=0, config=TINY)
    queue.put((made.built, made.source.checksum(), made.target.checksum()))


def test_two_makes_into_one_store_build_once(data_dir):
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    workers = [context.Process(target=_make_into_store, args=(str(data_dir), queue)) for _ in range(2)]
    for worker in workers:
        worker.start()
    answers = [queue.get(timeout=600) for _ in workers]
    for worker in workers:
        worker.join()
    # each policy and dataset was trained or collected once, by one of them, and the other waited
    # for it and loaded it (usually one process builds all four; under load the other may take
    # the target's lock first and build those two); both end with the same datasets
    built = sorted(item for answer in answers for item in answer[0])
    assert built == sorted(["source policy", "source data", "target policy", "target data"])
    assert answers[0][1:] == answers[1][1:]


def test_a_checkpoint_of_another_state_layout_is_refused_and_kept(tmp_path):
    """Code whose state has other fields or shapes (here: other hidden sizes in config.json, as a
    version upgrade would have) does not treat the run's checkpoints as damage."""
    from mobody.train import Run

    config, train, data = run_inputs()
    finished = Run(tmp_path / "run", "td3bc", RUN_TASK, config, train, data).run()
    (finished.run_dir / "result.json").unlink()
    saved = json.loads((finished.run_dir / "config.json").read_text())
    saved["algo_config"]["hidden_dims"] = [8, 8]
    (finished.run_dir / "config.json").write_text(json.dumps(saved))
    with pytest.raises(MobodyError, match="another state layout"):
        Run.resume(finished.run_dir, data).run()
    assert sorted(p.name for p in (finished.run_dir / "checkpoints").iterdir()) == ["20", "30"]
    assert not (finished.run_dir / "corrupt-checkpoints").exists()


def test_when_no_checkpoint_restores_the_run_starts_over(tmp_path, capfd):
    import dataclasses

    from mobody.train import Run

    config, train, data = run_inputs()
    whole = Run(tmp_path / "whole", "td3bc", RUN_TASK, config, train, data).run()
    cut = Run(
        tmp_path / "cut", "td3bc", RUN_TASK, config, dataclasses.replace(train, keep_checkpoints=1), data
    )

    def stop_after_the_first_checkpoint(step, total, evaluation):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        cut.run(progress=stop_after_the_first_checkpoint)
    only = cut.run_dir / "checkpoints" / "10"
    for path in only.rglob("*"):
        if path.is_file():
            path.write_bytes(b"")
    # damaged: set aside, and the run starts over from step 0, exactly
    resumed = Run.resume(cut.run_dir, data).run()
    assert "training again from step 0" in capfd.readouterr().err
    assert metrics_lines(resumed.run_dir) == metrics_lines(whole.run_dir)
    assert any((cut.run_dir / "corrupt-checkpoints").iterdir())
