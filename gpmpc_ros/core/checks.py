"""Argument checks shared by the core's configurations: one meaning of "a number" everywhere.

numpy's scalars count as numbers; bool does not, although Python makes it an int, because
`horizon=True` or `tolerance=False` is always a slip, never a value.
"""
from __future__ import annotations

import numbers


def is_real(value: object) -> bool:
    """Whether `value` is a real number, numpy's included, and not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def is_integer(value: object) -> bool:
    """Whether `value` is an integer, numpy's included, and not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def check_field(ok: bool, name: str, allowed: str, value: object) -> None:
    """A ValueError `NAME: must be ALLOWED, got VALUE` unless `ok`."""
    if not ok:
        raise ValueError(f'{name}: must be {allowed}, got {value!r}')
