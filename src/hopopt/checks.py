"""Input checks shared by every module: arrays of the right shape and finite, with the argument named."""

from __future__ import annotations

import numpy as np


def finite_vector(name: str, value, n: int) -> np.ndarray:
    """`value` as a float array of shape (n,); ValueError naming `name` otherwise or if not finite."""
    array = np.asarray(value, dtype=float)
    if array.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},) (got {array.shape})")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite (got {array})")
    return array


def finite_matrix(name: str, value, shape: tuple[int, int] = (3, 3)) -> np.ndarray:
    """`value` as a float array of `shape`; ValueError naming `name` otherwise or if not finite."""
    array = np.asarray(value, dtype=float)
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape} (got {array.shape})")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite")
    return array
