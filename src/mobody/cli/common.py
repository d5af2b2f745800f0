"""What every command module shares: the consoles, number formatting, subcommand naming."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
import typing
from typing import Annotated

import numpy as np
import tyro
from rich.console import Console

# markup off: paths, task names and messages the user typed print as they are ("run[1]" stays
# "run[1]"); the few styled lines pass markup=True and escape what they quote
console = Console(markup=False)
err_console = Console(stderr=True, markup=False)


def fmt(values: np.ndarray) -> str:
    values = np.atleast_1d(values)
    return " ".join(f"{v:.6g}" for v in values)


def subcommand(cls, name: str):
    """`cls` as the subcommand `name` of a command group."""
    return Annotated[cls, tyro.conf.subcommand(name)]


def field_docs(cls) -> dict[str, str]:
    """Each field's docstring (the string literal after its annotation, as tyro reads it), on one line."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    docs = {}
    for node, after in zip(body, [*body[1:], None], strict=True):
        text = getattr(after.value, "value", None) if isinstance(after, ast.Expr) else None
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(text, str):
            docs[node.target.id] = " ".join(text.split())
    return docs


def _shown(value) -> str:
    return f"{value:,}" if isinstance(value, int) and not isinstance(value, bool) else str(value)


def settings_options(cls, presets: dict, skip: tuple[str, ...] = ()) -> list[tuple]:
    """One option per field of the settings dataclass `cls` (`TrainConfig`), as
    `dataclasses.make_dataclass` fields, its help the field's docstring and each preset's value.
    A number is `T | None`, None meaning the preset's; a flag or a choice keeps its type and the
    dataclass's default, and counts as given when it differs from it (`given_settings`)."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    options = []
    for field in dataclasses.fields(cls):
        if field.name in skip:
            continue
        kind = hints[field.name]
        values = {name: getattr(preset.train, field.name) for name, preset in presets.items()}
        if len(set(values.values())) == 1:
            default = f"(default: {_shown(field.default)})"
        else:
            each = ", ".join(f"{name} {_shown(value)}" for name, value in values.items())
            default = f"(default: the preset's: {each})"
        if kind in (int, float):
            kind = kind | None
        arg = tyro.conf.arg(help=docs.get(field.name, ""), help_behavior_hint=default)
        not_given = _not_given(field, hints[field.name])
        options.append((field.name, Annotated[kind, arg], dataclasses.field(default=not_given)))
    return options


def _not_given(field: dataclasses.Field, kind) -> object:
    """A generated option's default, the value that means "not given": None for a number (the
    preset's value stands), the dataclass's own default for a flag or a choice."""
    return None if kind in (int, float) else field.default


def given_settings(options, cls) -> dict:
    """The fields of `cls` that `options` (made with `settings_options`) gives: a number that is
    not None, a flag or choice that differs from `cls`'s default."""
    hints = typing.get_type_hints(cls)
    unset = object()
    values = {field: getattr(options, field.name, unset) for field in dataclasses.fields(cls)}
    return {
        field.name: value
        for field, value in values.items()
        if value is not unset and value != _not_given(field, hints[field.name])
    }
