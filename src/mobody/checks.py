"""Value checks every config runs on construction: one rule per kind of field, by type and name.

Each frozen config dataclass (an algorithm's `Config`, the dynamics and CVAE configs, SAC's,
`TrainConfig`, the data-making configs) inherits `Checked`, so a nonsense value (a discount above
1, a batch of -5, `hidden-dims 0`) is refused with one line the moment the config is made: from
the command line, a grid's `--set`, or a saved config.json, and before any directory is written.
Rules a config needs beyond these live in its own `__post_init__` (calling `super()` first).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing

from mobody.errors import MobodyError


class ConfigError(MobodyError):
    """A config value out of its range (one line, names the option)."""


ZERO_ALLOWED_INTS = (
    "seed", "starts", "random_steps", "dara_steps", "rollout_length", "model_batch", "continue_steps",
    "fqe_steps", "mse_transitions", "value_horizon", "pretrain_steps", "confirm_episodes",
)  # fmt: skip
"""Integer fields (by name ending) that may be 0 (off: no such rollouts, no model rows, no
classifier steps, no continuation, no pretraining, no confirmation); every other integer must be at
least 1."""

NON_NEGATIVE_FLOATS = ("weight", "coef", "penalty", "clip", "noise", "std", "band", "filter", "eta", "alpha")
"""Float fields (by name ending) that may be 0 but not negative (loss weights, noise, clips)."""


FLOAT32_MAX = 3.4028234663852886e38
FLOAT32_TINY = 1.1754943508222875e-38
"""The largest and the smallest normal float32: every float a run computes with is one."""

MAX_COUNT = 2**31 - 1
"""The largest integer of any option: the device counts in int32."""

MAX_STEPS = 10**9
"""The most steps (`*steps`, `eval_every`) an option may ask for: more than any run can reach."""

MAX_EPISODES = 10_000
"""The most episodes of one evaluation (each one an environment at once)."""

MAX_WIDTH = 65_536
"""The largest size in a tuple of sizes (hidden layer widths)."""


def number_problem(value) -> str | None:
    """What any number of an option must be, whatever its name: an integer int32 holds, a float
    finite and not rounded to 0 in float32 (what the device computes in)."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int) and abs(value) > MAX_COUNT:
        return f"must be at most {MAX_COUNT:,} (the device counts in int32)"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "must be a finite number"
        if abs(value) > FLOAT32_MAX:
            return "is not finite in float32 (at most 3.4e38)"
        if 0.0 < abs(value) < FLOAT32_TINY:
            return "rounds to 0 in float32 (at least 1.2e-38 unless 0)"
    return None


def _float_problem(name: str, value: float) -> str | None:
    if number_problem(value):
        return number_problem(value)
    if name in ("discount", "tau") and not 0.0 < value <= 1.0:
        return "must be in (0, 1]"
    if name == "expectile" and not 0.0 < value < 1.0:
        return "must be in (0, 1)"
    if (name == "lr" or name.endswith("_lr") or name.endswith("temperature")) and value <= 0.0:
        return "must be positive"
    if name.endswith(("ratio", "fraction")) and not 0.0 <= value <= 1.0:
        return "must be in [0, 1]"
    if name.endswith(NON_NEGATIVE_FLOATS) and value < 0.0:
        return "must not be negative"
    return None


MAX_SEED = 10**9
"""The largest seed: runs derive further seeds from it by adding offsets (evaluation episodes,
model MSE rollouts), and JAX keys take 32-bit seeds, so larger ones would alias."""


def seed_problem(value: int) -> str | None:
    return None if 0 <= value <= MAX_SEED else f"must be in [0, {MAX_SEED:,}]"


def check_seed(value: int, option: str = "--seed") -> int:
    """`value` if it is a usable seed, else a one-line error naming `option`."""
    problem = seed_problem(value)
    if problem:
        raise ConfigError(f"{option} {problem}, not {value}")
    return value


def _int_problem(name: str, value: int) -> str | None:
    if number_problem(value):
        return number_problem(value)
    if (name.endswith("steps") or name == "eval_every") and value > MAX_STEPS:
        return f"must be at most {MAX_STEPS:,}"
    if name.endswith("episodes") and value > MAX_EPISODES:
        return f"must be at most {MAX_EPISODES:,}"
    if name.endswith("seed"):
        return seed_problem(value)
    if name.endswith(ZERO_ALLOWED_INTS):
        return "must not be negative" if value < 0 else None
    return "must be at least 1" if value < 1 else None


def value_problem(name: str, value, kind: type | None = None) -> str | None:
    """Why `value` is not acceptable for a config field called `name` (declared as `kind`, e.g.
    float for a `float | None` field; default: the value's own type), or None."""
    if value is None or isinstance(value, bool | str) or dataclasses.is_dataclass(value):
        return None  # None means "off/default"; bools and literals are typed; nested configs check themselves
    kind = kind or type(value)
    if isinstance(value, int | float) and kind is float:
        return _float_problem(name, float(value))
    if isinstance(value, int):
        return _int_problem(name, value)
    if isinstance(value, float):
        return _float_problem(name, value)
    if isinstance(value, tuple):
        if not value:
            return "needs at least one value"
        for item in value:
            if isinstance(item, int) and not isinstance(item, bool) and not 1 <= item <= MAX_WIDTH:
                return f"has {item}: every size must be in [1, {MAX_WIDTH:,}]"
            if isinstance(item, float) and (number_problem(item) or item < 0.0):
                return f"has {item}: every value must be finite in float32 and not negative"
    return None


@functools.cache
def _numeric_kinds(cls: type) -> dict[str, type]:
    """{field: int or float} for the fields of `cls` declared as a number (or an optional one)."""
    kinds = {}
    for name, hint in typing.get_type_hints(cls).items():
        options = (
            typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
        )
        numbers = [option for option in options if option in (int, float)]
        if numbers:
            kinds[name] = float if float in numbers else int
    return kinds


def check_fields(config) -> None:
    """Raise `ConfigError` for the first field of `config` whose value breaks its rule."""
    kinds = _numeric_kinds(type(config))
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        problem = value_problem(field.name, value, kinds.get(field.name))
        if problem is not None:
            raise ConfigError(f"{field.name.replace('_', '-')} {problem}, not {value!r}")


class Checked:
    """Base of a frozen config dataclass: its fields are checked on construction (`check_fields`)."""

    def __post_init__(self) -> None:
        check_fields(self)


def from_dict(cls, values: dict):
    """Rebuild a (nested) frozen config dataclass from `dataclasses.asdict` output (TypeError for
    a value that is not a mapping where a config is)."""
    if not isinstance(values, dict):
        raise TypeError(f"{cls.__name__}: expected a mapping, got {type(values).__name__}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for field in dataclasses.fields(cls):
        if field.name not in values:
            continue
        value, hint = values[field.name], hints[field.name]
        if dataclasses.is_dataclass(hint):
            value = from_dict(hint, value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[field.name] = value
    return cls(**kwargs)
