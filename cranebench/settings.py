"""`key=value` settings: one parser of the pairs and one coercer of a value to its field's type.

Used by `cranebench train --set` and its TOML config (`cranebench.training.config_with_overrides`)
and by perturbation specs and preset files (`cranebench.perturbations`). Each caller words its
own error from the ValueError these raise.
"""

from __future__ import annotations

import math
from typing import Any


def split_pair(item: str) -> tuple[str, str]:
    """`key=value` as (key, value), both stripped, split at the first `=`; ValueError without one."""
    key, eq, value = item.partition("=")
    if not eq:
        raise ValueError(f"expected key=value, got {item!r}")
    return key.strip(), value.strip()


def coerce(value: Any, default: Any) -> Any:
    """`value` (a string from a command line, or a TOML value) as the type of `default`.

    bool: true or false (any case), or a bool; int: a whole number ("3", "3.0", "1e6", 3, 3.0);
    float: a number; tuple: a list, or a comma-separated string, of its first element's type; any
    other default: the string. ValueError if `value` is not one.
    """
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        raise ValueError(f"not true or false: {value!r}")
    if isinstance(default, int):
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                pass
        number = float(value)
        if not math.isfinite(number) or number != int(number):
            raise ValueError(f"not a whole number: {value!r}")
        return int(number)
    if isinstance(default, float):
        return float(value)
    if isinstance(default, tuple):
        items = value if isinstance(value, (list, tuple)) else str(value).split(",")
        element = default[0] if default else ""
        return tuple(coerce(v.strip() if isinstance(v, str) else v, element) for v in items)
    return str(value)


def type_name(default: Any) -> str:
    """How an error names the type of `default`'s field: true or false, whole number, number, string."""
    if isinstance(default, bool):
        return "true or false"
    if isinstance(default, int):
        return "whole number"
    if isinstance(default, float):
        return "number"
    return "list" if isinstance(default, tuple) else "string"
