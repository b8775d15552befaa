"""Small helpers shared by the CasADi models: numpy calls of named Functions."""

from __future__ import annotations

import casadi as ca
import numpy as np


def numpy_call(function: ca.Function):
    """Wrap a CasADi Function so it takes array-likes and returns numpy arrays.

    Vector outputs (n x 1) come back as shape (n,), matrices as (n, m), scalars
    as float. A single output is returned alone; several come back as a dict
    keyed by the Function's output names.
    """
    names = function.name_out()

    def convert(dm: ca.DM):
        array = np.asarray(dm.full() if isinstance(dm, ca.DM) else dm, dtype=float)
        if array.shape == (1, 1):
            return float(array[0, 0])
        if array.ndim == 2 and array.shape[1] == 1:
            return array[:, 0]
        return array

    def call(*args):
        out = function(*args)
        if len(names) == 1:
            return convert(out)
        return {name: convert(value) for name, value in zip(names, out)}

    call.__name__ = function.name()
    call.__doc__ = f"numpy call of CasADi Function {function.name()!r}: {function}"
    call.function = function
    return call
