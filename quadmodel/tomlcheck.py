"""Checks of parsed TOML shared by every file the programs read: flight, vehicle, params,
scenario and campaign files.

A table that is not a table, an unknown key and a value of the wrong type are errors whose
message names the file, the table and the key (``where`` carries the file and the table, e.g.
``flight.toml [safety]``). Ranges stay with the classes that own the values. Imports nothing of
the project, so that every package may use it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import fields
from typing import Any, Literal

#: number: an int or a float (not a bool); vec3: 3 numbers; any: left to the owner
Kind = Literal["number", "integer", "bool", "string", "vec3", "any"]
ErrorType = Callable[[str], Exception]

_TEXT: dict[str, str] = {"number": "a finite number", "integer": "an integer",
                         "bool": "true or false", "string": "a string", "vec3": "3 numbers"}


class TomlError(ValueError):
    """A TOML file is invalid; the message names the file, the table and the key."""


def is_number(value: Any) -> bool:
    """An int or a float, not a bool (TOML's true is an int to Python)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def is_finite(value: Any) -> bool:
    """A finite number."""
    return is_number(value) and math.isfinite(value)


_CHECKS: dict[str, Callable[[Any], bool]] = {
    "number": is_number,
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "bool": lambda v: isinstance(v, bool),
    "string": lambda v: isinstance(v, str),
    "vec3": lambda v: isinstance(v, (list, tuple)) and len(v) == 3 and all(map(is_number, v)),
    "any": lambda v: True,
}


def describe(value: Any) -> str:
    """A value as an error message shows it (tables by their kind, not their contents)."""
    if isinstance(value, dict):
        return f"a table ({', '.join(value) or 'empty'})"
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        return "an array of tables"
    return repr(value)


def table(data: Mapping[str, Any], key: str, where: str,
          error: ErrorType = TomlError) -> dict[str, Any]:
    """``data[key]`` as a table, ``{}`` when absent; anything else is an error naming ``where``
    and ``[key]`` (an array of tables, ``[[key]]``, says so)."""
    value = data.get(key, {})
    if isinstance(value, dict):
        return value
    hint = f" (write [{key}], not [[{key}]])" if describe(value) == "an array of tables" else ""
    raise error(f"{where}: [{key}] must be a table, got {describe(value)}{hint}")


def check_keys(data: Mapping[str, Any], known: Iterable[str], where: str,
               error: ErrorType = TomlError, noun: str = "key") -> None:
    """No key of ``data`` outside ``known``; the error lists the unknown and the known ones."""
    known = sorted(known)
    if unknown := sorted(set(data) - set(known)):
        raise error(f"{where}: unknown {noun}(s) {', '.join(unknown)}; "
                    f"known: {', '.join(known)}")


def problem(value: Any, kind: Kind, what: str) -> str | None:
    """What is wrong with ``value`` as a ``kind`` (None: nothing); ``what`` names it
    (``file [table] key``)."""
    if _CHECKS[kind](value):
        return None
    if kind == "vec3" and isinstance(value, (list, tuple)) and len(value) != 3:
        return f"{what} must have 3 entries, got {len(value)}: {describe(value)}"
    return f"{what} must be {_TEXT[kind]}, got {describe(value)}"


def check_value(value: Any, kind: Kind, what: str, error: ErrorType = TomlError) -> None:
    """``value`` is of ``kind``, else the error of :func:`problem`."""
    if (text := problem(value, kind, what)) is not None:
        raise error(text)


def check_table(data: Mapping[str, Any], schema: Mapping[str, Kind], where: str,
                error: ErrorType = TomlError, noun: str = "key") -> None:
    """Every key of ``data`` in ``schema`` and of its kind."""
    check_keys(data, schema, where, error, noun)
    for key, value in data.items():
        check_value(value, schema[key], f"{where} {key}", error)


#: dataclass annotations (strings under ``from __future__ import annotations``) -> kinds
_ANNOTATION_KINDS: dict[str, Kind] = {
    "float": "number", "int": "integer", "bool": "bool", "str": "string", "Vec3": "vec3",
    "tuple[float, float, float]": "vec3"}


def dataclass_kinds(cls: type) -> dict[str, Kind]:
    """The kind of each field of a dataclass, from its annotation (``X | None`` as X); a
    field of another type is ``any`` (the class checks it)."""
    out: dict[str, Kind] = {}
    for f in fields(cls):
        text = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
        text = text.removesuffix(" | None")
        out[f.name] = _ANNOTATION_KINDS.get(text, "any")
    return out
