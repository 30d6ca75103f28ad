"""Configuration tables checked against the dataclasses that hold them (the rig, processing settings).

A dataclass is its own schema: each field's annotation gives the type, ``field(metadata=...)`` the
allowed values, so a field added later is checked without touching this module. Metadata keys:

- ``gt``, ``ge``, ``lt``, ``le``: bounds of a number (of every number inside a tuple);
- ``choices``: the allowed values (strings, usually);
- ``unit``: shown in messages (``"Hz"``, ``"m"``);
- ``port``: an IP port (1-65535); ``nonempty``: a string that must not be empty.

Types understood: ``float`` (an integer is accepted and converted), ``int`` (never a bool or a
float), ``bool``, ``str``, ``X | None``, fixed tuples ``tuple[float, float, float]``, variable ones
``tuple[float, ...]`` and tuples of tuples (``tuple[tuple[float, float], ...]``: time windows), and
nested dataclasses (sub-tables). Every float must be finite. A dataclass may define
``check(self, where)`` for rules across its fields; it runs after the fields are checked.

:func:`from_table` builds a dataclass from a TOML/JSON table (unknown keys refused, lists made
tuples, sub-tables built recursively) and checks it; :func:`check` checks an instance made in code.
Errors are :class:`~aeromap.errors.ConfigError` naming the key, the value found and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from functools import cache

from aeromap.errors import ConfigError

BOUNDS = (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<="))


@cache
def _hints(klass) -> dict:
    return typing.get_type_hints(klass)


def _fields(klass) -> dict:
    hints = _hints(klass)
    return {f.name: (f, hints[f.name]) for f in dataclasses.fields(klass)}


def _optional(annotation) -> tuple[object, bool]:
    """(the type inside ``X | None``, whether None is allowed)."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(annotation)) == 2:
            return args[0], True
    return annotation, False


def _number_words(meta: dict) -> str:
    if meta.get("port"):
        return "from 1 to 65535"
    return " and ".join(f"{sign} {_num(meta[key])}" for key, sign in BOUNDS if key in meta)


def _num(v) -> str:
    return str(v) if isinstance(v, int) else f"{v:g}"


def allowed(annotation, meta: dict) -> str:
    """What a field accepts, in words (for messages and help texts)."""
    inner, optional = _optional(annotation)
    unit = f" ({meta['unit']})" if meta.get("unit") else ""
    if "choices" in meta:
        text = "one of " + ", ".join(str(c) for c in meta["choices"])
    elif inner in (float, int):
        kind = "an integer" if inner is int or meta.get("port") else "a number"
        bounds = _number_words(meta)
        text = f"{kind} {bounds}".strip() + unit
    elif inner is bool:
        text = "true or false"
    elif inner is str:
        text = "a non-empty string" if meta.get("nonempty") else "a string"
    elif typing.get_origin(inner) is tuple:
        args = typing.get_args(inner)
        element = allowed(args[0], {k: v for k, v in meta.items() if k != "unit"})
        if len(args) == 2 and args[1] is Ellipsis:
            text = f"a list, each {element}"
        else:
            text = f"a list of {len(args)}, each {element}"
        text += unit
    elif dataclasses.is_dataclass(inner):
        text = "a table"
    else:
        text = str(inner)
    return text + (" (or absent)" if optional else "")


def problem(annotation, meta: dict, value) -> tuple[object, str | None]:
    """(the value converted to the field's type, None) if it is allowed, else (value, what is wrong)."""
    inner, optional = _optional(annotation)
    if value is None:
        return value, None if optional else "missing"
    if inner is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return value, "not a number"
        value = float(value)
        if not math.isfinite(value):
            return value, "not a finite number"
        return value, _outside(value, meta)
    if inner is int:
        if isinstance(value, bool) or not isinstance(value, int):
            return value, "not an integer"
        if meta.get("port") and not 1 <= value <= 65535:
            return value, "not a port (1-65535)"
        return value, _outside(value, meta)
    if inner is bool:
        return value, None if isinstance(value, bool) else "not true or false"
    if inner is str:
        if not isinstance(value, str):
            return value, "not a string"
        if meta.get("nonempty") and not value.strip():
            return value, "empty"
        return value, _not_a_choice(value, meta)
    if typing.get_origin(inner) is tuple:
        return _tuple_problem(inner, meta, value)
    return value, None


def _outside(value, meta: dict) -> str | None:
    checks = {"gt": value > meta.get("gt", -math.inf), "ge": value >= meta.get("ge", -math.inf),
              "lt": value < meta.get("lt", math.inf), "le": value <= meta.get("le", math.inf)}
    if "choices" in meta:
        return _not_a_choice(value, meta)
    return None if all(checks.values()) else "out of range"


def _not_a_choice(value, meta: dict) -> str | None:
    return None if "choices" not in meta or value in meta["choices"] else "not allowed"


def _tuple_problem(annotation, meta: dict, value) -> tuple[object, str | None]:
    if not isinstance(value, (list, tuple)):
        return value, "not a list"
    args = typing.get_args(annotation)
    variable = len(args) == 2 and args[1] is Ellipsis
    if not variable and len(value) != len(args):
        return value, f"{len(value)} values instead of {len(args)}"
    element_meta = {k: v for k, v in meta.items() if k != "unit"}
    out = []
    for i, item in enumerate(value):
        converted, wrong = problem(args[0] if variable else args[i], element_meta, item)
        if wrong:
            return value, wrong if wrong.startswith("contains") else f"contains {_show(item)}: {wrong}"
        out.append(converted)
    return tuple(out), None


def check(obj, where: str) -> None:
    """Check every field of a dataclass instance (recursively); raise :class:`ConfigError` at the first bad one."""
    for name, (f, annotation) in _fields(type(obj)).items():
        value = getattr(obj, name)
        if dataclasses.is_dataclass(value):
            check(value, f"{where}.{name}")
            continue
        converted, wrong = problem(annotation, f.metadata, value)
        if wrong:
            raise ConfigError(f"{where}.{name} = {_show(value)}: {wrong}; allowed: {allowed(annotation, f.metadata)}")
        if converted is not value:
            object.__setattr__(obj, name, converted)
    rule = getattr(obj, "check", None)
    if callable(rule):
        rule(where)


def from_table(klass, table, where: str, *, built: dict | None = None, keep_unknown: bool = False):
    """An instance of ``klass`` from a table (dict): unknown keys refused (unless ``keep_unknown``),
    lists made tuples, nested dataclass fields built from sub-tables; ``built`` supplies fields the
    caller made itself. Checked with :func:`check` before it is returned."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where} = {_show(table)}: not a table; allowed: a table of settings")
    fields_ = _fields(klass)
    kwargs = dict(built or {})
    for key, value in table.items():
        if key in kwargs:
            continue
        if key not in fields_:
            if keep_unknown:
                continue
            known = ", ".join(sorted(n for n in fields_ if n not in (built or {})))
            raise ConfigError(f"{where}.{key}: unknown key (known: {known})")
        annotation = _optional(fields_[key][1])[0]
        if dataclasses.is_dataclass(annotation):
            kwargs[key] = from_table(annotation, value, f"{where}.{key}")
        else:
            kwargs[key] = as_tuples(value)
    try:
        obj = klass(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:  # a field without default, or a __post_init__ refusing a value
        raise ConfigError(f"{where}: {e}") from None
    check(obj, where)
    return obj


def as_tuples(value):
    if isinstance(value, list):
        return tuple(as_tuples(v) for v in value)
    return value


def _show(value) -> str:
    text = repr(list(value) if isinstance(value, tuple) else value)
    return text if len(text) <= 60 else text[:57] + "..."


def field_spec(klass, name: str) -> tuple[object, dict]:
    """(annotation, metadata) of one field, for checking a command-line value against it."""
    f, annotation = _fields(klass)[name]
    return annotation, dict(f.metadata)


__all__ = ["check", "from_table", "allowed", "problem", "field_spec", "as_tuples"]
