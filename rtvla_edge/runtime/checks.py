"""Input checks shared by the runtime's entry points: each names the argument, what was expected
and what was found, and raises `InputError` (never `assert`, which `python -O` removes)."""

from __future__ import annotations

import math
import numbers

import numpy as np

from rtvla_edge.core.errors import InputError


def finite_number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InputError(f"{name}: expected a real number, found {type(value).__name__}")
    if not math.isfinite(value):
        raise InputError(f"{name}: expected a finite number, found {value}")
    return float(value)


def positive_number(name: str, value: object) -> float:
    number = finite_number(name, value)
    if number <= 0:
        raise InputError(f"{name}: expected a number > 0, found {value}")
    return number


def count(name: str, value: object, *, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise InputError(f"{name}: expected an int >= {minimum}, found {value!r}")
    return int(value)


def finite_points(name: str, value: object, *, rows: int | None = None, min_rows: int = 1) -> np.ndarray:
    """`value` as a float64 (N, 2) array of finite (x, y) points: N == rows, or N >= min_rows."""
    try:
        array = np.asarray(value)
    except ValueError as exc:  # ragged nested sequences
        raise InputError(f"{name}: expected an (N, 2) array of numbers, found a ragged {type(value).__name__}") from exc
    if array.dtype.kind not in "iuf":
        raise InputError(f"{name}: expected real numbers, found dtype {array.dtype}")
    wanted = f"({rows}, 2)" if rows is not None else f"(N, 2) with N >= {min_rows}"
    if array.ndim != 2 or array.shape[1] != 2 or (array.shape[0] != rows if rows is not None else array.shape[0] < min_rows):
        raise InputError(f"{name}: expected shape {wanted}, found {array.shape}")
    finite = np.isfinite(array)
    if not finite.all():
        row, col = np.argwhere(~finite)[0]
        raise InputError(f"{name}: expected finite values, found {array[row, col]} at [{row}, {col}]")
    return array.astype(np.float64)
