"""`--set ALGO.OPTION=VALUE` items on an algorithm's own Config, without a command-line parser.

An option is a field of the Config by the name `mobody train --ALGO.*` gives it: the field name
with `-` for `_`, a nested config's fields after a dot (`dynamics.max-source-rows` for the field
`dynamics.max_source_rows`; `_` is accepted too). A value is read by the field's annotation:

- `int`, `float`, `str`; a `Literal` one of its choices;
- `bool`: true/yes/1 or false/no/0 (any case); the bare option (`ALGO.OPTION`, no `=`) is true and
  `ALGO.no-OPTION` (the last dotted part negated, as `mobody train` spells it) false;
- `X | None`: `None` or an X (`none` is the string where X is str, as in `mobody train`);
- `tuple[T, ...]`: a comma-separated list of T (`hidden-dims=64,64`).

The config is then built with `dataclasses.replace`, so the Config's own checks (`__post_init__`)
run; every error is a one-line `MobodyError` starting `bad --set for ALGO`.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing

from mobody.errors import MobodyError

BOOL_WORDS = {"true": True, "yes": True, "1": True, "false": False, "no": False, "0": False}


class _BadSetting(Exception):
    """A setting that cannot be read (becomes a `MobodyError` naming the algorithm)."""


def _fields(cls) -> dict[str, tuple[dataclasses.Field, object]]:
    """name -> (field, its resolved annotation) of a Config dataclass (the fields its constructor takes)."""
    hints = typing.get_type_hints(cls)
    return {f.name: (f, hints[f.name]) for f in dataclasses.fields(cls) if f.init}


def option_names(cls, prefix: str = "") -> list[str]:
    """Every option of a Config as `--set` names it (`dynamics.max-source-rows`), nested ones too."""
    names = []
    for name, (_, kind) in _fields(cls).items():
        option = prefix + name.replace("_", "-")
        if dataclasses.is_dataclass(kind):
            names += option_names(kind, option + ".")
        else:
            names.append(option)
    return names


def _resolve(cls, option: str, value: str | None) -> tuple[tuple[str, ...], object, str | None]:
    """(field path, annotation, value text) of an option; `no-X` of a bool field X reads as X=false."""
    parts = option.replace("-", "_").split(".")
    path: list[str] = []
    for i, part in enumerate(parts):
        fields = _fields(cls)
        last = i == len(parts) - 1
        if part not in fields and last and part.startswith("no_"):
            negated = fields.get(part.removeprefix("no_"))
            if negated is not None and negated[1] is bool:
                if value is not None:
                    raise _BadSetting(f"{option} takes no value (it means {_dashed(path, part[3:])}=false)")
                return (*path, part.removeprefix("no_")), bool, "false"
        if part not in fields:
            raise _BadSetting(f"no option {option}{_closest(option, cls, path)}")
        kind = fields[part][1]
        path.append(part)
        if last:
            if dataclasses.is_dataclass(kind):
                raise _BadSetting(f"{option} is a group of options ({option}.*), not one")
            return tuple(path), kind, value
        if not dataclasses.is_dataclass(kind):
            raise _BadSetting(f"no option {option} ({_dashed(path[:-1], part)} has no options under it)")
        cls = kind
    raise _BadSetting(f"no option {option!r}")  # an empty option


def _dashed(path, name: str) -> str:
    return ".".join([*path, name]).replace("_", "-")


def _closest(option: str, cls, path: list[str]) -> str:
    """`; closest: a, b` (the valid names nearest the given one, under the same nested config)."""
    prefix = _dashed(path, "")  # the nested config's names are under their own prefix
    names = [prefix + name for name in option_names(cls)]
    close = difflib.get_close_matches(option.replace("_", "-"), names, n=3, cutoff=0.5)
    if not close:  # nothing near: the nearest there is
        close = difflib.get_close_matches(option.replace("_", "-"), names, n=3, cutoff=0.0)
    return f"; closest: {', '.join(close)} (all: `mobody train --help`)"


def convert(text: str | None, kind, option: str):
    """`text` as a value of the annotation `kind` (None: the option was given without `=VALUE`)."""
    if text is None and kind is bool:
        return True
    if text is None or text == "":
        raise _BadSetting(f"{option} needs a value ({option}=VALUE)")
    try:
        return _value(text, kind)
    except _Expected as expected:
        raise _BadSetting(f"{option}={text}: expected {expected}") from None


class _Expected(Exception):
    """What a value should have been (`an integer`, `one of a, b`)."""


def _value(text: str, kind):
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if kind is bool:
        if text.lower() not in BOOL_WORDS:
            raise _Expected("true or false")
        return BOOL_WORDS[text.lower()]
    if origin in (typing.Union, types.UnionType):
        others = [a for a in args if a is not type(None)]
        if type(None) in args and text == "None":  # as `mobody train` reads it ("none" may be a str)
            return None
        if len(others) != 1:
            raise _Expected(f"a value of {kind} (not readable here)")
        try:
            return _value(text, others[0])
        except _Expected as expected:
            raise _Expected(f"{expected} or None" if type(None) in args else str(expected)) from None
    if origin is typing.Literal:
        if text not in args:
            raise _Expected(f"one of {', '.join(map(str, args))}")
        return text
    if origin is tuple:
        items = [item.strip() for item in text.split(",")]
        kinds = [args[0]] * len(items) if args[-1:] == (Ellipsis,) else list(args)
        if len(items) != len(kinds):
            raise _Expected(f"{len(kinds)} comma-separated values")
        try:
            return tuple(_value(item, k) for item, k in zip(items, kinds, strict=True))
        except _Expected as expected:
            raise _Expected(f"comma-separated values, each {expected}") from None
    if kind is str:
        return text
    if kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            raise _Expected("an integer" if kind is int else "a number") from None
    raise _Expected(f"a value of {kind} (not readable here)")


def _replaced(config, changes: dict[tuple[str, ...], object]):
    """`config` with the changes (field path -> value) made, nested configs rebuilt by `replace`."""
    direct = {path[0]: value for path, value in changes.items() if len(path) == 1}
    nested: dict[str, dict] = {}
    for path, value in changes.items():
        if len(path) > 1:
            nested.setdefault(path[0], {})[path[1:]] = value
    for name, inner in nested.items():
        direct[name] = _replaced(getattr(config, name), inner)
    return dataclasses.replace(config, **direct)


def apply_settings(config, items: tuple[str, ...], what: str):
    """`config` with `OPTION[=VALUE]` items (no algorithm prefix) applied; errors name `what`."""
    changes: dict[tuple[str, ...], object] = {}
    given: dict[tuple[str, ...], str] = {}
    try:
        for item in items:
            option, sep, text = item.partition("=")
            path, kind, text = _resolve(type(config), option, text if sep else None)
            if path in given:
                raise _BadSetting(f"{_dashed(path[:-1], path[-1])} is given twice ({given[path]} and {item})")
            given[path] = item
            changes[path] = convert(text, kind, option)
    except _BadSetting as error:
        raise MobodyError(f"bad --set for {what}: {error}") from None
    if not changes:
        return config
    try:
        return _replaced(config, changes)
    except (ValueError, TypeError, MobodyError) as error:  # the Config's own validation
        raise MobodyError(f"bad --set for {what}: {error}") from None


def parse_settings(algo_name: str, settings: tuple[str, ...]):
    """The algorithm's default Config with this grid's `ALGO.OPTION=VALUE` items for it applied,
    read on the algorithm's own Config (the option names of `mobody train --ALGO.*`)."""
    from mobody.algos.registry import ALGORITHMS

    own = tuple(item.removeprefix(f"{algo_name}.") for item in settings if item.startswith(f"{algo_name}."))
    return apply_settings(ALGORITHMS[algo_name].Config(), own, algo_name)
