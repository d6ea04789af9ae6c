"""Schema-driven checks of parsed TOML tables: unknown keys, types, finite numbers in range.

A schema is a tree of kinds (``Table``, ``Tables``, ``Entries``, ``Text``, ``Texts``,
``Paths``, ``Number``, ``Integer``, ``Numbers``); ``check(schema, value, where, error)`` walks a parsed
TOML value against it and returns the value with numbers as floats and defaults filled in,
or raises ``error`` (a ``VirtualSkinError`` subclass) with a message that names the key
path, what was expected and, for an unknown key, the nearest valid ones. Robot configs,
topic maps and scenarios check their files through it.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from virtualskin.errors import VirtualSkinError

ErrorType = type[VirtualSkinError]


def nearest(name: str, options: Sequence[str]) -> str:
    """``" (did you mean a, b?)"`` naming the options closest to ``name``, or ``""``."""
    close = difflib.get_close_matches(name, list(options), n=3)
    return f" (did you mean {', '.join(close)}?)" if close else ""


def unknown_message(noun: str, name: str, shown: str, options: Sequence[str]) -> str:
    """``unknown <noun> <shown> (did you mean ...?); <noun>s: a, b`` for ``name``."""
    return (f"unknown {noun} {shown}{nearest(name, options)}; {noun}s: "
            + ", ".join(options))


class Kind(Protocol):
    """One node of a schema."""

    @property
    def expected(self) -> str:
        """What a value must be, in words (``a list of strings``)."""

    def check(self, value: Any, path: str, where: str, error: ErrorType) -> Any:
        """The checked value; raises ``error`` naming ``path``."""


def check(schema: Kind, value: Any, where: str, error: ErrorType) -> Any:
    """``value`` checked against ``schema``; ``where`` prefixes every message (the file)."""
    return schema.check(value, "", where, error)


def _fail(error: ErrorType, where: str, path: str, text: str) -> VirtualSkinError:
    return error(f"{where}: {path} {text}" if path else f"{where}: {text}")


def _type_fail(kind: Kind, value: Any, path: str, where: str, error: ErrorType
               ) -> VirtualSkinError:
    return _fail(error, where, path, f"must be {kind.expected}, got {value!r}")


def _child(path: str, key: str, sections: bool) -> str:
    if sections:
        inner = path[1:-1] if path.startswith("[") else path
        return f"[{inner}.{key}]" if inner else f"[{key}]"
    if path.startswith("["):  # a key of a TOML section: "[imu] quaternion"
        return f"{path} {key}"
    return f"{path}.{key}" if path else key


@dataclass(frozen=True)
class Text:
    """A string; ``choices``: the allowed values (any when empty)."""

    choices: tuple[str, ...] = ()
    nonempty: bool = False
    expected: str = "a string"

    def check(self, value: Any, path: str, where: str, error: ErrorType) -> str:
        if not isinstance(value, str):
            raise _type_fail(self, value, path, where, error)
        if self.choices and value not in self.choices:
            raise _fail(error, where, path, f"is '{value}'{nearest(value, self.choices)}; "
                        "choices: " + ", ".join(self.choices))
        if self.nonempty and not value:
            raise _fail(error, where, path, "must not be empty")
        return value


@dataclass(frozen=True)
class Texts:
    """A list of strings (``nonempty``: at least one)."""

    nonempty: bool = False
    expected: str = "a list of strings"

    def check(self, value: Any, path: str, where: str, error: ErrorType) -> tuple[str, ...]:
        if not (isinstance(value, list) and all(isinstance(v, str) for v in value)
                and (value or not self.nonempty)):
            raise _type_fail(self, value, path, where, error)
        return tuple(value)


@dataclass(frozen=True)
class Paths:
    """A string or a non-empty list of strings (field paths), as a tuple."""

    expected: str = "a field path or a list of field paths"

    def check(self, value: Any, path: str, where: str, error: ErrorType) -> tuple[str, ...]:
        if isinstance(value, str):
            return (value,)
        return Texts(nonempty=True, expected=self.expected).check(value, path, where, error)


@dataclass(frozen=True)
class Number:
    """A finite number within a range, as a float.

    ``low``/``high``: bounds (None: unbounded); ``open_low``/``open_high``: exclusive bounds;
    ``choices``: the only allowed values (e.g. a sign, ±1); ``unit``: shown in messages.
    """

    low: float | None = None
    high: float | None = None
    open_low: bool = False
    open_high: bool = False
    choices: tuple[float, ...] = ()
    unit: str = ""
    expected: str = "a number"

    def check(self, value: Any, path: str, where: str, error: ErrorType) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _type_fail(self, value, path, where, error)
        number = float(value)
        if not math.isfinite(number):
            raise _fail(error, where, path, f"must be a finite number, got {value!r}")
        if self.choices and number not in self.choices:
            raise _fail(error, where, path, "must be "
                        + " or ".join(f"{c:g}" for c in self.choices) + f", got {value!r}")
        if not self._inside(number):
            raise _fail(error, where, path, f"must be {self.range_text()}, got {value!r}")
        return number

    def _inside(self, number: float) -> bool:
        if self.low is not None and (number < self.low or (self.open_low and number == self.low)):
            return False
        return not (self.high is not None
                    and (number > self.high or (self.open_high and number == self.high)))

    def range_text(self) -> str:
        """The range in words: ``≥ 0``, ``> 0``, ``in [0, 1]``."""
        unit = f" {self.unit}" if self.unit else ""
        if self.low is not None and self.high is not None:
            lo, hi = "(" if self.open_low else "[", ")" if self.open_high else "]"
            return f"in {lo}{self.low:g}, {self.high:g}{hi}{unit}"
        if self.low is not None:
            return f"{'>' if self.open_low else '≥'} {self.low:g}{unit}"
        if self.high is not None:
            return f"{'<' if self.open_high else '≤'} {self.high:g}{unit}"
        return "finite"


@dataclass(frozen=True)
class Integer:
    """A whole number within ``[low, high]`` (None: unbounded), as an int."""

    low: int | None = None
    high: int | None = None
    expected: str = "an integer"

    def check(self, value: Any, path: str, where: str, error: ErrorType) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _type_fail(self, value, path, where, error)
        if (self.low is not None and value < self.low) or (
                self.high is not None and value > self.high):
            bounds = Number(None if self.low is None else float(self.low),
                            None if self.high is None else float(self.high))
            raise _fail(error, where, path, f"must be {bounds.range_text()}, got {value!r}")
        return value


@dataclass(frozen=True)
class Numbers:
    """A list of ``count`` numbers (any length when None), each checked as ``item``."""

    count: int | None = None
    item: Number = Number()
    meaning: str = ""

    @property
    def expected(self) -> str:
        size = f"{self.count} numbers" if self.count is not None else "numbers"
        return f"a list of {size}" + (f" {self.meaning}" if self.meaning else "")

    def check(self, value: Any, path: str, where: str, error: ErrorType) -> tuple[float, ...]:
        if not isinstance(value, list) or (self.count is not None and len(value) != self.count):
            raise _type_fail(self, value, path, where, error)
        return tuple(self.item.check(v, f"{path}[{i}]", where, error)
                     for i, v in enumerate(value))


@dataclass(frozen=True)
class Table:
    """A table with a fixed set of keys (others are rejected, naming the nearest).

    ``fields``: key -> kind, in the order messages list them. ``required``: keys that must
    be present. ``defaults``: values of absent keys (an absent key with no default is left
    out). ``noun``: what a key is called in messages (``field``, ``key``, ``section``).
    ``sections``: keys print as TOML section headers (``[imu]``).
    """

    fields: Mapping[str, Kind]
    required: tuple[str, ...] = ()
    defaults: Mapping[str, Any] = field(default_factory=dict)
    noun: str = "field"
    sections: bool = False
    expected: str = "a table"

    def check(self, value: Any, path: str, where: str, error: ErrorType) -> dict[str, Any]:
        if not isinstance(value, Mapping):
            raise _type_fail(self, value, path, where, error)
        options = [k + (f".{kind.placeholder}" if isinstance(kind, Entries) and kind.placeholder
                        else "") for k, kind in self.fields.items()]
        for key in value:
            if key not in self.fields:
                shown = f"[{key}]" if self.sections else f"'{key}'"
                text = unknown_message(self.noun, str(key), shown, options)
                raise error(f"{where}: {path}: {text}" if path else f"{where}: {text}")
        for key in self.required:
            if key not in value:
                text = f"missing {self.noun} '{key}'"
                raise error(f"{where}: {path}: {text}" if path else f"{where}: {text}")
        out = dict(self.defaults)
        for key, item in value.items():
            out[key] = self.fields[key].check(item, _child(path, key, self.sections), where,
                                              error)
        return out


@dataclass(frozen=True)
class Tables:
    """An array of tables (``[[name]]``), each checked as ``table``."""

    table: Table
    expected: str = "an array of tables"

    def check(self, value: Any, path: str, where: str, error: ErrorType
              ) -> list[dict[str, Any]]:
        if not isinstance(value, list):
            raise _type_fail(self, value, path, where, error)
        return [self.table.check(item, f"{path}[{i}]", where, error)
                for i, item in enumerate(value)]


@dataclass(frozen=True)
class Entries:
    """A table whose keys are the user's names (joints, sensors), each value one ``kind``.

    ``placeholder``: how messages name a key (``<sensor>``). ``sections``: as for ``Table``.
    """

    kind: Kind
    placeholder: str = ""
    sections: bool = False
    expected: str = "a table"

    def check(self, value: Any, path: str, where: str, error: ErrorType) -> dict[str, Any]:
        if not isinstance(value, Mapping):
            raise _type_fail(self, value, path, where, error)
        return {key: self.kind.check(item, _child(path, key, self.sections), where, error)
                for key, item in value.items()}


def plain(value: Any) -> Any:
    """``value`` made TOML-ready: numpy scalars and arrays as Python numbers and lists, keys as
    strings, None entries of tables dropped (TOML has no null)."""
    import numpy as np  # heavy: `vskin --help` reads this module's neighbours without numpy

    if isinstance(value, Mapping):
        return {str(key): plain(item) for key, item in value.items() if item is not None}
    if isinstance(value, np.ndarray | list | tuple):
        return [plain(item) for item in list(value)]
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value
