"""A user's files are never lost or changed, and every input is checked for what it becomes
(issue 36): removals checked at every depth, locks and writes that never follow a link, the
models' private directory, numbers against float32/int32 and the data, parser refusals on one
line, resumed files checked before any work."""

from __future__ import annotations

import dataclasses
import json
import os
import stat
from pathlib import Path

import numpy as np
import pytest

from mobody.cli import main, parser_message
from mobody.errors import MobodyError
from mobody.locks import exclusive_lock, open_append, waiting_lock
from synthetic import synthetic

TASK = "hopper-gravity-2.0"  # obs 11, act 3


RUN_CONFIG = {"algo": "td3bc", "task": TASK, "algo_config": {}, "train": {}}


def fake_run(root, with_wandb: bool = False):
    """A run directory as mobody writes it: config.json, metrics, orbax's checkpoint layout."""
    (root / "checkpoints" / "10" / "default" / "ocdbt.process_0" / "d").mkdir(parents=True)
    (root / "config.json").write_text(json.dumps(RUN_CONFIG))
    (root / "metrics.jsonl").write_text('{"step": 0}\n')
    step = root / "checkpoints" / "10"
    (step / "_CHECKPOINT_METADATA").write_text("{}")
    (step / "default" / "manifest.ocdbt").write_text("x")
    (step / "default" / "ocdbt.process_0" / "d" / "0bedd1b279f79e40d37a8e8a43fbfed7").write_text("x")
    (root / "corrupt-checkpoints" / "5-1700000000" / "default").mkdir(parents=True)
    (root / "corrupt-checkpoints" / "5-1700000000" / "default" / "_METADATA").write_text("x")
    if with_wandb:
        from mobody.train.owned import record

        (root / "wandb" / "run-1" / "files").mkdir(parents=True)
        (root / "wandb" / "run-1" / "files" / "config.yaml").write_text("x")
        (root / "wandb" / "latest-run").symlink_to("run-1")
        record(root, "wandb")
    return root


@pytest.mark.parametrize(
    "foreign",
    [
        "checkpoints/10/mine.txt",  # a user's file inside a checkpoint
        "checkpoints/10/default/ocdbt.process_0/d/notes.md",  # ... at the deepest level
        "corrupt-checkpoints/5-1700000000/default/keep.txt",
        "wandb/run-1/files/thesis.tex",  # in W&B's directory, not in mobody's record of it
        "wandb/mine/data.csv",
    ],
)
def test_overwrite_refuses_a_foreign_file_at_any_depth_and_removes_nothing(foreign, tmp_path):
    from mobody.train import fresh_run_dir

    run = fake_run(tmp_path / "run", with_wandb=True)
    (run / foreign).parent.mkdir(parents=True, exist_ok=True)
    (run / foreign).write_text("mine")
    before = sorted(str(p) for p in run.rglob("*"))
    with pytest.raises(MobodyError, match=foreign.split("/")[0]) as refused:
        fresh_run_dir(run, overwrite=True)
    assert (run / foreign).read_text() == "mine"
    after = sorted(str(p) for p in run.rglob("*") if p.name != ".lock")
    assert after == [b for b in before if ".lock" not in b]
    first = foreign if "wandb/mine" not in foreign else "wandb/mine"
    assert first in str(refused.value)


def test_overwrite_removes_a_whole_run_and_never_follows_a_link(tmp_path):
    from mobody.train import fresh_run_dir
    from mobody.train.owned import survey

    run = fake_run(tmp_path / "run", with_wandb=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "precious.txt").write_text("mine")
    (run / "checkpoints" / "10" / "default" / "d").symlink_to(elsewhere)  # a link where orbax makes a dir
    with pytest.raises(MobodyError, match="checkpoints/10/default/d"):
        fresh_run_dir(run, overwrite=True)
    (run / "checkpoints" / "10" / "default" / "d").unlink()
    assert survey(run)[0] == []
    assert fresh_run_dir(run, overwrite=True) == run
    assert [p.name for p in run.iterdir()] == [".lock"]  # the W&B files it recorded went too
    assert (elsewhere / "precious.txt").read_text() == "mine"


def test_a_name_of_the_wrong_kind_is_foreign(tmp_path):
    from mobody.train.owned import survey

    run = fake_run(tmp_path / "run")
    (run / "result.json").mkdir()  # a directory where a run writes a file
    (run / "checkpoints" / "10" / "default" / "_sharding").mkdir()
    (run / "tensorboard").write_text("a file where a run makes a directory")
    assert survey(run)[0] == ["checkpoints/10/default/_sharding", "result.json", "tensorboard"]


@pytest.mark.parametrize("make_lock", [exclusive_lock, waiting_lock])
def test_a_lock_that_is_a_link_is_refused_and_its_target_untouched(make_lock, tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("a user's file\n")
    lock = tmp_path / "store" / ".source-x.hdf5.lock"
    lock.parent.mkdir()
    lock.symlink_to(victim)
    with pytest.raises(MobodyError, match="symbolic link"), make_lock(lock, "x"):
        pass
    os.link(victim, tmp_path / "store" / ".hard.lock")
    with pytest.raises(MobodyError, match="hard link"), make_lock(tmp_path / "store" / ".hard.lock", "x"):
        pass
    notes = tmp_path / "store" / ".notes.lock"
    notes.write_text("my notes about locks\n")
    with pytest.raises(MobodyError, match="not a mobody lock"), make_lock(notes, "x"):
        pass
    assert victim.read_text() == "a user's file\n"
    assert (tmp_path / "store" / ".notes.lock").read_text() == "my notes about locks\n"


def test_a_lock_is_written_over_never_truncated(tmp_path):
    lock = tmp_path / ".lock"
    lock.write_text("9" * 20 + "\n")  # an older holder's pid, padded
    with exclusive_lock(lock, "x"):
        text = lock.read_text()
        assert text.split() == [str(os.getpid())] and len(text) == 21
    with exclusive_lock(tmp_path / "fresh.lock", "x"):  # a new lock holds the pid
        assert (tmp_path / "fresh.lock").read_text().strip() == str(os.getpid())


def test_appends_never_follow_a_link(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("mine\n")
    (tmp_path / "metrics.jsonl").symlink_to(victim)
    with pytest.raises(MobodyError, match="symbolic link"):
        open_append(tmp_path / "metrics.jsonl")
    assert victim.read_text() == "mine\n"
    with open_append(tmp_path / "log.txt") as f:
        f.write("a\n")
    with open_append(tmp_path / "log.txt") as f:
        f.write("b\n")
    assert (tmp_path / "log.txt").read_text() == "a\nb\n"


def test_models_live_in_a_private_directory_checked_by_content(tmp_path, monkeypatch):
    from mobody.envs.registry import model_xml, private_dir, xml_path

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    path = xml_path(TASK)
    directory = private_dir()
    assert os.path.dirname(path) == directory == str(tmp_path / "cache" / "mobody-xml")
    assert stat.S_IMODE(os.stat(directory).st_mode) == 0o700
    read = lambda p: Path(p).read_text()  # noqa: E731
    assert read(path) == model_xml(TASK)
    Path(path).write_text("<mujoco model='planted'/>")  # planted: another robot under the model's name
    assert read(xml_path(TASK)) == model_xml(TASK)
    victim = tmp_path / "victim.xml"
    victim.write_text("mine")
    os.unlink(path)
    os.symlink(victim, path)  # a link at the model's name: replaced, never followed or written through
    assert read(xml_path(TASK)) == model_xml(TASK) and not os.path.islink(path)
    assert victim.read_text() == "mine"
    os.chmod(directory, 0o777)
    xml_path(TASK)
    assert stat.S_IMODE(os.stat(directory).st_mode) == 0o700  # made private again before use
    other = tmp_path / "other"
    (other / "elsewhere").mkdir(parents=True)
    (other / "mobody-xml").symlink_to(other / "elsewhere")  # not a directory of its own
    monkeypatch.setenv("XDG_CACHE_HOME", str(other))
    with pytest.raises(MobodyError, match="not a directory of this user"):
        xml_path(TASK)
    assert list((other / "elsewhere").iterdir()) == []


@pytest.mark.parametrize(
    ("value", "problem"),
    [(1e300, "float32"), (-1e39, "float32"), (1e-300, "rounds to 0"), (float("nan"), "finite"),
     (2**31, "int32"), (-(2**40), "int32"), (3.0e38, None), (0.0, None), (2**31 - 1, None)],
)  # fmt: skip
def test_numbers_are_checked_for_what_they_become(value, problem):
    from mobody.checks import number_problem

    found = number_problem(value)
    assert (found is None) if problem is None else (problem in found)


def test_configs_refuse_what_float32_or_a_run_cannot_hold():
    from mobody.algos import iql, td3bc
    from mobody.train import TrainConfig

    for make in (
        lambda: td3bc.Config(actor_lr=1e300),
        lambda: iql.Config(critic_lr=1e-320),
        lambda: td3bc.Config(hidden_dims=(32, 10**6)),
        lambda: TrainConfig(steps=2 * 10**9),
        lambda: TrainConfig(eval_episodes=10**6),
    ):
        with pytest.raises(MobodyError):
            make()
    assert TrainConfig(steps=10**9).steps == 10**9


def test_batches_are_checked_against_the_rows_they_draw_from():
    from mobody.algos import td3bc
    from mobody.train.datasets import check_batches

    data = {"source": synthetic(400, 0), "target": synthetic(100, 1)}
    check_batches(td3bc.draws(td3bc.Config(source_batch=256, target_batch=256)), data)
    with pytest.raises(MobodyError, match="source batch of 100,000,000"):
        check_batches(td3bc.draws(td3bc.Config(source_batch=10**8)), data)
    with pytest.raises(MobodyError, match="1 row"):
        check_batches(td3bc.draws(td3bc.Config()), data | {"target": data["target"].first(1)})


@pytest.mark.parametrize("text", ["1,,2", "1,2,", ",1", " , "])
def test_an_empty_list_item_is_refused(text):
    from mobody.bench.grid import parse_names, parse_sweeps

    with pytest.raises(MobodyError, match="empty"):
        parse_names(text, "seeds")
    with pytest.raises(MobodyError, match="empty"):
        parse_sweeps((f"td3bc.bc-weight={text}",), ["td3bc"])


def test_a_store_that_is_not_a_directory_is_refused(tmp_path, monkeypatch, capsys):
    from mobody.data.store import data_dir

    (tmp_path / "afile").write_text("mine")
    for value in (str(tmp_path / "afile"), "", str(tmp_path / "dangling")):
        if value.endswith("dangling"):
            (tmp_path / "dangling").symlink_to(tmp_path / "nothing")
        monkeypatch.setenv("MOBODY_DATA", value)
        with pytest.raises(MobodyError, match="MOBODY_DATA"):
            data_dir()
        assert main(["data", "list"]) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert (tmp_path / "afile").read_text() == "mine"


def test_a_results_directory_of_a_users_is_refused(tmp_path):
    from mobody.bench.results import check_results_dir

    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "paper.tex").write_text("mine")
    with pytest.raises(MobodyError, match="paper.tex.*choose another --out"):
        check_results_dir(tmp_path / "mine")
    # the message names what the user gave it as (`bench models DIR`, `bench merge FROM INTO`)
    with pytest.raises(MobodyError, match="choose another DIR"):
        check_results_dir(tmp_path / "mine", given_as="DIR")
    with pytest.raises(MobodyError, match="a file, not a results directory: choose another FROM"):
        check_results_dir(tmp_path / "mine" / "paper.tex", given_as="FROM")
    (tmp_path / "runs-only" / "runs").mkdir(parents=True)  # a grid's name but no grid.json: not ours
    with pytest.raises(MobodyError, match="not a mobody results directory"):
        check_results_dir(tmp_path / "runs-only")
    for ours in ("empty", "grid"):
        (tmp_path / ours).mkdir()
    for name in ("grid.json", ".lock"):
        (tmp_path / "grid" / name).write_text("{}")
    (tmp_path / "grid" / "runs").mkdir()
    check_results_dir(tmp_path / "empty")
    check_results_dir(tmp_path / "grid")
    check_results_dir(tmp_path / "new")


BOX = """\
╭─ Invalid choice ─────────────────────────────────────╮
│ invalid choice 'x' for argument '--algo'. Expected   │
│ one of ('td3bc', 'iql').                             │
│ ──────────────────────────────────────────────────── │
│ For full helptext, run mobody train --help           │
╰──────────────────────────────────────────────────────╯
"""


def test_a_parser_box_becomes_one_line():
    assert parser_message(BOX) == (
        "invalid choice 'x' for argument '--algo'. Expected one of ('td3bc', 'iql'). (see mobody --help)"
    )
    assert "\n" not in parser_message("╭─ Missing subcommand ─╮\n│ Expected one of {a, b}. │\n╰─╯\n")
    assert parser_message("╭─ Missing subcommand ─╮\n│ Expected one of {a, b}. │\n╰─╯\n").startswith(
        "missing subcommand: Expected one of {a, b}."
    )


@pytest.mark.parametrize(
    ("argv", "said"),
    [
        (["train", "--algo", "bogus"], "td3bc"),  # an unknown choice lists the valid ones
        (["train", "--no-such-option", "1"], "--no-such-option"),
        (["train", "--steps", "abc"], "--steps"),
        (["train", "--seed", "nan"], "--seed"),
        ([], "envs"),
        (["bogus"], "bogus"),
        (["train", "--algo", "mobody", "--mobody.dynamics-variant", "bogus"], "no_cycle"),
        (["train", "--steps", "99999999999999999999999"], "int32"),
        (["train", "--algo", "td3bc", "--task", TASK, "--td3bc.actor-lr", "1e300"], "float32"),
        (["train", "--algo", "td3bc", "--task", TASK, "--iql.actor-lr", "0.1"], "--iql.actor-lr"),
        (["train", "--algo", "td3bc", "--task", TASK, "--mobody.dynamics.max-epochs", "3"], "--mobody"),
        (["demo", "--workers", "0"], "--workers"),
        (["data", "make", TASK, "--preset", "smoke", "--source-size", "5000000000"], "--source-size"),
        (["bench", "speed", "--algo", "td3bc", "--steps", "99999999999"], "--steps"),
        (["bench", "run", "--algos", "td3bc", "--tasks", TASK, "--sweep", "td3bc.bc-weight=1,,2"], "empty"),
    ],
)
def test_every_refusal_is_one_line_exit_2_and_writes_nothing(argv, said, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mobody: error:") and said in lines[0], captured.err
    assert "Traceback" not in captured.err + captured.out
    assert list(tmp_path.iterdir()) == []


def test_help_still_prints(capsys):
    with pytest.raises(SystemExit) as done:
        main(["train", "--help"])
    assert done.value.code in (0, None) and "--td3bc.actor-lr" in capsys.readouterr().out


def test_a_resumed_run_is_checked_before_any_work(tmp_path):
    """A damaged metrics line, a checkpoints/ that is a file: refused by `Run.resume`, before the
    lock is taken or anything compiles."""
    from mobody.algos import td3bc
    from mobody.train import Run, TrainConfig

    data = {"source": synthetic(400, 0), "target": synthetic(100, 1)}
    tiny = td3bc.Config(hidden_dims=(16, 16), source_batch=16, target_batch=16)
    train = TrainConfig(steps=10, eval_every=10, eval_episodes=1, final_eval_episodes=1)
    run = Run(tmp_path / "run", "td3bc", TASK, tiny, train, data)
    run.create()
    (tmp_path / "run" / ".lock").write_text("12345")
    (tmp_path / "run" / "metrics.jsonl").write_text('{damaged\n{"step": 0}\n')
    with pytest.raises(MobodyError, match="line 1 is damaged"):
        Run.resume(tmp_path / "run", data)
    assert (tmp_path / "run" / ".lock").read_text() == "12345"  # the lock was not taken
    (tmp_path / "run" / "metrics.jsonl").write_text('{"step": 0}\n')
    (tmp_path / "run" / "checkpoints").write_text("not checkpoints")
    with pytest.raises(MobodyError, match="not a directory of checkpoints"):
        Run.resume(tmp_path / "run", data)


def test_an_out_of_memory_start_removes_what_it_wrote(tmp_path, monkeypatch):
    from mobody.algos import td3bc
    from mobody.train import Run, TrainConfig
    from mobody.train import run as run_module

    data = {"source": synthetic(400, 0), "target": synthetic(100, 1)}
    tiny = td3bc.Config(hidden_dims=(16, 16), source_batch=16, target_batch=16)
    train = TrainConfig(steps=10, eval_every=10, eval_episodes=1, final_eval_episodes=1)

    def exhausted(self, progress):
        self.create()
        (self.run_dir / "metrics.jsonl").write_text('{"step": 0}\n')
        raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 40.0GiB")

    monkeypatch.setattr(run_module.Run, "_run", exhausted)
    with pytest.raises(MobodyError, match="does not fit in memory"):
        Run(tmp_path / "new", "td3bc", TASK, tiny, train, data).run()
    assert not (tmp_path / "new").exists()
    (tmp_path / "mine").mkdir()  # a directory the user made: emptied of mobody's files, kept
    with pytest.raises(MobodyError, match="does not fit in memory"):
        Run(tmp_path / "mine", "td3bc", TASK, tiny, train, data).run()
    assert (tmp_path / "mine").is_dir() and list((tmp_path / "mine").iterdir()) == []


def test_data_values_beyond_what_training_can_square_are_refused():
    from mobody.data.validate import DatasetError, validate

    good = synthetic(50, 0)
    validate(good, TASK)
    for field, value in (("observations", 1e30), ("rewards", -1e20), ("next_observations", 2e6)):
        bad = dataclasses.replace(good, **{field: getattr(good, field).copy()})
        getattr(bad, field).reshape(-1)[7] = np.float32(value)
        with pytest.raises(DatasetError, match=field):
            validate(bad, TASK)


def test_a_configuration_that_cannot_fit_in_memory_is_refused_before_anything_is_written(tmp_path):
    from mobody.algos import td3bc
    from mobody.algos.base import Spec
    from mobody.train import Run, TrainConfig
    from mobody.train.memory import available_bytes, check_fits, lower_bound_bytes

    spec = Spec(11, 3, 10, TASK)
    small, huge = td3bc.Config(), td3bc.Config(hidden_dims=(60_000, 60_000))
    assert lower_bound_bytes(td3bc, huge, spec) > 100 * lower_bound_bytes(td3bc, small, spec)
    check_fits(td3bc, small, spec, "td3bc")
    if lower_bound_bytes(td3bc, huge, spec) <= (available_bytes() or 0):
        pytest.skip("a device with more than 160 GiB")
    data = {"source": synthetic(400, 0), "target": synthetic(100, 1)}
    train = TrainConfig(steps=10, eval_every=10, eval_episodes=1, final_eval_episodes=1)
    with pytest.raises(MobodyError, match="GiB"):
        Run(tmp_path / "run", "td3bc", TASK, huge, train, data)
    assert not (tmp_path / "run").exists()
