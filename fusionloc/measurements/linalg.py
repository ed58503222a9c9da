"""np.linalg.solve and np.linalg.inv for the filter's small float systems (3x3 to 12x12), the same LAPACK
gufuncs without numpy's wrapper, which costs several times the solve itself at that size."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

_SOLVE1: Any = None
_SOLVE: Any = None
_INV: Any = None
try:
    from numpy.linalg import _umath_linalg

    _SOLVE1, _SOLVE, _INV = _umath_linalg.solve1, _umath_linalg.solve, _umath_linalg.inv
except (ImportError, AttributeError):  # pragma: no cover - a numpy without the private module
    pass


def solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.linalg.solve(a, b) for float arrays; a singular ``a`` still raises LinAlgError."""
    if _SOLVE is not None:
        x = (_SOLVE1 if b.ndim == 1 else _SOLVE)(a, b, signature="dd->d")
        if math.isfinite(x.sum()):  # the gufunc returns NaN where np.linalg raises
            return x
    return np.linalg.solve(a, b)


def inv(a: np.ndarray) -> np.ndarray:
    """np.linalg.inv(a) for a float array; a singular ``a`` still raises LinAlgError."""
    if _INV is not None:
        x = _INV(a, signature="d->d")
        if math.isfinite(x.sum()):
            return x
    return np.linalg.inv(a)
