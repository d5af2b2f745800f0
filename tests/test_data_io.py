"""Dataset files: D4RL/ODRL import at episode boundaries, mobody round trips, validation errors."""

from __future__ import annotations

import json
import sys
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from mobody.data import (
    Dataset,
    DatasetError,
    episodes_to_dataset,
    load_hdf5,
    load_minari,
    save_hdf5,
    summarize,
    validate,
)
from mobody.errors import MobodyError

HOPPER = "hopper-gravity-0.5"  # obs 11, act 3
ANT = "ant-gravity-0.5"  # obs 27 (111 in D4RL/ODRL files), act 8


def write_h5(path, **arrays) -> str:
    with h5py.File(path, "w") as f:
        for name, array in arrays.items():
            f.create_dataset(name, data=array)
    return str(path)


def states(episode: int, count: int, dim: int = 2) -> np.ndarray:
    """`count` distinct observations of one episode: every entry encodes (episode, step)."""
    steps = 100.0 * episode + np.arange(count, dtype=np.float32)
    return np.repeat(steps[:, None], dim, axis=1) + np.arange(dim, dtype=np.float32) / 10


def d4rl_arrays(
    episodes: list[tuple[int, bool, bool]], dim: int = 2, act_dim: int = 1
) -> dict[str, np.ndarray]:
    """Rows of episodes given as (steps, terminal at the end, timeout at the end)."""
    obs, next_obs, terminals, timeouts = [], [], [], []
    for index, (steps, terminal, timeout) in enumerate(episodes):
        trajectory = states(index, steps + 1, dim)
        obs.append(trajectory[:-1])
        next_obs.append(trajectory[1:])
        terminals.append(np.arange(steps) == steps - 1 if terminal else np.zeros(steps, bool))
        timeouts.append(np.arange(steps) == steps - 1 if timeout else np.zeros(steps, bool))
    n = sum(steps for steps, _, _ in episodes)
    return {
        "observations": np.concatenate(obs),
        "actions": np.linspace(-1, 1, n * act_dim, dtype=np.float32).reshape(n, act_dim),
        "rewards": np.arange(n, dtype=np.float32),
        "next_observations": np.concatenate(next_obs),
        "terminals": np.concatenate(terminals),
        "timeouts": np.concatenate(timeouts),
    }


def odrl_arrays(episodes: list[tuple[int, bool, bool]], **kwargs) -> dict[str, np.ndarray]:
    arrays = d4rl_arrays(episodes, **kwargs)
    del arrays["next_observations"]
    arrays["rewards"] = arrays["rewards"][:, None]  # ODRL files may store (N, 1)
    return arrays


def valid_dataset() -> Dataset:
    """Hopper-sized: an episode ending terminal (rows 0-2), one ending by timeout (rows 3-4)."""
    arrays = d4rl_arrays([(3, True, False), (2, False, True)], dim=11, act_dim=3)
    return Dataset(**arrays, next_observation_missing=np.zeros(5, bool))


def flagged(mask: np.ndarray) -> list[int]:
    return np.flatnonzero(mask).tolist()


# --- D4RL layout ---


def test_d4rl_keeps_every_row_and_marks_unflagged_ends(tmp_path):
    episodes = [
        (3, True, False),  # rows 0-2: terminal
        (2, False, True),  # rows 3-4: timeout
        (2, False, False),  # rows 5-6: time limit not marked in the file
        (2, True, True),  # rows 7-8: terminal and timeout on the same row
        (2, False, False),  # rows 9-10: the file ends mid-episode
    ]
    arrays = d4rl_arrays(episodes)
    path = write_h5(tmp_path / "src.hdf5", **arrays)
    dataset = load_hdf5(path)

    assert len(dataset) == 11
    np.testing.assert_array_equal(dataset.observations, arrays["observations"])
    np.testing.assert_array_equal(dataset.next_observations, arrays["next_observations"])
    np.testing.assert_array_equal(dataset.rewards, arrays["rewards"])
    assert flagged(dataset.terminals) == [2, 8]
    assert flagged(dataset.timeouts) == [4, 6, 8, 10]
    assert not dataset.next_observation_missing.any()
    report = dataset.metadata["import"]
    assert report["layout"] == "d4rl"
    assert report["rows_in_file"] == 11 and report["transitions"] == 11
    assert report["dropped"] == {"timeout_without_next_obs": 0, "file_end": 0}
    assert report["unmarked_boundaries"] == 1
    assert report["ends_mid_episode"] is True
    assert report["terminal_without_next_obs"] == 0
    assert report["timeouts_inferred"] is False
    assert dataset.metadata["origin"] == "imported"
    assert dataset.metadata["source_file"] == str((tmp_path / "src.hdf5").resolve())


def test_d4rl_without_timeouts_key_finds_ends_from_next_observations(tmp_path):
    arrays = d4rl_arrays([(2, False, True), (3, False, True)])
    del arrays["timeouts"]
    dataset = load_hdf5(write_h5(tmp_path / "old.hdf5", **arrays), "d4rl")
    assert flagged(dataset.timeouts) == [1, 4]
    assert dataset.metadata["import"]["unmarked_boundaries"] == 1
    assert dataset.metadata["import"]["ends_mid_episode"] is True


# --- ODRL layout ---


def test_odrl_never_pairs_rows_across_episode_ends(tmp_path):
    episodes = [
        (3, True, False),  # rows 0-2: terminal, kept with next obs missing
        (3, False, True),  # rows 3-5: timeout row 5 dropped, row 4 ends the episode
        (2, True, True),  # rows 6-7: terminal and timeout at once: kept as terminal
        (1, False, True),  # row 8: an episode of one timeout row vanishes
        (3, False, False),  # rows 9-11: file ends mid-episode, row 11 dropped
    ]
    arrays = odrl_arrays(episodes)
    obs = arrays["observations"]
    dataset = load_hdf5(write_h5(tmp_path / "walker2d_friction_0.5_medium.hdf5", **arrays), task=None)

    kept = [0, 1, 2, 3, 4, 6, 7, 9, 10]
    np.testing.assert_array_equal(dataset.observations, obs[kept])
    np.testing.assert_array_equal(dataset.next_observations, obs[[1, 2, 2, 4, 5, 7, 7, 10, 11]])
    np.testing.assert_array_equal(dataset.rewards, np.array(kept, dtype=np.float32))
    np.testing.assert_array_equal(dataset.actions, arrays["actions"][kept])
    assert flagged(dataset.terminals) == [2, 6]
    assert flagged(dataset.timeouts) == [4, 8]
    assert flagged(dataset.next_observation_missing) == [2, 6]
    report = dataset.metadata["import"]
    assert report["layout"] == "odrl"
    assert report["rows_in_file"] == 12 and report["transitions"] == 9
    assert report["dropped"] == {"timeout_without_next_obs": 2, "file_end": 1}
    assert report["terminal_without_next_obs"] == 2
    assert report["unmarked_boundaries"] is None
    assert report["timeouts_inferred"] is False and report["inferred_timeouts"] == 0
    assert report["ends_mid_episode"] is True


def test_odrl_file_ending_on_a_timeout_drops_no_file_end_row(tmp_path):
    arrays = odrl_arrays([(2, True, False), (3, False, True)])
    dataset = load_hdf5(write_h5(tmp_path / "t.hdf5", **arrays))
    np.testing.assert_array_equal(dataset.observations, arrays["observations"][[0, 1, 2, 3]])
    assert flagged(dataset.timeouts) == [3]
    assert dataset.metadata["import"]["dropped"] == {"timeout_without_next_obs": 1, "file_end": 0}
    assert dataset.metadata["import"]["ends_mid_episode"] is False


def test_odrl_without_timeouts_infers_time_limit_ends(tmp_path):
    episodes = [
        (2, True, False),  # rows 0-1: terminal
        (3, False, False),  # rows 2-4: reaches 3 steps, row 4 is a time-limit end
        (3, False, False),  # rows 5-7: again, row 7
        (3, True, False),  # rows 8-10: terminal on step 3: terminal, not timeout
        (2, False, False),  # rows 11-12: file end
    ]
    arrays = odrl_arrays(episodes)
    del arrays["timeouts"]
    obs = arrays["observations"]
    dataset = load_hdf5(write_h5(tmp_path / "no_timeouts.hdf5", **arrays), "odrl", max_episode_steps=3)

    kept = [0, 1, 2, 3, 5, 6, 8, 9, 10, 11]
    np.testing.assert_array_equal(dataset.observations, obs[kept])
    np.testing.assert_array_equal(dataset.next_observations, obs[[1, 1, 3, 4, 6, 7, 9, 10, 10, 12]])
    assert flagged(dataset.terminals) == [1, 8]
    assert flagged(dataset.timeouts) == [3, 5, 9]
    assert flagged(dataset.next_observation_missing) == [1, 8]
    report = dataset.metadata["import"]
    assert report["timeouts_inferred"] is True and report["inferred_timeouts"] == 2
    assert report["max_episode_steps"] == 3
    assert report["dropped"] == {"timeout_without_next_obs": 2, "file_end": 1}


def test_odrl_without_timeouts_infers_nothing_in_short_episodes(tmp_path):
    arrays = odrl_arrays([(3, True, False), (4, True, False)])
    del arrays["timeouts"]
    dataset = load_hdf5(write_h5(tmp_path / "short.hdf5", **arrays))  # max_episode_steps 1000
    assert len(dataset) == 7 and not dataset.timeouts.any()
    assert dataset.metadata["import"]["inferred_timeouts"] == 0


def test_import_records_task_and_domain(tmp_path):
    arrays = odrl_arrays([(4, True, False)], dim=11, act_dim=3)
    dataset = load_hdf5(write_h5(tmp_path / "h.hdf5", **arrays), task="Hopper_gravity_0.5", domain="target")
    assert dataset.metadata["task"] == HOPPER and dataset.metadata["domain"] == "target"


@pytest.mark.parametrize("layout", ["d4rl", "odrl"])
def test_clip_actions_clips_what_is_otherwise_refused_and_counts_the_rows(tmp_path, layout):
    arrays = (d4rl_arrays if layout == "d4rl" else odrl_arrays)([(6, True, False)], dim=11, act_dim=3)
    arrays["actions"][1, 0], arrays["actions"][4] = 1.25, -3.0  # as D4RL's unclipped Adroit files
    path = write_h5(tmp_path / "a.hdf5", **arrays)
    with pytest.raises(DatasetError, match="outside \\[-1, 1\\] at row 1 .* 2 such rows; .*--clip-actions"):
        load_hdf5(path, layout, task=HOPPER)
    dataset = load_hdf5(path, layout, task=HOPPER, clip_actions=True)
    assert dataset.metadata["import"]["clipped_action_rows"] == 2
    expected = np.clip(arrays["actions"], -1, 1)
    np.testing.assert_array_equal(dataset.actions, expected[: len(dataset)])
    saved = tmp_path / "m.hdf5"
    save_hdf5(dataset, saved)
    with pytest.raises(DatasetError, match="a mobody file is never clipped"):
        load_hdf5(saved, clip_actions=True)
    arrays["actions"][2, 1] = np.inf  # never made a bound: refused as without the option
    with pytest.raises(DatasetError, match="'actions' has NaN or inf at row 2"):
        load_hdf5(write_h5(tmp_path / "inf.hdf5", **arrays), layout, task=HOPPER, clip_actions=True)


# --- ant observations ---


def ant_arrays(layout: str, contact: float = 0.0) -> dict[str, np.ndarray]:
    make = d4rl_arrays if layout == "d4rl" else odrl_arrays
    arrays = make([(3, True, False)], dim=111, act_dim=8)
    for name in ("observations", "next_observations"):
        if name in arrays:
            arrays[name][:, 27:] = 0.0
    arrays["observations"][1, 50] = contact
    return arrays


@pytest.mark.parametrize("layout", ["d4rl", "odrl"])
def test_ant_files_drop_the_zero_contact_columns(tmp_path, layout):
    arrays = ant_arrays(layout)
    dataset = load_hdf5(write_h5(tmp_path / "ant.hdf5", **arrays), layout, task=ANT)
    assert dataset.obs_dim == 27 and dataset.next_observations.shape == (3, 27)
    np.testing.assert_array_equal(dataset.observations, arrays["observations"][:, :27])
    assert dataset.metadata["import"]["obs_sliced"] is True


def test_ant_files_with_contact_forces_are_refused(tmp_path):
    path = write_h5(tmp_path / "ant.hdf5", **ant_arrays("odrl", contact=0.5))
    with pytest.raises(DatasetError) as info:
        load_hdf5(path, task=ANT)
    message = str(info.value)
    assert "ant.hdf5" in message and "contact forces" in message and "row 1" in message
    assert "ant_obs_dim=111" in message


def test_ant_obs_dim_111_keeps_the_columns(tmp_path):
    arrays = ant_arrays("odrl", contact=0.5)
    dataset = load_hdf5(write_h5(tmp_path / "ant.hdf5", **arrays), task=ANT, ant_obs_dim=111)
    assert dataset.obs_dim == 111 and dataset.observations[1, 50] == 0.5
    assert dataset.metadata["import"]["obs_sliced"] is False


def test_ant_obs_dim_is_for_ant_tasks_only(tmp_path):
    path = write_h5(tmp_path / "h.hdf5", **odrl_arrays([(3, True, False)], dim=11, act_dim=3))
    with pytest.raises(DatasetError, match="ant tasks only"):
        load_hdf5(path, task=HOPPER, ant_obs_dim=27)


# --- mobody files ---


def test_save_load_round_trip(tmp_path):
    dataset = load_hdf5(write_h5(tmp_path / "raw.hdf5", **odrl_arrays([(3, True, False), (4, False, True)])))
    dataset.metadata.update(task=HOPPER, domain="target", behaviour_return=np.float32(12.5))
    path = save_hdf5(dataset, tmp_path / "store" / "target-medium.hdf5")
    assert dataset.metadata["checksum"] == dataset.checksum() and dataset.metadata["size"] == 6

    loaded = load_hdf5(path)
    for name, array in dataset.arrays().items():
        assert getattr(loaded, name).dtype == array.dtype
        np.testing.assert_array_equal(getattr(loaded, name), array, err_msg=name)
    assert loaded.metadata == json.loads(json.dumps({**dataset.metadata, "behaviour_return": 12.5}))
    assert type(loaded.metadata["behaviour_return"]) is float
    assert loaded.checksum() == dataset.checksum()
    with h5py.File(path) as f:
        assert f.attrs["task"] == HOPPER and f.attrs["domain"] == "target"
        assert f.attrs["checksum"] == dataset.checksum() and "mobody_version" in f.attrs
        assert f["terminals"].dtype == bool and f["observations"].dtype == np.float32
    assert sorted(p.name for p in path.parent.iterdir()) == ["target-medium.hdf5"]


def test_tampered_file_fails_its_checksum(tmp_path):
    path = save_hdf5(valid_dataset(), tmp_path / "d.hdf5")
    with h5py.File(path, "r+") as f:
        f["rewards"][0] += 1.0
    with pytest.raises(DatasetError) as info:
        load_hdf5(path)
    assert str(info.value) == f"{path}: checksum mismatch: modified or corrupt"


def test_interrupted_save_keeps_the_previous_file(tmp_path, monkeypatch):
    path = save_hdf5(valid_dataset(), tmp_path / "d.hdf5")
    create_dataset = h5py.Group.create_dataset

    def fail_midway(self, name, *args, **kwargs):
        if name == "timeouts":
            raise RuntimeError("disk full")
        return create_dataset(self, name, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", fail_midway)
    changed = valid_dataset()
    changed.rewards[0] = 99.0
    with pytest.raises(RuntimeError):
        save_hdf5(changed, path)
    with pytest.raises(RuntimeError):
        save_hdf5(changed, tmp_path / "new.hdf5")
    monkeypatch.undo()
    assert load_hdf5(path).rewards[0] == 0.0
    assert [p.name for p in tmp_path.iterdir()] == ["d.hdf5"]


def test_save_refuses_an_invalid_dataset(tmp_path):
    dataset = valid_dataset()
    dataset.timeouts[-1] = False
    with pytest.raises(DatasetError, match="not an episode end"):
        save_hdf5(dataset, tmp_path / "d.hdf5")
    assert not (tmp_path / "d.hdf5").exists()


def test_mobody_layout_needs_a_mobody_file(tmp_path):
    path = write_h5(tmp_path / "plain.hdf5", **d4rl_arrays([(2, True, False)]))
    with pytest.raises(DatasetError, match="not a mobody file"):
        load_hdf5(path, "mobody")


# --- raw file problems ---


def assert_one_line_error(path, expected: str, **kwargs) -> None:
    with pytest.raises(DatasetError) as info:
        load_hdf5(path, **kwargs)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: "), message
    assert expected in message, message


def test_not_an_hdf5_file(tmp_path):
    path = tmp_path / "bad.hdf5"
    path.write_text("observations,actions\n1,2\n")
    assert_one_line_error(str(path), "not an HDF5 file")


def test_missing_file(tmp_path):
    assert_one_line_error(str(tmp_path / "absent.hdf5"), "no such file")


def test_missing_required_key(tmp_path):
    arrays = odrl_arrays([(3, True, False)])
    del arrays["rewards"]
    assert_one_line_error(write_h5(tmp_path / "bad.hdf5", **arrays), "missing required key 'rewards'")


def test_d4rl_layout_needs_next_observations(tmp_path):
    path = write_h5(tmp_path / "bad.hdf5", **odrl_arrays([(3, True, False)]))
    assert_one_line_error(path, "missing required key 'next_observations'", layout="d4rl")


def test_arrays_of_different_lengths(tmp_path):
    arrays = odrl_arrays([(3, True, False)])
    arrays["actions"] = arrays["actions"][:-1]
    assert_one_line_error(write_h5(tmp_path / "bad.hdf5", **arrays), "different lengths")


@pytest.mark.parametrize(
    ("name", "bad", "expected"),
    [
        ("observations", np.zeros(3), "'observations' has shape (3,), expected 2-D"),
        ("rewards", np.zeros((3, 2)), "'rewards' has shape (3, 2), expected 1-D"),
        ("terminals", np.zeros((3, 1)), "'terminals' has shape (3, 1), expected 1-D"),
    ],
)
def test_arrays_of_wrong_ndim(tmp_path, name, bad, expected):
    arrays = {**odrl_arrays([(3, True, False)]), name: bad}
    assert_one_line_error(write_h5(tmp_path / "bad.hdf5", **arrays), expected)


def test_empty_file(tmp_path):
    arrays = {name: array[:0] for name, array in odrl_arrays([(3, True, False)]).items()}
    assert_one_line_error(write_h5(tmp_path / "bad.hdf5", **arrays), "no rows")


def test_flags_that_are_not_zero_or_one(tmp_path):
    arrays = odrl_arrays([(3, True, False)])
    arrays["terminals"] = np.array([0.0, 0.5, 1.0])
    assert_one_line_error(
        write_h5(tmp_path / "bad.hdf5", **arrays), "'terminals' must be 0/1 flags but row 1 is 0.5"
    )


def test_file_with_no_complete_transition(tmp_path):
    arrays = odrl_arrays([(1, False, False)])
    assert_one_line_error(write_h5(tmp_path / "bad.hdf5", **arrays), "dataset is empty")


def test_dims_that_do_not_match_the_task(tmp_path):
    path = write_h5(tmp_path / "bad.hdf5", **odrl_arrays([(3, True, False)], dim=11, act_dim=5))
    with pytest.raises(DatasetError) as info:
        load_hdf5(path, task=HOPPER)
    assert str(info.value) == f"{path}: 'actions' has 5 columns, task {HOPPER} expects 3"


def test_unknown_layout(tmp_path):
    with pytest.raises(DatasetError, match="layout must be one of auto, d4rl, odrl, mobody"):
        load_hdf5(tmp_path / "x.hdf5", "rlds")


# --- validate ---


def set_field(name: str, change):
    def mutate(dataset: Dataset) -> None:
        setattr(dataset, name, change(getattr(dataset, name)))

    return mutate


def set_value(name: str, index, value):
    def mutate(dataset: Dataset) -> None:
        getattr(dataset, name)[index] = value

    return mutate


def obs_columns(count: int):
    def mutate(dataset: Dataset) -> None:
        dataset.observations = np.zeros((5, count), np.float32)
        dataset.next_observations = np.zeros((5, count), np.float32)

    return mutate


VALIDATION_ERRORS = {
    "obs dtype": (
        set_field("observations", lambda a: a.astype(np.float64)),
        "dtype float64, expected float32",
    ),
    "obs ndim": (set_field("observations", lambda a: a[:, 0]), "'observations' has shape (5,), expected 2-D"),
    "next obs width": (
        set_field("next_observations", lambda a: a[:, :4]),
        "'next_observations' has 4 columns",
    ),
    "actions ndim": (set_field("actions", lambda a: a[:, 0]), "'actions' has shape (5,), expected 2-D"),
    "rewards ndim": (set_field("rewards", lambda a: a[:, None]), "'rewards' has shape (5, 1), expected 1-D"),
    "flags ndim": (set_field("timeouts", lambda a: a[:, None]), "'timeouts' has shape (5, 1), expected 1-D"),
    "flags dtype": (set_field("terminals", lambda a: a.astype(np.float32)), "'terminals' has dtype float32"),
    "lengths": (set_field("rewards", lambda a: a[:-1]), "different lengths"),
    "obs nan": (set_value("observations", (1, 2), np.nan), "'observations' has NaN or inf at row 1"),
    "next obs nan": (
        set_value("next_observations", (4, 0), np.nan),
        "'next_observations' has NaN or inf at row 4",
    ),
    "reward inf": (set_value("rewards", 3, np.inf), "'rewards' has NaN or inf at row 3"),
    "action inf": (set_value("actions", (0, 1), -np.inf), "'actions' has NaN or inf at row 0"),
    "action range": (set_value("actions", (2, 0), 1.01), "'actions' outside [-1, 1] at row 2"),
    "unmarked boundary": (
        set_value("next_observations", (1, 0), 42.0),
        "row 1: next_observations differs from observations[2]",
    ),
    "last row": (set_value("timeouts", 4, False), "the last row (4) is not an episode end"),
    "missing on non-terminal": (
        set_value("next_observation_missing", 3, True),
        "row 3 has next_observation_missing set but is not terminal",
    ),
    "obs dim": (obs_columns(12), f"'observations' has 12 columns, task {HOPPER} expects 11"),
    "act dim": (set_field("actions", lambda a: np.zeros((5, 5), np.float32)), f"task {HOPPER} expects 3"),
}


@pytest.mark.parametrize("case", VALIDATION_ERRORS)
def test_validation_error(case):
    mutate, expected = VALIDATION_ERRORS[case]
    dataset = valid_dataset()
    validate(dataset, HOPPER, source="bad.hdf5")  # the unchanged dataset is valid
    mutate(dataset)
    with pytest.raises(DatasetError) as info:
        validate(dataset, HOPPER, source="bad.hdf5")
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith("bad.hdf5: ") and expected in message, message


def test_validation_error_for_an_empty_dataset():
    with pytest.raises(DatasetError, match=r"^bad.hdf5: dataset is empty"):
        validate(valid_dataset().select(np.array([], dtype=int)), source="bad.hdf5")


def test_validate_accepts_actions_at_the_bound_within_tolerance():
    dataset = valid_dataset()
    dataset.actions[:] = np.float32(1.0 + 5e-7)
    validate(dataset, HOPPER)


def test_validate_passes_a_one_row_dataset():
    one = Dataset(np.zeros((1, 11)), np.zeros((1, 3)), [1.0], np.ones((1, 11)), [False], [True])
    assert validate(one, HOPPER) is None


def test_validate_passes_a_multi_episode_dataset_with_missing_next_obs(tmp_path):
    dataset = load_hdf5(
        write_h5(tmp_path / "ok.hdf5", **odrl_arrays([(3, True, False)] * 3 + [(4, False, True)]))
    )
    assert len(dataset.episode_ends) == 4 and dataset.next_observation_missing.sum() == 3
    assert validate(dataset) is None


# --- Minari episodes ---


def test_episodes_to_dataset():
    first = states(0, 4)
    second = states(1, 3)
    third = states(2, 3)
    episodes = [
        {
            "observations": first,
            "actions": np.zeros((3, 1)),
            "rewards": [1.0, 2.0, 3.0],
            "terminations": [False, False, True],
            "truncations": [False, False, False],
        },
        SimpleNamespace(
            observations=second,
            actions=np.full((2, 1), 0.5),
            rewards=np.array([4.0, 5.0]),
            terminations=np.array([0, 0]),
            truncations=np.array([0, 1]),
        ),
        {  # collection stopped mid-episode
            "observations": third,
            "actions": np.zeros((2, 1)),
            "rewards": [6.0, 7.0],
            "terminations": [False, False],
            "truncations": [False, False],
        },
    ]
    dataset = episodes_to_dataset(episodes, domain="source")
    np.testing.assert_array_equal(dataset.observations, np.concatenate([first[:-1], second[:-1], third[:-1]]))
    np.testing.assert_array_equal(
        dataset.next_observations, np.concatenate([first[1:], second[1:], third[1:]])
    )
    np.testing.assert_array_equal(dataset.rewards, np.arange(1, 8, dtype=np.float32))
    assert flagged(dataset.terminals) == [2]
    assert flagged(dataset.timeouts) == [4, 6]
    assert not dataset.next_observation_missing.any()
    assert dataset.episode_returns().tolist() == [6.0, 9.0, 13.0]
    assert dataset.metadata == {
        "origin": "minari",
        "domain": "source",
        "import": {"episodes": 3, "unfinished_episodes": 1},
    }
    episodes[1].actions = np.array([[0.5], [1.5]])  # outside: refused, or clipped when asked
    with pytest.raises(DatasetError, match="outside"):
        episodes_to_dataset(episodes)
    clipped = episodes_to_dataset(episodes, clip_actions=True)
    assert clipped.actions[4, 0] == 1.0 and clipped.metadata["import"]["clipped_action_rows"] == 1
    misshapen = [{**episodes[0], "actions": np.zeros(3)}]  # 1-D: the one-line error, clipping or not
    with pytest.raises(DatasetError, match="expected 2-D"):
        episodes_to_dataset(misshapen, clip_actions=True)


def test_episodes_need_one_more_observation_than_actions():
    episode = {
        "observations": np.zeros((3, 2)),
        "actions": np.zeros((3, 1)),
        "rewards": np.zeros(3),
        "terminations": np.zeros(3, bool),
        "truncations": np.ones(3, bool),
    }
    with pytest.raises(DatasetError, match="episode 0 has 3 observations for 3 actions, expected 4"):
        episodes_to_dataset([episode])


def test_load_minari_without_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "minari", None)  # makes `import minari` fail
    with pytest.raises(MobodyError) as info:
        load_minari("mujoco/hopper/medium-v0")
    assert str(info.value) == "Minari datasets need the minari extra: pip install 'mobody[minari]'"


# --- summary ---


def test_summarize():
    dataset = valid_dataset()
    dataset.next_observation_missing[2] = True
    summary = summarize(dataset)
    assert json.loads(json.dumps(summary)) == summary
    assert summary["size"] == 5 and summary["obs_dim"] == 11 and summary["act_dim"] == 3
    assert summary["episodes"] == 2
    assert summary["episode_return"] == {"mean": 5.0, "std": 2.0, "min": 3.0, "max": 7.0}
    assert summary["episode_length"] == {"mean": 2.5, "min": 2, "max": 3}
    assert (summary["terminals"], summary["timeouts"], summary["next_observation_missing"]) == (1, 1, 1)
    assert summary["obs_min"] == dataset.observations.min(axis=0).tolist()
    assert summary["obs_max"][0] == 101.0
    assert summary["action_min"] == dataset.actions[0].tolist() and summary["action_min"][0] == -1.0
    assert summary["action_max"] == dataset.actions[-1].tolist() and summary["action_max"][-1] == 1.0
    assert summary["reward"] == {"min": 0.0, "max": 4.0, "mean": 2.0}
