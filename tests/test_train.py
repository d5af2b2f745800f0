"""The training engine: scan == loop, determinism, resume equality, NaN guard, smoke runs."""

from __future__ import annotations

import dataclasses
import json
import shutil

import jax
import numpy as np
import pytest

from mobody.algos import bosa, iql, td3bc
from mobody.algos.base import Spec
from mobody.algos.registry import ALGORITHMS
from mobody.cli import main
from mobody.errors import MobodyError
from mobody.train import Run, TrainConfig, TrainingDiverged, buffers_from, make_chunk, make_step
from synthetic import synthetic

TASK = "hopper-gravity-2.0"  # obs 11, act 3
TINY = td3bc.Config(hidden_dims=(16, 16), source_batch=16, target_batch=16)


DATA = {"source": synthetic(400, 0), "target": synthetic(100, 1)}
FAST = TrainConfig(steps=30, eval_every=10, eval_episodes=1, final_eval_episodes=2)


def test_scanned_chunk_equals_step_by_step():
    spec = Spec(11, 3, 100)
    buffers = buffers_from(DATA)
    state = td3bc.init(TINY, spec, jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(5)
    chunked, _ = make_chunk(td3bc, TINY, spec, 4)(state, buffers, {}, key)
    step = jax.jit(make_step(td3bc, TINY, spec))
    looped = state
    for step_key in jax.random.split(key, 4):
        looped, _ = step(looped, buffers, step_key)
    for a, b in zip(jax.tree.leaves(chunked), jax.tree.leaves(looped), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def metrics_of(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_same_seed_gives_identical_metrics(tmp_path):
    a = Run(tmp_path / "a", "td3bc", TASK, TINY, FAST, DATA).run()
    b = Run(tmp_path / "b", "td3bc", TASK, TINY, FAST, DATA).run()
    assert metrics_of(a.run_dir) == metrics_of(b.run_dir)
    assert a.final_returns == b.final_returns
    c = Run(tmp_path / "c", "td3bc", TASK, TINY, dataclasses.replace(FAST, seed=1), DATA).run()
    assert metrics_of(c.run_dir) != metrics_of(a.run_dir)


RESUMED = {
    "iql": iql.Config(hidden_dims=(16, 16)),
    # per-row scores from a cached artifact, added to the source buffer by `setup` on every start
    "igdf": ALGORITHMS["igdf"].smoke(ALGORITHMS["igdf"].Config()),
    # two artifacts: per-row scores into the buffer (setup) and a frozen CVAE in the state (attach)
    "otdf": ALGORITHMS["otdf"].smoke(ALGORITHMS["otdf"].Config()),
    # the filter's kept rows replace the source buffer (setup), with per-row divergences
    "lodada": ALGORITHMS["lodada"].smoke(ALGORITHMS["lodada"].Config()),
    # a pretrained artifact attached to the state (restored from the checkpoint, then re-attached)
    "bosa": dataclasses.replace(
        bosa.smoke(bosa.Config()), cvae=dataclasses.replace(bosa.smoke(bosa.Config()).cvae, steps=20)
    ),
}


@pytest.mark.parametrize(
    "algo", ["iql", *(pytest.param(a, marks=pytest.mark.slow) for a in ("bosa", "igdf", "otdf", "lodada"))]
)
def test_resume_matches_an_uninterrupted_run(algo, tmp_path, monkeypatch):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    config = RESUMED[algo]
    whole = Run(tmp_path / "whole", algo, TASK, config, FAST, DATA).run()

    class Interrupt(Exception):
        pass

    def stop_after_20(step, total, evaluation):
        if step == 20:
            raise Interrupt

    interrupted = Run(tmp_path / "cut", algo, TASK, config, FAST, DATA)
    with pytest.raises(Interrupt):
        interrupted.run(progress=stop_after_20)
    assert not (tmp_path / "cut" / "result.json").exists()
    before = json.loads((tmp_path / "cut" / "timings.json").read_text())  # written with each checkpoint
    assert before["step"] == 20 and before["train_seconds"] > 0 and before["eval_seconds"] > 0
    seen = []
    resumed = Run.resume(tmp_path / "cut", DATA).run(
        progress=lambda step, total, e: seen.append((step, e.get("resumed", False)))
    )
    assert seen == [(20, True), (30, False)]  # the bar starts at the resumed step
    assert metrics_of(resumed.run_dir) == metrics_of(whole.run_dir)
    assert resumed.final_returns == whole.final_returns
    result = (tmp_path / "cut" / "result.json").read_text()
    timings = json.loads(result)["timings"]
    for name in ("train_seconds", "eval_seconds", "compile_seconds"):  # both sessions' seconds
        assert timings[name] > before[name], name
    seen.clear()
    again = Run.resume(tmp_path / "cut", DATA).run(progress=lambda step, total, e: seen.append(step))
    assert seen == [30]  # a finished run shows as finished, not as 0 of 30
    assert (tmp_path / "cut" / "result.json").read_text() == result  # not evaluated and written again
    assert again.final_returns == resumed.final_returns and again.evaluations == resumed.evaluations
    other = dataclasses.replace(FAST, eval_every=15)  # another run's config: its result is not this one's
    assert Run(tmp_path / "cut", algo, TASK, config, other, DATA).saved_result() is None
    # a temporary file a kill left behind (`atomic_path`) is the run's own: --overwrite may replace it
    from mobody.train import check_run_dir

    (tmp_path / "cut" / ".timings.json.k3x9.tmp").write_text("{")
    assert check_run_dir(tmp_path / "cut", overwrite=True)
    (tmp_path / "cut" / ".notes.txt.k3x9.tmp").write_text("mine")
    with pytest.raises(MobodyError, match="not a mobody run directory"):
        check_run_dir(tmp_path / "cut", overwrite=True)
    config = json.loads((tmp_path / "cut" / "config.json").read_text())
    assert config["data"]["source"]["checksum"] == DATA["source"].checksum()
    assert {"versions", "git_revision", "seed", "algo_config", "train"} <= set(config)


def test_resume_refuses_changed_data(tmp_path):
    Run(tmp_path / "r", "td3bc", TASK, TINY, dataclasses.replace(FAST, steps=10), DATA).run()
    with pytest.raises(Exception, match="changed"):
        Run.resume(tmp_path / "r", {"source": synthetic(400, 9), "target": DATA["target"]})


def test_nan_guard_names_the_last_good_checkpoint(tmp_path):
    broken = dataclasses.replace(TINY, critic_lr=1e38)  # Adam steps of 1e38 overflow float32
    with pytest.raises(TrainingDiverged, match="last good checkpoint: none") as info:
        Run(tmp_path / "nan", "td3bc", TASK, broken, FAST, DATA).run()
    assert "steps 1-10" in str(info.value)


def test_result_json(tmp_path):
    result = Run(tmp_path / "r", "td3bc", TASK, TINY, FAST, DATA).run()
    saved = json.loads((tmp_path / "r" / "result.json").read_text())
    assert saved["final_score"] == pytest.approx(result.final_score)
    assert len(saved["final_returns"]) == 2
    assert [m["step"] for m in metrics_of(result.run_dir)] == [0, 10, 20, 30]
    assert (
        saved["last5_score"]
        == pytest.approx(  # the step-0 evaluation is not one of training's
            np.mean([m["eval_score"] for m in metrics_of(result.run_dir)[1:][-5:]])
        )
    )
    assert {"train_seconds", "eval_seconds", "max_rss_mb"} <= set(saved["timings"])


# MOBODY end to end is also the grid test's cell and test_mobody's resume; REAG's, test_reag's
END_TO_END = [pytest.param(a, marks=pytest.mark.slow) if a in ("mobody", "reag") else a for a in ALGORITHMS]


@pytest.mark.parametrize("algo", END_TO_END)
def test_smoke_run_end_to_end(algo, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    out = tmp_path / algo
    assert main(["train", "--algo", algo, "--task", TASK, "--preset", "smoke", "--out", str(out)]) == 0
    assert "final normalized score" in capsys.readouterr().out
    assert (out / "result.json").exists() and (out / "config.json").exists()


def test_train_cli_errors(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    assert main(["train", "--task", TASK]) == 2
    assert main(["train", "--resume", str(tmp_path / "nowhere")]) == 2
    assert main(["train", "--algo", "td3bc", "--task", "hopper-gravity-9", "--preset", "smoke"]) == 2
    err = capsys.readouterr().err
    assert err.count("mobody: error:") == 3
    # the parser's refusal of an unknown algorithm: one line that lists the valid ones
    assert main(["train", "--algo", "nosuchalgo", "--task", TASK]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "nosuchalgo" in lines[0] and all(name in lines[0] for name in ALGORITHMS)


class CountingAlgo:
    """A toy algorithm: `update` counts steps, `periodic` records the step it ran at."""

    @staticmethod
    def draws(config):
        return {"source": ("source", 2)}

    @staticmethod
    def update(config, spec, state, batch, key):
        return {"step": state["step"] + 1, "runs": state["runs"], "n": state["n"]}, {
            "x": batch["source"]["rewards"]
        }

    @staticmethod
    def period(config):
        return config

    @staticmethod
    def step_count(state):
        return state["step"]

    @staticmethod
    def periodic(config, spec, state, buffers, models, key):
        runs = state["runs"].at[state["n"]].set(state["step"])
        return {"step": state["step"], "runs": runs, "n": state["n"] + 1}


@pytest.mark.parametrize("period", [5, 4, 10])
def test_periodic_phase_runs_before_every_period_start(period):
    import jax.numpy as jnp

    state = {"step": jnp.zeros((), jnp.int32), "runs": -jnp.ones(8, jnp.int32), "n": jnp.zeros((), jnp.int32)}
    buffers = buffers_from(DATA)
    spec = Spec(11, 3, 100)
    chunk = make_chunk(CountingAlgo, period, spec, 10)
    for start in range(2):
        state, _ = chunk(state, buffers, {}, jax.random.PRNGKey(start))
    expected = list(range(0, 20, period))
    assert np.asarray(state["runs"][: len(expected)]).tolist() == expected
    assert int(state["n"]) == len(expected) and int(state["step"]) == 20


@pytest.mark.parametrize("algo", ["mobody", "mopo", "bosa"])
def test_data_a_pretrained_model_cannot_train_on_is_refused_before_the_run_writes(tmp_path, algo):
    # 3 target rows leave no holdout for MOBODY's model; 3 pooled rows none for MOPO's; BOSA's
    # dynamics CVAE needs target rows with a next observation
    target = synthetic(3, 1)
    if algo == "bosa":
        target = dataclasses.replace(target, next_observation_missing=np.ones(3, bool))
    config = ALGORITHMS[algo].smoke(ALGORITHMS[algo].Config())
    datasets = {"source": synthetic(400, 0) if algo != "mopo" else synthetic(1, 0), "target": target}
    with pytest.raises(MobodyError, match="too few|no rows with a real next observation"):
        Run(tmp_path / "run", algo, TASK, config, FAST, datasets)
    assert not (tmp_path / "run").exists()
    # enough rows: constructing the run checks the same way and passes
    Run(
        tmp_path / "run", algo, TASK, config, FAST, {"source": synthetic(400, 0), "target": synthetic(100, 1)}
    )
    assert not (tmp_path / "run").exists()  # nothing is written before `run`


def test_overwrite_replaces_a_run_but_never_a_foreign_directory(tmp_path):
    from mobody.train import fresh_run_dir

    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "thesis.txt").write_text("mine")
    with pytest.raises(MobodyError, match="not a mobody run directory"):
        fresh_run_dir(notes, overwrite=True)
    assert (notes / "thesis.txt").read_text() == "mine"
    mixed = tmp_path / "mixed"
    (mixed / "checkpoints").mkdir(parents=True)
    (mixed / "config.json").write_text("{}")
    (mixed / "plot.png").write_text("mine")
    with pytest.raises(MobodyError, match="plot.png"):
        fresh_run_dir(mixed, overwrite=True)
    assert (mixed / "plot.png").exists() and (mixed / "config.json").exists()
    run = tmp_path / "run"
    (run / "checkpoints" / "100").mkdir(parents=True)
    for name in ("metrics.jsonl", "result.json"):
        (run / name).write_text("{}")
    (run / "config.json").write_text("{}")  # a config.json mobody did not write
    with pytest.raises(MobodyError, match="not a mobody run directory"):
        fresh_run_dir(run, overwrite=True)
    saved = {"algo": "td3bc", "task": TASK, "algo_config": {}, "train": {}}
    (run / "config.json").write_text(json.dumps(saved))
    with pytest.raises(MobodyError, match="--resume"):
        fresh_run_dir(run, overwrite=False)
    (run / "checkpoints" / "mine").mkdir()  # a user's files inside a run's own subdirectory
    (run / "checkpoints" / "mine" / "keep.txt").write_text("mine")
    (run / "tensorboard").mkdir()
    (run / "tensorboard" / "notes.md").write_text("mine")
    with pytest.raises(MobodyError, match="checkpoints/mine, tensorboard/notes.md"):
        fresh_run_dir(run, overwrite=True)
    assert (run / "checkpoints" / "mine" / "keep.txt").exists()
    assert (run / "tensorboard" / "notes.md").exists()
    shutil.rmtree(run / "checkpoints" / "mine")
    (run / "tensorboard" / "notes.md").rename(run / "tensorboard" / "events.out.tfevents.1.host")
    (run / "checkpoints" / "200.orbax-checkpoint-tmp-17").mkdir()
    assert fresh_run_dir(run, overwrite=True) == run and run.is_dir()
    assert [entry.name for entry in run.iterdir()] == [".lock"]  # only the (free) lock file stays


def test_source_domain_evaluation_is_logged_beside_the_target_one(tmp_path):
    train = dataclasses.replace(FAST, steps=10, source_eval=True)
    run = Run(tmp_path / "run", "td3bc", TASK, TINY, train, DATA).run()
    lines = metrics_of(run.run_dir)
    assert all({"eval_score", "source_eval_score", "source_eval_return"} <= set(line) for line in lines)
    # another domain, other dynamics: other returns (same policy, same seeds)
    assert lines[-1]["source_eval_return"] != lines[-1]["eval_return"]
    plain = Run(
        tmp_path / "plain", "td3bc", TASK, TINY, dataclasses.replace(train, source_eval=False), DATA
    ).run()
    assert "source_eval_score" not in metrics_of(plain.run_dir)[-1]
    assert metrics_of(plain.run_dir)[-1]["eval_score"] == lines[-1]["eval_score"]


@pytest.fixture(scope="module")
def adroit_store(tmp_path_factory):
    return tmp_path_factory.mktemp("adroit-store")


# every algorithm runs end to end above; on Adroit, td3bc in CI and the model-based ones by hand
ADROIT_ALGOS = ["td3bc", *(pytest.param(a, marks=pytest.mark.slow) for a in ("mobody", "mopo", "reag"))]


@pytest.mark.parametrize("algo", ADROIT_ALGOS)
def test_smoke_run_on_an_adroit_task(algo, adroit_store, tmp_path, monkeypatch, capsys):
    """200-step pen episodes that end when the pen drops: the model-based learners roll out with
    the pen's termination rule, REAG resolves its episode length to 200 (all 9 were run by hand)."""
    monkeypatch.setenv("MOBODY_DATA", str(adroit_store))
    out = tmp_path / algo
    argv = [
        "train",
        "--algo",
        algo,
        "--task",
        "pen-broken-joint-hard",
        "--preset",
        "smoke",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    assert "final normalized score" in capsys.readouterr().out
    saved = json.loads((out / "config.json").read_text())
    assert saved["task"] == "pen-broken-joint-hard"
    if algo == "reag":
        assert saved["algo_config"]["returns"]["episode_len"] == 200
    assert np.isfinite(json.loads((out / "result.json").read_text())["final_score"])


def test_options_given_keep_their_values_under_the_smoke_preset():
    from mobody.train import PRESETS

    smoke = PRESETS["smoke"]
    for name, algo in ALGORITHMS.items():  # nothing given: the algorithm's smoke config
        assert smoke.algo_config(algo, algo.Config()) == algo.smoke(algo.Config()), name
    mobody = ALGORITHMS["mobody"]
    default = mobody.Config()
    given = dataclasses.replace(
        default, penalty=7.0, dynamics=dataclasses.replace(default.dynamics, max_epochs=3, batch_size=64)
    )
    shrunk = mobody.smoke(default)
    config = smoke.algo_config(mobody, given)
    assert (config.penalty, config.dynamics.max_epochs, config.dynamics.batch_size) == (7.0, 3, 64)
    assert shrunk.dynamics.max_epochs != 3 and shrunk.dynamics.batch_size != 64  # the smoke values lost
    # everything not given is the smoke config's: tiny networks, the smoke schedule
    expected = dataclasses.replace(
        shrunk, penalty=7.0, dynamics=dataclasses.replace(shrunk.dynamics, max_epochs=3, batch_size=64)
    )
    assert config == expected and config.dynamics.encoder_hidden != default.dynamics.encoder_hidden
    algo = ALGORITHMS["td3bc"]  # the protocol's default smoke hook
    hidden = smoke.algo_config(algo, dataclasses.replace(td3bc.Config(), hidden_dims=(64, 64)))
    assert hidden.hidden_dims == (64, 64) and algo.smoke(td3bc.Config()).hidden_dims != (64, 64)
