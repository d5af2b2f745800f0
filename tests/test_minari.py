"""Gymnasium and Minari conventions: serialisable task specs, Minari datasets in and out."""

from __future__ import annotations

import pickle

import gymnasium
import numpy as np
import pytest

from mobody import envs
from mobody.cli import main
from mobody.data import load_hdf5

TASK = "hopper-gravity-2.0"


@pytest.mark.parametrize("task", [TASK, "ant-friction-0.5", "walker2d-kinematic-footjnt-hard"])
def test_a_task_spec_serialises_and_makes_the_same_env(task):
    env = envs.make(task, "source")
    text = env.spec.to_json()
    again = gymnasium.make(gymnasium.envs.registration.EnvSpec.from_json(text))
    assert np.array_equal(env.reset(seed=4)[0], again.reset(seed=4)[0])
    action = env.action_space.sample()
    assert np.array_equal(env.step(action)[0], again.step(action)[0])
    assert pickle.loads(pickle.dumps(env.spec)) == env.spec
    assert again.spec.kwargs["domain"] == "source"


def test_a_dataset_recorded_with_minari_imports_back_exactly(tmp_path, monkeypatch):
    minari = pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    collector = minari.DataCollector(envs.make(TASK))
    rng = np.random.default_rng(0)
    recorded = []  # (obs, action, reward, next obs, terminated, truncated) as the env gave them
    for episode in range(3):
        obs, _ = collector.reset(seed=episode)
        for _ in range(1000 if episode < 2 else 7):  # the last episode is cut by hand
            action = rng.uniform(-1, 1, 3).astype(np.float32)
            next_obs, reward, terminated, truncated, _ = collector.step(action)
            recorded.append((obs, action, reward, next_obs, terminated, truncated))
            obs = next_obs
            if terminated or truncated:
                break
    with pytest.warns(UserWarning):  # Minari's advice to give an author and a description
        collector.create_dataset("mobody/hopper-gravity-random-v0", algorithm_name="random")
    argv = ["data", "import", "--minari", "mobody/hopper-gravity-random-v0", "--task", TASK]
    assert main(argv + ["--domain", "target", "--name", "recorded"]) == 0
    task = envs.get_task(TASK)
    from mobody.data import store

    data = load_hdf5(store.dataset_path(task.name, task.robot, "target", "recorded"), "auto")
    assert len(data) == len(recorded)
    np.testing.assert_array_equal(data.observations, np.array([r[0] for r in recorded], np.float32))
    np.testing.assert_array_equal(data.actions, np.array([r[1] for r in recorded]))
    np.testing.assert_allclose(data.rewards, [r[2] for r in recorded], rtol=1e-6)
    np.testing.assert_array_equal(data.next_observations, np.array([r[3] for r in recorded], np.float32))
    np.testing.assert_array_equal(data.terminals, [r[4] for r in recorded])
    ends = np.flatnonzero(data.terminals | data.timeouts)
    assert len(ends) == 3 and ends[-1] == len(data) - 1  # the cut episode ends as a timeout
    assert data.metadata["minari_id"] == "mobody/hopper-gravity-random-v0"


def test_a_store_dataset_exports_to_minari_and_back(tmp_path, monkeypatch, capsys):
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    task = "hopper-gravity-0.5"
    assert main(["data", "make", task, "--preset", "smoke"]) == 0
    export = ["data", "export", "smoke-s0", "--task", task, "--domain", "source"]
    assert main(export + ["--minari", "mobody/hopper-smoke-v0"]) == 0
    assert main(export + ["--minari", "mobody/hopper-smoke-v0"]) == 2  # never over an existing one
    for bad in ("bad id-v0", "../../outside-v0", "mobody/a.b-v0", "mobody/no-version"):
        assert main(export + ["--minari", bad]) == 2
    assert sorted(p.name for p in (tmp_path / "minari").iterdir()) == ["mobody"]  # nothing made for them
    assert not (tmp_path / "outside-v0").exists()
    back = ["data", "import", "--minari", "mobody/hopper-smoke-v0", "--task", task, "--domain", "source"]
    assert main(back + ["--name", "round-trip"]) == 0
    assert main(back + ["--name", "round-trip"]) == 2  # an existing entry needs --force
    assert main(back + ["--name", "round-trip", "--force"]) == 0
    assert main(["data", "import", "--task", task, "--domain", "source"]) == 2  # no file, no id
    wrong = ["data", "import", "--minari", "mobody/hopper-smoke-v0", "--name", "wrong"]
    assert main([*wrong, "--task", task, "--domain", "target"]) == 2  # its env spec says source
    assert main([*wrong, "--task", "walker2d-gravity-2.0", "--domain", "source"]) == 2  # another robot
    assert (
        main([*wrong, "--task", "hopper-friction-0.5", "--domain", "source"]) == 0
    )  # source data: any hopper task
    err = capsys.readouterr().err
    assert "exists: choose another id" in err and "pass --force" in err and "one of them" in err
    assert err.count("(its env spec), not") == 2  # the target, and the walker2d task
    from mobody.data import store

    spec = envs.get_task(task)
    made = load_hdf5(store.dataset_path(spec.name, spec.robot, "source", "smoke-s0"), "auto")
    again = load_hdf5(store.dataset_path(spec.name, spec.robot, "source", "round-trip"), "auto")
    for name, array in made.arrays().items():
        np.testing.assert_array_equal(getattr(again, name), array, err_msg=name)
