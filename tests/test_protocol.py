"""Every registered algorithm has the shape `mobody.algos.protocol.Algorithm`, and the CLI, the grid
runner and the benchmarks are generated from the registry."""

from __future__ import annotations

import dataclasses
import inspect
import types

import flax.struct
import pytest

from mobody.algos.protocol import (
    DEFAULTS,
    MODULE_DEFAULTS,
    OPTIONAL,
    REQUIRED,
    SEED_SUFFIX,
    Algorithm,
    from_module,
    hook_parameters,
)
from mobody.algos.registry import ALGORITHMS
from mobody.artifacts import Artifact
from mobody.checks import Checked
from mobody.cli import main

HOOKS = [hook for hook in REQUIRED + OPTIONAL if callable(getattr(Algorithm, hook, None))]


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_registered_module_follows_the_protocol(name):
    algo = ALGORITHMS[name]
    module = algo.module
    assert name == module.NAME
    assert isinstance(algo, Algorithm)
    for hook in REQUIRED:
        assert hasattr(module, hook), f"{name} lacks {hook}"
    assert dataclasses.is_dataclass(module.Config) and module.Config.__dataclass_params__.frozen
    assert issubclass(module.Config, Checked), f"{name}.Config does not range-check its values"
    assert issubclass(module.State, flax.struct.PyTreeNode)
    for hook in HOOKS:
        if hasattr(module, hook):  # the module's own hook has the protocol's parameters, in order
            assert hook_parameters(getattr(module, hook)) == hook_parameters(getattr(Algorithm, hook)), hook
    # what the engine calls works on the default config
    config = module.Config()
    draws = algo.draws(config)
    assert draws and all(isinstance(b, str) and n > 0 for b, n, *_ in draws.values())
    assert all(len(draw) == 2 or (len(draw) == 3 and draw[2] > 0) for draw in draws.values())  # Draw
    seeds = [f.name for f in dataclasses.fields(config) if f.name.endswith(SEED_SUFFIX)]
    assert all(isinstance(getattr(config, seed), int) for seed in seeds)
    assert not seeds or algo.artifacts(config), f"{name}'s {seeds} seed no pretrained artifact"
    assert dataclasses.is_dataclass(algo.smoke(config)) and isinstance(algo.smoke(config), module.Config)
    for artifact in algo.artifacts(config).values():
        assert isinstance(artifact, Artifact)
    period = algo.period(config)
    assert period is None or (isinstance(period, int) and period > 0)
    if period is not None:
        assert hasattr(module, "periodic"), f"{name} has a period but no periodic phase"


def test_defaults_fill_missing_optional_hooks_and_missing_required_ones_are_refused():
    bare = types.SimpleNamespace(**{hook: object() for hook in REQUIRED})
    algo = from_module(bare)
    for hook in DEFAULTS:
        assert getattr(algo, hook) is DEFAULTS[hook]
    # act_in_episode defaults to act, the context passed through
    bare.act = lambda config, spec, state, observations: observations * 2
    context, actions = from_module(bare).act_in_episode(None, None, None, "ctx", 3, 0)
    assert (context, actions) == ("ctx", 6)
    assert algo.period(None) is None and algo.artifacts(None) == {}
    for hook in ("update", "Config"):
        incomplete = types.SimpleNamespace(**{h: object() for h in REQUIRED if h != hook})
        with pytest.raises(TypeError, match=hook):
            from_module(incomplete)


def test_every_protocol_hook_is_documented():
    for hook in HOOKS:
        assert inspect.getdoc(getattr(Algorithm, hook)), hook
    assert set(DEFAULTS) | set(MODULE_DEFAULTS) == set(OPTIONAL) and not set(DEFAULTS) & set(MODULE_DEFAULTS)


def test_train_help_lists_every_registered_algorithm_and_its_options(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = capsys.readouterr().out
    for name, algo in ALGORITHMS.items():
        assert name in text
        first = dataclasses.fields(algo.Config)[0].name.replace("_", "-")
        assert f"--{name}.{first}" in text, (name, first)
