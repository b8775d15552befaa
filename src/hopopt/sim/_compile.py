"""Compiled evaluation of the plant's CasADi Functions (C code generation + gcc, cached on disk).

The plant's step Functions are SX expressions of a few thousand operations;
CasADi's virtual machine evaluates them in ~15 us, generated C compiled with
`-O1` in ~1 us. `compiled(function)` generates the C source, compiles it once
into a shared library in the cache folder (`cache_dir()`: `$HOPOPT_CACHE_DIR/sim`,
else `$XDG_CACHE_HOME/hopopt/sim`, else `~/.cache/hopopt/sim`), keyed by a hash
of the source, and loads it with
`casadi.external`. It falls back to the SX Function itself (same results,
slower) when no C compiler is found, when compilation fails, or when
`HOPOPT_NO_JIT=1`. A compilation prints one line to stderr (what, and where
it is cached); a cached library is loaded silently. Either way the result is a `casadi.Function` with the
same inputs and outputs; `BufferedCall` evaluates it in place on numpy arrays.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = ["compiled", "BufferedCall", "cache_dir"]

_FLAGS = ("-O1", "-fPIC", "-shared")
_warned = False


def cache_dir() -> Path:
    """`$HOPOPT_CACHE_DIR/sim`, else `$XDG_CACHE_HOME/hopopt/sim`, else `~/.cache/hopopt/sim`."""
    root = os.environ.get("HOPOPT_CACHE_DIR")
    if root:
        return Path(root) / "sim"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "hopopt" / "sim"


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "gcc", "cc", "clang"):
        if name and shutil.which(name):
            return name
    return None


def compiled(function: ca.Function) -> ca.Function:
    """`function` as compiled C (cached), or `function` itself if that is not possible."""
    global _warned
    if os.environ.get("HOPOPT_NO_JIT", "") not in ("", "0"):
        return function
    cc = _compiler()
    if cc is None:
        if not _warned:
            warnings.warn("hopopt.sim: no C compiler found; the plant runs in CasADi's virtual machine (slower)")
            _warned = True
        return function
    name = function.name()
    with tempfile.TemporaryDirectory() as tmp:
        source = Path(tmp) / f"{name}.c"
        cwd = os.getcwd()
        try:
            os.chdir(tmp)  # generate() writes into the working directory
            function.generate(f"{name}.c")
        finally:
            os.chdir(cwd)
        code = source.read_text()
        key = hashlib.sha256((code + " ".join(_FLAGS) + ca.__version__).encode()).hexdigest()[:20]
        folder = cache_dir()
        library = folder / f"{name}_{key}.so"
        if not library.is_file():
            # First use of this function (or a new casadi/source): say so, it takes seconds.
            print(f"compiling {name} (first use, cached in {folder}) ...", file=sys.stderr, flush=True)
            try:
                folder.mkdir(parents=True, exist_ok=True)
                partial = folder / f".{name}_{key}.{os.getpid()}.so"
                subprocess.run(
                    [cc, *_FLAGS, str(source), "-o", str(partial), "-lm"],
                    check=True,
                    capture_output=True,
                    timeout=600,
                )
                os.replace(partial, library)  # atomic: concurrent runs never load a half-written file
            except (OSError, subprocess.SubprocessError) as err:
                if not _warned:
                    warnings.warn(f"hopopt.sim: compiling {name} failed ({err}); using CasADi's virtual machine")
                    _warned = True
                return function
    return ca.external(name, str(library))


class BufferedCall:
    """In-place evaluation of a single-input, single-output dense Function on numpy buffers.

    `arg` is the input array (write into it), `res` the output array, `__call__`
    evaluates. One instance per consumer (the buffers are its workspace).
    """

    def __init__(self, function: ca.Function):
        if function.n_in() != 1 or function.n_out() != 1:
            raise ValueError(f"{function.name()}: BufferedCall needs one input and one output")
        self.function = function
        self.arg = np.zeros(function.nnz_in(0))
        self.res = np.zeros(function.nnz_out(0))
        self._buffer, self._evaluate = function.buffer()
        self._buffer.set_arg(0, memoryview(self.arg))
        self._buffer.set_res(0, memoryview(self.res))

    def __call__(self) -> np.ndarray:
        self._evaluate()
        return self.res
