"""Small helpers shared by every user of CasADi Functions: numpy calls and preallocated buffers."""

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


class BufferedFunction:
    """Evaluate a CasADi Function on preallocated numpy buffers (CasADi `FunctionBuffer`).

    The buffers are allocated once; a call copies the arguments in, evaluates,
    and returns the output arrays (column vectors as (n,), matrices as (r, c)
    in column-major views, scalars as 0-d arrays). The returned arrays are
    overwritten by the next call: copy what must be kept. This is the
    controller's workspace for its Functions: about 1 us per call instead of
    the 10-50 us of the DM/numpy conversion.
    """

    def __init__(self, function: ca.Function):
        if not isinstance(function, ca.Function):
            raise TypeError(f"function must be a casadi.Function (got {type(function).__name__})")
        self.function = function
        self._buffer, self._evaluate = function.buffer()
        self._flat_in: list[np.ndarray] = []
        self._flat_out: list[np.ndarray] = []
        inputs, outputs = [], []
        for i in range(function.n_in()):
            sparsity = function.sparsity_in(i)
            if not sparsity.is_dense():
                raise ValueError(f"{function.name()}: input {function.name_in(i)!r} must be dense")
            flat = np.zeros(sparsity.nnz())
            self._buffer.set_arg(i, memoryview(flat))
            self._flat_in.append(flat)
            inputs.append(self._view(flat, sparsity.shape))
        for i in range(function.n_out()):
            sparsity = function.sparsity_out(i)
            if not sparsity.is_dense():
                raise ValueError(f"{function.name()}: output {function.name_out(i)!r} must be dense")
            flat = np.zeros(sparsity.nnz())
            self._buffer.set_res(i, memoryview(flat))
            self._flat_out.append(flat)
            outputs.append(self._view(flat, sparsity.shape))
        self.inputs: tuple[np.ndarray, ...] = tuple(inputs)
        self.outputs: tuple[np.ndarray, ...] = tuple(outputs)
        self.names_out: tuple[str, ...] = tuple(function.name_out())

    @staticmethod
    def _view(flat: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        rows, cols = shape
        if rows == 1 and cols == 1:
            return flat.reshape(())
        if cols == 1:
            return flat
        return flat.reshape((rows, cols), order="F")

    def __call__(self, *args) -> tuple[np.ndarray, ...]:
        for view, value in zip(self.inputs, args, strict=True):
            view[...] = value
        # SX Functions have no failure mode at run time (a NaN propagates, it
        # does not raise), so the return code is not polled: callers check finiteness.
        self._evaluate()
        return self.outputs

    def as_dict(self) -> dict[str, np.ndarray]:
        """Copies of the last outputs keyed by output name."""
        return {name: np.array(value) for name, value in zip(self.names_out, self.outputs)}
