"""Type checks of a dataclass's fields against their annotations, before any check compares the values: a
config value such as "beta=abc" would otherwise fail deep in training."""

from __future__ import annotations

import numbers
from dataclasses import fields
from typing import Any


def field_type_problems(instance) -> list[str]:
    """What is wrong with the types of a frozen dataclass's fields (annotations as strings: "int" is no bool,
    "float" takes an int, "X | None" takes None, "tuple[int, ...]" a non-empty tuple of positive ints, which a
    list given for it is turned into), each in words."""
    wrong = []
    for f in fields(instance):
        value = getattr(instance, f.name)
        if f.type == "tuple[int, ...]":
            if isinstance(value, list):
                value = tuple(value)
                object.__setattr__(instance, f.name, value)
            if not (isinstance(value, tuple) and value and all(is_kind(v, "int") and v >= 1 for v in value)):
                wrong.append(f"{f.name} must be a non-empty tuple of positive ints, not {value!r}")
            continue
        kind, optional = f.type.removesuffix(" | None"), f.type.endswith(" | None")
        if not (optional and value is None) and not is_kind(value, kind):
            wrong.append(f"{f.name} must be {'an' if kind == 'int' else 'a'} {kind}"
                         f"{' or None' if optional else ''}, not {value!r}")
    return wrong


def is_kind(value: Any, kind: str) -> bool:
    """Whether ``value`` is of an annotation's kind: "int" (not a bool), "float" (an int too), "bool" or "str"."""
    if kind == "bool":
        return isinstance(value, bool)
    if isinstance(value, bool):
        return False
    if kind == "int":
        return isinstance(value, numbers.Integral)
    if kind == "float":
        return isinstance(value, numbers.Real)
    return isinstance(value, str) if kind == "str" else True
