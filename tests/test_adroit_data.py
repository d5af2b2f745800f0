"""Adroit data: D4RL `pen-/door-*-v0` and ODRL Adroit files, and Minari recordings, imported exactly."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from mobody import envs
from mobody.cli import main
from mobody.data import DatasetError, load_hdf5, store

PEN = "pen-broken-joint-hard"  # obs 45, act 24; D4RL pen-v0 files: 100-step episodes
DOOR = "door-shrink-finger-medium"  # obs 39, act 28; D4RL door-v0 files: 200-step episodes
PEN_DIMS, DOOR_DIMS = (45, 24), (39, 28)


@pytest.fixture
def data_dir(tmp_path, monkeypatch):
    path = tmp_path / "store"
    monkeypatch.setenv("MOBODY_DATA", str(path))
    return path


def adroit_rows(n: int, obs_dim: int, act_dim: int) -> dict[str, np.ndarray]:
    """`n` rows as D4RL's Adroit files store them (float64, bool flags); row i's observation is
    all i + column / 100, so every row is distinct and a pairing error shows."""
    obs = np.arange(n, dtype=np.float64)[:, None] + np.arange(obs_dim) / 100
    actions = np.linspace(-1, 1, n * act_dim).reshape(n, act_dim)
    return {
        "observations": obs,
        "actions": actions,
        "rewards": np.arange(n, dtype=np.float64),
        "terminals": np.zeros(n, bool),
    }


def write_adroit(path, arrays: dict[str, np.ndarray], robot: str) -> str:
    """The root arrays plus the extra groups D4RL's Adroit files carry (never read on import)."""
    n = len(arrays["observations"])
    with h5py.File(path, "w") as f:
        for name, array in arrays.items():
            f.create_dataset(name, data=array)
        f["infos/qpos"] = np.ones((n, 30))
        f["infos/qvel"] = np.ones((n, 30))
        if robot == "pen":
            f["infos/desired_orien"] = np.ones((n, 4))
        else:
            f["infos/door_body_pos"] = np.ones((n, 3))
        f["metadata/algorithm"] = "human"
        f["metadata/policy/fc0/weight"] = np.zeros((2, 2))
        f.attrs["description"] = "a hand-made Adroit file"
    return str(path)


def flagged(mask: np.ndarray) -> list[int]:
    return np.flatnonzero(mask).tolist()


def assert_rows(dataset, obs: np.ndarray, kept: list[int], next_rows: list[int]) -> None:
    """Transitions are the file's rows `kept`, each followed by the file's row in `next_rows`."""
    np.testing.assert_array_equal(dataset.observations, obs[kept].astype(np.float32))
    np.testing.assert_array_equal(dataset.next_observations, obs[next_rows].astype(np.float32))


def test_pen_file_without_timeouts_infers_100_step_episodes(tmp_path):
    arrays = adroit_rows(250, *PEN_DIMS)
    path = write_adroit(tmp_path / "pen-expert-v0.hdf5", arrays, "pen")
    dataset = load_hdf5(path, task=PEN, domain="source")

    # rows 99 and 199 end their 100-step episodes: no next observation in the file, so they are
    # dropped and rows 98 and 198 end the episodes as timeouts; the file stops mid-episode after
    # row 249, which is dropped the same way (row 248 ends as a timeout)
    kept = [*range(0, 99), *range(100, 199), *range(200, 249)]
    assert len(dataset) == 247
    assert_rows(dataset, arrays["observations"], kept, [row + 1 for row in kept])
    np.testing.assert_array_equal(dataset.actions, arrays["actions"][kept].astype(np.float32))
    np.testing.assert_array_equal(dataset.rewards, kept)
    assert flagged(dataset.timeouts) == [98, 197, 246]
    assert not dataset.terminals.any() and not dataset.next_observation_missing.any()
    report = dataset.metadata["import"]
    assert report["layout"] == "odrl" and report["rows_in_file"] == 250 and report["transitions"] == 247
    assert report["timeouts_inferred"] is True and report["inferred_timeouts"] == 2
    assert report["max_episode_steps"] == 100
    assert report["dropped"] == {"timeout_without_next_obs": 2, "file_end": 1}
    assert report["ends_mid_episode"] is True
    assert dataset.metadata["task"] == PEN and dataset.metadata["domain"] == "source"

    # without a task the locomotion default (1000) applies: no end inside these 250 rows
    untasked = load_hdf5(path)
    assert untasked.metadata["import"]["max_episode_steps"] == 1000
    assert len(untasked) == 249 and flagged(untasked.timeouts) == [248]


def test_pen_file_with_timeouts_keeps_variable_episodes_and_the_pen_drop(tmp_path):
    arrays = adroit_rows(180, *PEN_DIMS)
    # human demos: rows 0-36 (timeout at 36), 37-49 (the pen is dropped at 49: terminal),
    # 50-179 (130 rows, longer than 100: the timeouts key is followed, nothing is inferred)
    arrays["timeouts"] = np.zeros(180, bool)
    arrays["timeouts"][[36, 179]] = True
    arrays["terminals"][49] = True
    arrays["rewards"][49] = -5.0
    obs = arrays["observations"]
    dataset = load_hdf5(write_adroit(tmp_path / "pen-human-v0.hdf5", arrays, "pen"), task=PEN)

    kept = [*range(0, 36), *range(37, 50), *range(50, 179)]
    next_rows = [row + 1 for row in kept]
    next_rows[kept.index(49)] = 49  # a terminal row's next observation is not in the file
    assert len(dataset) == 178
    assert_rows(dataset, obs, kept, next_rows)
    np.testing.assert_array_equal(dataset.rewards, arrays["rewards"][kept].astype(np.float32))
    assert flagged(dataset.terminals) == [48] and dataset.rewards[48] == -5.0  # row 49
    assert flagged(dataset.next_observation_missing) == [48]
    assert flagged(dataset.timeouts) == [35, 177]  # rows 35 and 178
    report = dataset.metadata["import"]
    assert report["timeouts_inferred"] is False and report["inferred_timeouts"] == 0
    assert report["max_episode_steps"] is None
    assert report["dropped"] == {"timeout_without_next_obs": 2, "file_end": 0}
    assert report["terminal_without_next_obs"] == 1 and report["ends_mid_episode"] is False


def test_door_file_with_infos_groups_infers_200_step_episodes(tmp_path):
    arrays = adroit_rows(450, *DOOR_DIMS)
    arrays["rewards"] = arrays["rewards"][:, None]  # ODRL files may store (N, 1)
    path = write_adroit(tmp_path / "door_shrink_finger_medium_medium.hdf5", arrays, "door")
    dataset = load_hdf5(path, task=DOOR, domain="target")

    kept = [*range(0, 199), *range(200, 399), *range(400, 449)]
    assert len(dataset) == 447 and dataset.obs_dim == 39 and dataset.act_dim == 28
    assert_rows(dataset, arrays["observations"], kept, [row + 1 for row in kept])
    np.testing.assert_array_equal(dataset.rewards, kept)
    assert flagged(dataset.timeouts) == [198, 397, 446]
    assert not dataset.terminals.any()
    report = dataset.metadata["import"]
    assert report["max_episode_steps"] == 200 and report["inferred_timeouts"] == 2
    assert report["dropped"] == {"timeout_without_next_obs": 2, "file_end": 1}


def test_an_explicit_max_episode_steps_wins_over_the_task_default(tmp_path):
    arrays = adroit_rows(250, *PEN_DIMS)
    path = write_adroit(tmp_path / "pen.hdf5", arrays, "pen")

    dataset = load_hdf5(path, task=PEN, max_episode_steps=50)
    # ends at rows 49, 99, ..., 249: the last row ends an episode, so nothing is lost to the file end
    kept = [row for row in range(250) if row % 50 != 49]
    assert len(dataset) == 245
    assert_rows(dataset, arrays["observations"], kept, [row + 1 for row in kept])
    assert flagged(dataset.timeouts) == [48, 97, 146, 195, 244]
    report = dataset.metadata["import"]
    assert report["max_episode_steps"] == 50 and report["inferred_timeouts"] == 5
    assert report["dropped"] == {"timeout_without_next_obs": 5, "file_end": 0}
    assert report["ends_mid_episode"] is False

    longer = load_hdf5(path, task=PEN, max_episode_steps=1000)
    assert longer.metadata["import"]["max_episode_steps"] == 1000 and len(longer) == 249
    for bad in (0, -3):
        with pytest.raises(DatasetError, match=f"max_episode_steps must be at least 1, not {bad}"):
            load_hdf5(path, task=PEN, max_episode_steps=bad)


@pytest.mark.parametrize(
    ("dims", "task", "expected"),
    [
        (DOOR_DIMS, PEN, "'observations' has 39 columns, task pen-broken-joint-hard expects 45"),
        (PEN_DIMS, DOOR, "'observations' has 45 columns, task door-shrink-finger-medium expects 39"),
        ((45, 28), PEN, "'actions' has 28 columns, task pen-broken-joint-hard expects 24"),
        (PEN_DIMS, "hopper-gravity-0.5", "'observations' has 45 columns, task hopper-gravity-0.5 expects 11"),
    ],
)
def test_a_file_of_another_robot_is_refused(tmp_path, dims, task, expected):
    path = write_adroit(tmp_path / "other.hdf5", adroit_rows(120, *dims), "door")
    with pytest.raises(DatasetError) as info:
        load_hdf5(path, task=task)
    assert str(info.value) == f"{path}: {expected}"


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("mobody: error:") and "\n" not in err and "Traceback" not in err, err
    return err


def test_cli_imports_a_pen_file_with_the_pen_default(data_dir, tmp_path, capsys):
    arrays = adroit_rows(250, *PEN_DIMS)
    path = write_adroit(tmp_path / "pen-cloned-v0.hdf5", arrays, "pen")
    argv = ["data", "import", path, "--task", PEN, "--domain", "source"]
    assert main([*argv, "--name", "pen-cloned"]) == 0
    assert "imported 247 transitions" in capsys.readouterr().out
    stored_path = store.dataset_path(PEN, "pen", "source", "pen-cloned")
    assert stored_path == data_dir / "datasets" / "pen" / "source-pen-cloned.hdf5"
    stored = load_hdf5(stored_path, task=PEN, domain="source")
    direct = load_hdf5(path, task=PEN, domain="source")
    for name, array in direct.arrays().items():
        np.testing.assert_array_equal(getattr(stored, name), array, err_msg=name)
    assert flagged(stored.timeouts) == [98, 197, 246]
    assert stored.metadata["import"]["max_episode_steps"] == 100
    assert stored.metadata["origin"] == "imported" and stored.metadata["dataset_name"] == "pen-cloned"

    assert main([*argv, "--name", "pen-50", "--max-episode-steps", "50"]) == 0
    capsys.readouterr()
    stored = load_hdf5(store.dataset_path(PEN, "pen", "source", "pen-50"))
    assert stored.metadata["import"]["max_episode_steps"] == 50 and len(stored) == 245

    assert main([*argv, "--name", "bad", "--max-episode-steps", "0"]) == 2
    assert "--max-episode-steps must be at least 1, not 0" in one_line_error(capsys)
    minari = ["data", "import", "--minari", "mobody/x-v0", "--task", PEN, "--domain", "source"]
    assert main([*minari, "--max-episode-steps", "100"]) == 2
    assert "--max-episode-steps is for HDF5 files" in one_line_error(capsys)
    door = write_adroit(tmp_path / "door-human-v0.hdf5", adroit_rows(200, *DOOR_DIMS), "door")
    assert main(["data", "import", door, "--task", PEN, "--domain", "source", "--name", "door"]) == 2
    assert "'observations' has 39 columns, task pen-broken-joint-hard expects 45" in one_line_error(capsys)
    assert not store.dataset_path(PEN, "pen", "source", "bad").exists()
    assert not store.dataset_path(PEN, "pen", "source", "door").exists()


def test_a_minari_recording_of_a_pen_task_imports_back_exactly(data_dir, tmp_path, monkeypatch):
    minari = pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    task = "pen-broken-joint-easy"
    collector = minari.DataCollector(envs.make(task))
    rng = np.random.default_rng(0)
    recorded = []  # (obs, action, reward, next obs, terminated, truncated) as the env gave them
    # random actions drop the pen (terminated), zero actions hold it for 200 steps (truncated),
    # the last episode is cut by hand after 7 steps
    for episode, policy in enumerate(["random", "zero", "random"]):
        obs, _ = collector.reset(seed=episode)
        for _ in range(200 if episode < 2 else 7):
            action = rng.uniform(-1, 1, 24).astype(np.float32)
            if policy == "zero":
                action[:] = 0.0
            next_obs, reward, terminated, truncated, _ = collector.step(action)
            recorded.append((obs, action, reward, next_obs, terminated, truncated))
            obs = next_obs
            if terminated or truncated:
                break
    ends = [index for index, r in enumerate(recorded) if r[4] or r[5]]
    assert len(ends) == 2 and recorded[ends[0]][4] and recorded[ends[1]][5]  # a drop, then a time limit
    assert ends[1] - ends[0] == 200 and len(recorded) == ends[1] + 8
    with pytest.warns(UserWarning):  # Minari's advice to give an author and a description
        collector.create_dataset("mobody/pen-broken-joint-random-v0", algorithm_name="random")
    collector.close()
    argv = ["data", "import", "--minari", "mobody/pen-broken-joint-random-v0", "--task", task]
    assert main([*argv, "--domain", "source", "--name", "recorded"]) == 2  # recorded on the target hand
    assert main([*argv, "--domain", "target", "--name", "recorded"]) == 0

    data = load_hdf5(store.dataset_path(task, "pen", "target", "recorded"), task=task, domain="target")
    assert len(data) == len(recorded)
    np.testing.assert_array_equal(data.observations, np.array([r[0] for r in recorded], np.float32))
    np.testing.assert_array_equal(data.actions, np.array([r[1] for r in recorded]))
    np.testing.assert_allclose(data.rewards, [r[2] for r in recorded], rtol=1e-6)
    np.testing.assert_array_equal(data.next_observations, np.array([r[3] for r in recorded], np.float32))
    assert flagged(data.terminals) == [ends[0]]  # the pen drop stays a termination
    assert flagged(data.timeouts) == [ends[1], len(data) - 1]  # the time limit and the cut
    assert not data.next_observation_missing.any()  # Minari keeps the observation after the drop
    assert data.metadata["minari_id"] == "mobody/pen-broken-joint-random-v0"
    assert data.metadata["import"]["episodes"] == 3  # Minari itself truncates the cut episode


def test_the_adroit_source_level_is_half_of_odrls_expert_on_the_unchanged_hand():
    from mobody.data.levels import source_level, target_level
    from mobody.data.make import PRESETS
    from mobody.envs.scores import reference_returns

    random, expert = reference_returns("pen", "kinematic", "hard")
    level = source_level("pen", PRESETS["medium"])
    assert level.target_return == pytest.approx(random + 0.5 * (expert - random))
    assert (level.low, level.high) == pytest.approx(
        (random + 0.4 * (expert - random), random + 0.6 * (expert - random))
    )
    assert "ODRL normalized 50.0 +- 10.0 on the unchanged pen hand" in level.definition
    # the target level is the same band on the shifted hand (one reference table for both)
    target = target_level("pen-broken-joint-hard", PRESETS["medium"])
    assert (target.low, target.high) == pytest.approx((level.low, level.high))
    hopper = source_level("hopper", PRESETS["medium"])  # locomotion keeps D4RL's medium level
    assert "D4RL medium-v2 level of hopper: normalized 44.3" in hopper.definition
