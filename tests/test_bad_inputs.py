"""The bad-input sweep (`scripts/bad_inputs.py`): every case refused with exit code 2, one line,
no traceback, nothing written. A spread of cases in CI; every case with `-m slow`."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "bad_inputs.py"


def sweep():
    spec = importlib.util.spec_from_file_location("bad_inputs", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["bad_inputs"] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_the_sweep_has_150_cases_over_every_subcommand():
    cases = sweep().cases()
    assert len(cases) >= 150
    assert len({c.name for c in cases}) == len(cases)
    heads = {" ".join(a for a in c.argv[:2] if not a.startswith("-")) for c in cases}
    for command in ("envs list", "data make", "data import", "data export", "data inspect", "data validate",
                    "dynamics train", "dynamics eval", "bench run", "bench report", "bench speed",
                    "bench cost", "bench collect", "demo", "version", "train"):  # fmt: skip
        assert any(head.startswith(command) for head in heads), command


def test_a_sample_of_bad_inputs_is_refused_cleanly(tmp_path, capsys):
    module = sweep()
    names = [  # cases that need no data or run fixture (`--light`): CI stays fast
        "train: --out a user's directory",
        "bench run: empty sweep item",
        "train: unknown choice",
        "data list: MOBODY_DATA a regular file",
    ]
    for name in names:
        argv = ["--work", str(tmp_path), "--light", "--match", name]
        assert module.main(argv) == 0, capsys.readouterr().out
    assert "0 tracebacks" in capsys.readouterr().out


@pytest.mark.slow
def test_every_bad_input_is_refused_cleanly(tmp_path, capsys):
    assert sweep().main(["--work", str(tmp_path), "--jobs", "2"]) == 0, capsys.readouterr().out
