"""One compiled-function cache for the package: CasADi Functions as C (gcc, cached on disk), and built Functions per parameter set.

Every numerical CasADi Function the simulator and the controllers evaluate in
their loops (the plants' steps, the HFA's planner / phase / allocation data,
the MPCs' schedule template, leg Jacobians, horizon linearization and
condensed QP data) is an expression of a few dozen to a few tens of
thousands of operations. CasADi's
virtual machine (VM) evaluates them at roughly 10 ns per operation; the same
expression generated to C and compiled runs several times faster.

`compiled(function)` generates the C source of `function` (CasADi's code
generator), compiles it once with the system C compiler into a shared library
in the cache folder (`cache_dir()`: `$HOPOPT_CACHE_DIR/compiled`, else
`$XDG_CACHE_HOME/hopopt/compiled`, else `~/.cache/hopopt/compiled`), named by
a hash of the source, the flags and the CasADi version, and loads it with
`casadi.external`. The result is a `casadi.Function` with the same inputs and
outputs; `BufferedCall` and `hopopt.models._casadi.BufferedFunction` evaluate
it in place on numpy buffers. A compilation prints one line to stderr (what,
and where it is cached); a cached library is loaded silently, and a Function
already compiled in this process is returned from memory (no code
generation). It falls back to `function` itself (same results, slower) when
`enabled` is False, when `HOPOPT_NO_JIT=1`, when no C compiler is found, or
when compilation fails; the last two say so once per process (one line,
a `RuntimeWarning`).

Flags `FLAGS`: `-O1` (on these long straight-line functions -O2 evaluated
5-15 % faster and compiled 40 % slower, measured on the foot target and the
horizon linearization) and `-ffp-contract=off`, as the onboard export
(`hopopt.codegen.bundle`): no fused multiply-add, so the compiled code
performs the VM's IEEE operations in the VM's order. The compiled Functions
are tested equal to the VM on random inputs for every family
(`tests/test_compiled_cache.py`; bit for bit on x86-64, measured).

Parameters are baked into the Functions as constants, so each parameter set
has its own libraries: the first run of a new set compiles (about 2 s for
the HFA's 11 Functions, 10-20 s for an MPC baseline's on the 2-core
machine), later runs load them in milliseconds. For one-off parameter sets
(a sweep over the controller's own parameters) `compiled=False` is cheaper.

`built(kind, key, build)` is the per-parameter-set cache of *built*
Functions: `build()` runs once per (kind, key) in a process and its result is
shared (SX Functions are immutable; every consumer keeps its own evaluation
buffers). `params_key(params)` is the key of everything in `params.robot` and
`params.hfa` (exact float values; `source_path` and the file rows are left
out), a superset of what enters any Function, so two parameter sets share
Functions only when every value that could enter them is equal.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable

import casadi as ca
import numpy as np

__all__ = [
    "FLAGS",
    "compiled",
    "compiled_library",
    "jit_disabled",
    "compiler",
    "cache_root",
    "cache_dir",
    "BufferedCall",
    "built",
    "params_key",
    "canonical_key",
    "compile_workspaces",
    "compiled_nlpsol",
]

FLAGS: tuple[str, ...] = ("-O1", "-ffp-contract=off", "-fPIC", "-shared")

_warned = False
_lock = threading.RLock()
# id(SX function) -> (SX function, compiled function): a Function compiled once is not regenerated.
# The SX Function is kept (its id cannot be reused while it is here); least recently used first out.
_LOADED: OrderedDict[int, tuple[ca.Function, ca.Function]] = OrderedDict()
_LOADED_MAX = 512


def jit_disabled() -> bool:
    """`HOPOPT_NO_JIT` is set to something other than "" or "0": every `compiled()` returns its argument."""
    return os.environ.get("HOPOPT_NO_JIT", "") not in ("", "0")


def cache_root() -> Path:
    """`$HOPOPT_CACHE_DIR`, else `$XDG_CACHE_HOME/hopopt`, else `~/.cache/hopopt` (the package's cache folder)."""
    root = os.environ.get("HOPOPT_CACHE_DIR")
    if root:
        return Path(root)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "hopopt"


def cache_dir() -> Path:
    """Folder of the compiled libraries: `cache_root() / "compiled"`."""
    return cache_root() / "compiled"


def compiler() -> str | None:
    """The C compiler `compiled()` uses: `$CC`, else the first of gcc, cc, clang on the PATH (None: none)."""
    for name in (os.environ.get("CC"), "gcc", "cc", "clang"):
        if name and shutil.which(name):
            return name
    return None


def _warn_once(message: str) -> None:
    global _warned
    if not _warned:
        _warned = True
        warnings.warn(message, RuntimeWarning, stacklevel=3)


def _source(function: ca.Function) -> str:
    """The C source CasADi generates for `function` (no file written)."""
    generator = ca.CodeGenerator(f"{function.name()}.c")
    generator.add(function)
    return generator.dump()


def compiled(function: ca.Function, enabled: bool = True) -> ca.Function:
    """`function` as compiled C (cached on disk and in memory), or `function` itself if disabled or not possible."""
    if not isinstance(function, ca.Function):
        raise TypeError(f"function must be a casadi.Function (got {type(function).__name__})")
    if not enabled or jit_disabled():
        return function
    with _lock:
        hit = _LOADED.get(id(function))
        if hit is not None and hit[0] is function:
            _LOADED.move_to_end(id(function))
            return hit[1]
    library = compiled_library(function)
    if library is None:
        return function
    fast = ca.external(function.name(), str(library))
    with _lock:
        _LOADED[id(function)] = (function, fast)
        while len(_LOADED) > _LOADED_MAX:
            _LOADED.popitem(last=False)
    return fast


def compiled_library(function: ca.Function) -> Path | None:
    """Path of the shared library `compiled(function)` loads (built on first use), or None where it cannot be built.

    The library exports CasADi's C API for the function's name (`name`,
    `name_work`, ...), so other compiled code (`hopopt.sim.compiled_loop`) can
    call the very machine code the Python side evaluates. None when no C
    compiler is found or compilation fails (said once, as in `compiled`);
    `HOPOPT_NO_JIT` is the caller's to check.
    """
    if not isinstance(function, ca.Function):
        raise TypeError(f"function must be a casadi.Function (got {type(function).__name__})")
    cc = compiler()
    if cc is None:
        _warn_once("hopopt: no C compiler found; CasADi Functions run in CasADi's virtual machine (slower, same results)")
        return None
    name = function.name()
    code = _source(function)
    key = hashlib.sha256("\n".join([code, " ".join(FLAGS), ca.__version__]).encode()).hexdigest()[:20]
    folder = cache_dir()
    library = folder / f"{name}_{key}.so"
    if not library.is_file():
        # First use of this function (or a new casadi/source): say so, it can take seconds.
        print(f"compiling {name} (first use, cached in {folder}) ...", file=sys.stderr, flush=True)
        try:
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(prefix="hopopt_cc_") as tmp:
                source = Path(tmp) / f"{name}.c"
                source.write_text(code)
                partial = folder / f".{name}_{key}.{os.getpid()}.{threading.get_ident()}.so"
                subprocess.run([cc, *FLAGS, str(source), "-o", str(partial), "-lm"], check=True, capture_output=True, timeout=1800)
                os.replace(partial, library)  # atomic: concurrent runs never load a half-written file
        except (OSError, subprocess.SubprocessError) as err:
            _warn_once(f"hopopt: compiling {name} failed ({err}); CasADi Functions run in CasADi's virtual machine")
            return None
    return library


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


def compiled_nlpsol(name: str, plugin: str, nlp: dict, options: dict, enabled: bool = True) -> ca.Function:
    """`casadi.nlpsol(name, plugin, nlp, options)` with the NLP's own functions compiled to C (cached on disk).

    The functions the solver evaluates (objective, constraints and the
    derivatives the plugin asks for: `Function.generate_dependencies`) are
    generated once, compiled with `FLAGS` into the cache folder, and the
    solver is created from that library (`casadi.nlpsol(name, plugin, path,
    options)`, a few milliseconds; options that are Functions, e.g.
    `hess_lag`, stay as given). The library is named by a hash of the NLP
    (its SX graph, serialized), the plugin, the options, the flags and the
    CasADi version, so a cache hit needs no code generation. Generating and
    compiling is slow (10 MB of C, a minute or two per NLP at -O1): that
    is said on stderr. Falls back to the interpreted solver like `compiled`
    (`enabled` False, `HOPOPT_NO_JIT=1`, no compiler, failed compile).
    """
    if not enabled or jit_disabled():
        return ca.nlpsol(name, plugin, nlp, options)
    cc = compiler()
    if cc is None:
        _warn_once("hopopt: no C compiler found; CasADi Functions run in CasADi's virtual machine (slower, same results)")
        return ca.nlpsol(name, plugin, nlp, options)
    graph = ca.Function("nlp", [nlp["x"], nlp.get("p", ca.SX(0, 1))], [nlp.get("f", ca.SX(0)), nlp.get("g", ca.SX(0, 1))])
    text = "\n".join([graph.serialize(), plugin, name, canonical_key(options), " ".join(FLAGS), ca.__version__])
    key = hashlib.sha256(text.encode()).hexdigest()[:20]
    folder = cache_dir()
    library = folder / f"{name}_nlp_{key}.so"
    if not library.is_file():
        solver = ca.nlpsol(name, plugin, nlp, options)
        print(f"compiling the NLP functions of {name} (first use, a minute or two, cached in {folder}) ...", file=sys.stderr, flush=True)
        try:
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(prefix="hopopt_cc_") as tmp:
                with _lock:  # generate_dependencies writes into the working directory
                    cwd = os.getcwd()
                    try:
                        os.chdir(tmp)
                        solver.generate_dependencies(f"{name}_nlp.c")
                    finally:
                        os.chdir(cwd)
                partial = folder / f".{name}_nlp_{key}.{os.getpid()}.{threading.get_ident()}.so"
                source = Path(tmp) / f"{name}_nlp.c"
                subprocess.run([cc, *FLAGS, str(source), "-o", str(partial), "-lm"], check=True, capture_output=True, timeout=3600)
                os.replace(partial, library)
        except (OSError, subprocess.SubprocessError, RuntimeError) as err:
            _warn_once(f"hopopt: compiling the NLP functions of {name} failed ({err}); CasADi Functions run in CasADi's virtual machine")
            return solver
    try:
        return ca.nlpsol(name, plugin, str(library), options)
    except RuntimeError as err:  # a plugin that cannot take its functions from a library
        _warn_once(f"hopopt: {plugin} could not load the compiled NLP functions of {name} ({err}); using CasADi's virtual machine")
        return ca.nlpsol(name, plugin, nlp, options)


def compile_workspaces(owner: Any, enabled: bool = True) -> list[str]:
    """Re-point every `BufferedFunction` attribute of `owner` (also inside dict attributes) at `compiled(its function)`.

    For the parts a controller owns but does not build (the allocators, the
    phase machine): their `functions` stay the SX Functions (exported,
    differentiated), only the evaluation workspaces change. Returns the
    attribute names replaced. Nothing changes when `enabled` is False or
    `HOPOPT_NO_JIT=1`.
    """
    from hopopt.models._casadi import BufferedFunction

    replaced: list[str] = []
    if not enabled or jit_disabled():
        return replaced
    for attribute, value in list(vars(owner).items()):
        if isinstance(value, BufferedFunction):
            fast = compiled(value.function)
            if fast is not value.function:
                setattr(owner, attribute, BufferedFunction(fast))
                replaced.append(attribute)
        elif isinstance(value, dict) and value and all(isinstance(v, BufferedFunction) for v in value.values()):
            fast = {k: compiled(v.function) for k, v in value.items()}
            if any(fast[k] is not v.function for k, v in value.items()):
                setattr(owner, attribute, {k: BufferedFunction(fast[k]) for k in value})
                replaced.append(attribute)
    return replaced


# --------------------------------------------------------------------------- #
# Built Functions per parameter set
# --------------------------------------------------------------------------- #

_BUILT: OrderedDict[tuple[str, str], Any] = OrderedDict()
_BUILT_MAX = 64


def canonical_key(value: Any) -> str:
    """An exact, hashable text of `value`: dataclasses field by field, arrays and sequences element by element, floats by `float.hex`."""
    return repr(_canonical(value))


def _canonical(value: Any):
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return (type(value).__qualname__, tuple((f.name, _canonical(getattr(value, f.name))) for f in dataclasses.fields(value)))
    if isinstance(value, np.ndarray):
        return ("ndarray", value.shape, tuple(_canonical(x) for x in value.ravel().tolist()))
    if isinstance(value, (list, tuple)):
        return (type(value).__name__, tuple(_canonical(v) for v in value))
    if isinstance(value, dict):
        return ("dict", tuple(sorted((repr(k), _canonical(v)) for k, v in value.items())))
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value).hex()
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, ca.Function):
        return ("Function", hashlib.sha256(value.serialize().encode()).hexdigest())
    raise TypeError(f"canonical_key: cannot key a {type(value).__name__}")


def params_key(params) -> str:
    """Key of every value of `params.robot` and `params.hfa` (what can enter a Function; not `source_path` or the file rows)."""
    return canonical_key((params.robot, params.hfa))


def built(kind: str, key: str, build: Callable[[], Any]) -> Any:
    """`build()` once per (kind, key) in this process, then the same object (the last `_BUILT_MAX` keys are kept).

    For immutable results only (dicts of SX Functions): callers must not
    modify what they get.
    """
    with _lock:
        hit = _BUILT.get((kind, key))
        if hit is not None:
            _BUILT.move_to_end((kind, key))
            return hit
        value = build()
        _BUILT[(kind, key)] = value
        while len(_BUILT) > _BUILT_MAX:
            _BUILT.popitem(last=False)
        return value
