"""Training settings are declared once, in `TrainConfig`: `mobody train` and `mobody bench run`
generate their options from its fields (help from the field docstrings), and its own checks
refuse a bad value."""

from __future__ import annotations

import dataclasses

import pytest

from mobody.cli import main
from mobody.cli.common import field_docs, given_settings, settings_options
from mobody.train import PRESETS, TrainConfig

COMMAND_SETTINGS = {"train": (), "bench run": ("seed",)}
"""Each command and the TrainConfig fields it sets otherwise (a grid's seeds are `--seeds`)."""


def help_text(command: str, capsys) -> str:
    with pytest.raises(SystemExit):
        main([*command.split(), "--help"])
    return capsys.readouterr().out


@pytest.mark.parametrize("command", list(COMMAND_SETTINGS))
def test_every_train_config_field_is_an_option_of_the_command(command, capsys):
    text = help_text(command, capsys)
    docs = field_docs(TrainConfig)
    for field in dataclasses.fields(TrainConfig):
        if field.name in COMMAND_SETTINGS[command]:
            continue
        option = "--" + field.name.replace("_", "-")
        assert option in text, (command, option)
        assert docs[field.name].split()[0] in text  # its docstring is its help


def test_field_docs_are_the_docstrings_under_the_fields():
    docs = field_docs(TrainConfig)
    assert set(docs) == {f.name for f in dataclasses.fields(TrainConfig)}
    assert docs["steps"] == "Gradient steps."
    assert "\n" not in docs["source_eval"]


def test_given_settings_are_the_ones_that_differ_from_not_given():
    Options = dataclasses.make_dataclass("Options", settings_options(TrainConfig, PRESETS), frozen=True)
    assert given_settings(Options(), TrainConfig) == {}
    options = Options(steps=7, source_eval=True, logger="wandb", target_rows=3)
    assert given_settings(options, TrainConfig) == {
        "steps": 7, "source_eval": True, "logger": "wandb", "target_rows": 3
    }  # fmt: skip
    # a preset's value stays unless given; the given ones pass TrainConfig's own checks
    assert PRESETS["smoke"].train_config(**given_settings(Options(seed=3), TrainConfig)).steps == 200
    with pytest.raises(Exception, match="steps must be at least 1, not 0"):
        PRESETS["smoke"].train_config(**given_settings(Options(steps=0), TrainConfig))


def test_a_bad_setting_is_refused_in_one_line_before_anything_is_written(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    out = tmp_path / "run"
    for bad in (["--eval-episodes", "0"], ["--keep-checkpoints", "0"], ["--model-mse-horizon", "0"]):
        args = [
            "train",
            "--algo",
            "td3bc",
            "--task",
            "hopper-friction-0.5",
            "--preset",
            "smoke",
            "--out",
            str(out),
        ]
        assert main([*args, *bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "must be at least 1, not 0" in err[0], err
    assert not out.exists() and not (tmp_path / "store").exists()
