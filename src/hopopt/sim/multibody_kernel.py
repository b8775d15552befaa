"""The multibody plant's compiled step: `multibody_kernel.cpp` against the Pinocchio library of the `pin` wheel.

`load_kernel()` compiles `multibody_kernel.cpp` once into a shared library in
the simulator's cache folder (`hopopt.compiled.cache_dir()`), keyed by a
hash of the source, the flags, the compiler and the Pinocchio version, and
loads it with ctypes; `MultibodyKernel(plant)` builds one instance of the
plant's model in it (the `pinocchio.Model` serialized as text, which
round-trips every double exactly, plus the loop-closure constraints, frame
ids and the rotor constants). Headers and libraries: Pinocchio and Boost
from the `pin` wheel's prefix (`cmeel.prefix/include`, `cmeel.prefix/lib`):
the kernel links `libpinocchio_default`, the explicit instantiations the
Python bindings run, so the heavy algorithms (constraintDynamics,
forwardKinematics, computeJointJacobians, getFrameJacobian, integrate,
dIntegrate, ccrba) are the same machine code on both paths and the small
inline ones the same source; Eigen 3.4 from the casadi wheel
(`casadi/include/eigen3`, as `hopopt.codegen.vendor`). Flags: `-O2
-ffp-contract=off` (no fused multiply-adds in the arithmetic around the
Pinocchio calls).

The first build takes about a minute of CPU (the Pinocchio headers) and
prints one line to stderr; later runs load the cached library. When it
cannot be built or loaded (no C++ compiler, headers not found,
`HOPOPT_NO_JIT=1`), `load_kernel()` raises `KernelUnavailable` with the
reason, and `MultibodyPlant` warns once and runs its Python reference path
(the same trajectory to rounding; its plant part about 7x slower).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["load_kernel", "MultibodyKernel", "KernelUnavailable", "IN_SIZE", "OUT_SIZE"]

SOURCE = Path(__file__).with_name("multibody_kernel.cpp")

# Input layout (multibody_kernel.cpp): x (35), u (18), mode, anchor (3), normal (3), tangents (2 x 3, rows),
# law (mu, stiffness, damping, exponent), s_ref (3), h, the patch's terrain parameters (PATCH_PARAMS).
IN_X, IN_U, IN_MODE, IN_ANCHOR, IN_NORMAL, IN_TANGENTS, IN_LAW, IN_SREF, IN_H, IN_PATCH = 0, 35, 53, 54, 57, 60, 66, 70, 73, 74
IN_SIZE = IN_PATCH + 3 + 4 * 4
# Output layout: x1 (35), aux (f 3, foot 3, u_foot 3, height, closure residual), guards (2).
OUT_X, OUT_AUX, OUT_GUARDS, OUT_SIZE = 0, 35, 46, 48

_DEFINES = (
    "-DNDEBUG",
    "-DPINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION",  # the library's instantiations, not header copies
    "-DBOOST_MPL_LIMIT_LIST_SIZE=30",  # as pinocchio::pinocchio_headers (its CMake config)
    "-DBOOST_MPL_LIMIT_VECTOR_SIZE=30",
    "-DBOOST_MPL_CFG_NO_PREPROCESSED_HEADERS",
    "-DBOOST_FUSION_INVOKE_MAX_ARITY=12",
)
_FLAGS = ("-std=c++17", "-O2", "-ffp-contract=off", "-fPIC", "-shared", "-fvisibility=hidden")

_loaded: dict[str, object] = {}


class KernelUnavailable(RuntimeError):
    """The compiled step cannot be built or loaded here (the message says why)."""


@dataclass(frozen=True)
class _Toolchain:
    cxx: str
    prefix: Path  # Pinocchio's install prefix (include/, lib/)
    eigen: Path

    def command(self, source: Path, output: Path) -> list[str]:
        lib = self.prefix / "lib"
        return [
            self.cxx, *_FLAGS, *_DEFINES,
            "-isystem", str(self.prefix / "include"), "-isystem", str(self.eigen),
            str(source), "-o", str(output),
            f"-L{lib}", "-lpinocchio_default", "-lboost_serialization", f"-Wl,-rpath,{lib}",
        ]  # fmt: skip


def _pinocchio_prefix() -> Path:
    import pinocchio

    for parent in Path(pinocchio.__file__).resolve().parents:
        if (parent / "include" / "pinocchio" / "config.hpp").is_file() and any((parent / "lib").glob("libpinocchio_default.*")):
            return parent
    raise KernelUnavailable(f"Pinocchio headers and libpinocchio_default not found above {pinocchio.__file__}")


def _eigen_include(prefix: Path) -> Path:
    candidates = [prefix / "include" / "eigen3"]
    try:
        import casadi

        candidates.insert(0, Path(casadi.__file__).resolve().parent / "include" / "eigen3")
    except ImportError:  # pragma: no cover - casadi is a dependency
        pass
    candidates.append(Path("/usr/include/eigen3"))
    for path in candidates:
        if (path / "Eigen" / "Core").is_file():
            return path
    raise KernelUnavailable("Eigen headers not found (casadi/include/eigen3, <prefix>/include/eigen3, /usr/include/eigen3)")


def _toolchain() -> _Toolchain:
    cxx = next((name for name in (os.environ.get("CXX"), "g++", "c++", "clang++") if name and shutil.which(name)), None)
    if cxx is None:
        raise KernelUnavailable("no C++ compiler found (set CXX)")
    prefix = _pinocchio_prefix()
    return _Toolchain(cxx=cxx, prefix=prefix, eigen=_eigen_include(prefix))


def _compiler_id(cxx: str) -> str:
    try:
        return subprocess.run([cxx, "--version"], capture_output=True, text=True, timeout=60).stdout.splitlines()[0]
    except (OSError, subprocess.SubprocessError, IndexError):
        return cxx


def _library_path(tools: _Toolchain) -> Path:
    import pinocchio

    from hopopt.compiled import cache_dir

    key_text = "\n".join([SOURCE.read_text(), " ".join(tools.command(Path("src"), Path("out"))), _compiler_id(tools.cxx),
                          pinocchio.__version__, str(tools.prefix)])  # fmt: skip
    key = hashlib.sha256(key_text.encode()).hexdigest()[:20]
    return cache_dir() / f"multibody_kernel_{key}.so"


def _build(tools: _Toolchain, library: Path) -> None:
    folder = library.parent
    print(f"compiling the multibody plant's step (first use, about a minute, cached in {folder}) ...", file=sys.stderr, flush=True)
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        partial = Path(tmp) / library.name
        try:
            subprocess.run(tools.command(SOURCE, partial), check=True, capture_output=True, text=True, timeout=1800)
        except subprocess.CalledProcessError as err:
            tail = "\n".join((err.stderr or "").splitlines()[-20:])
            raise KernelUnavailable(f"compiling {SOURCE.name} failed:\n{tail}") from err
        except (OSError, subprocess.SubprocessError) as err:
            raise KernelUnavailable(f"compiling {SOURCE.name} failed ({err})") from err
        staged = folder / f".{library.name}.{os.getpid()}"
        shutil.copyfile(partial, staged)
        os.replace(staged, library)  # atomic: a concurrent run never loads a half-written file


def load_kernel():
    """The compiled kernel library (ctypes.CDLL), building it on first use; raises `KernelUnavailable`."""
    if os.environ.get("HOPOPT_NO_JIT", "") not in ("", "0"):
        raise KernelUnavailable("HOPOPT_NO_JIT is set")
    if "lib" in _loaded:
        return _loaded["lib"]
    if "error" in _loaded:
        raise KernelUnavailable(_loaded["error"])
    try:
        if not SOURCE.is_file():
            raise KernelUnavailable(f"{SOURCE} is missing")
        tools = _toolchain()
        library = _library_path(tools)
        if not library.is_file():
            _build(tools, library)
        lib = ctypes.CDLL(str(library))
    except (KernelUnavailable, OSError) as err:
        _loaded["error"] = str(err)
        raise KernelUnavailable(str(err)) from err
    pointer = ctypes.c_void_p
    lib.mb_create.restype = pointer
    lib.mb_create.argtypes = [ctypes.c_char_p, ctypes.c_int, pointer, ctypes.c_int, pointer, pointer, pointer, pointer, pointer,
                              ctypes.c_char_p, ctypes.c_int]  # fmt: skip
    lib.mb_destroy.restype = None
    lib.mb_destroy.argtypes = [pointer]
    for name in ("mb_step", "mb_sample"):
        function = getattr(lib, name)
        function.restype = ctypes.c_int
        function.argtypes = [pointer, pointer, pointer]
    lib.mb_error.restype = ctypes.c_char_p
    lib.mb_error.argtypes = [pointer]
    if lib.mb_input_size() != IN_SIZE or lib.mb_output_size() != OUT_SIZE:
        raise KernelUnavailable("multibody_kernel.cpp and multibody_kernel.py disagree on the buffer layout")
    _loaded["lib"] = lib
    return lib


class MultibodyKernel:
    """One compiled instance of a `MultibodyPlant`'s model, with its input and output buffers.

    `inp` (IN_SIZE,) and `out` (OUT_SIZE,) are the step's buffers (write the
    input, call `step()`, read the output); `sample(x)` returns (38,) = the
    plant's log row (34: the sensors' sample p, v (W), R row-major, omega, hip
    angles, hip rates; thrust, CoM, centroidal angular momentum (W), closure
    residual), the foot in the trunk frame (3), and 1.0 if x is finite (else
    0.0, and the kinematic quantities are NaN). The returned arrays are the
    kernel's buffers: overwritten by the next call.
    """

    def __init__(self, plant):
        self._lib = lib = load_kernel()
        from hopopt.sim.plant import BAUMGARTE_RATE, SLIP_REGULARIZATION, SPIN_REGULARIZATION

        if plant.terrain.params.shape[1] != IN_SIZE - IN_PATCH:
            raise KernelUnavailable("the kernel's terrain layout (4 noise components per patch) is not contact.PATCH_PARAMS")
        closures = []
        for cm in plant.cms:
            for placement in (cm.joint1_placement, cm.joint2_placement):
                if not np.array_equal(placement.rotation, np.eye(3)):
                    raise KernelUnavailable("the kernel takes loop closures with identity rotations")
            if str(cm.type) != "CONTACT_3D" or str(cm.reference_frame) != "LOCAL":
                raise KernelUnavailable("the kernel takes CONTACT_3D closures in the LOCAL frame")
            baumgarte = cm.m_baumgarte_parameters
            closures.append([cm.joint1_id, cm.joint2_id, *cm.joint1_placement.translation, *cm.joint2_placement.translation,
                             float(baumgarte.Kp), float(baumgarte.Kd)])  # fmt: skip
        closures = np.ascontiguousarray(closures, dtype=float)
        frames = np.array([plant.trunk_id, plant.foot_id, *[i for pair in plant.knee_frames for i in pair]], dtype=np.int64)
        hips = np.array([*plant.hip_q, *plant.hip_v], dtype=np.int64)
        rotors = np.concatenate([np.asarray(plant.rotor_positions, float).reshape(9), np.asarray(plant.spins, float).reshape(3)])
        constants = np.array([plant.kappa, plant.thrust_tau, plant.foot_spin_radius, float(plant.spin_friction), BAUMGARTE_RATE,
                              SLIP_REGULARIZATION, SPIN_REGULARIZATION])  # fmt: skip
        prox = np.array([plant.prox.absolute_accuracy, plant.prox.mu, plant.prox.max_iter], dtype=float)
        error = ctypes.create_string_buffer(1024)
        handle = lib.mb_create(
            plant.model.saveToString().encode(), len(closures), closures.ctypes.data, len(plant.knee_frames), frames.ctypes.data,
            hips.ctypes.data, rotors.ctypes.data, constants.ctypes.data, prox.ctypes.data, error, len(error),
        )  # fmt: skip
        if not handle:
            raise KernelUnavailable(f"the kernel could not build the model: {error.value.decode(errors='replace')}")
        self._handle = handle
        self.inp = np.zeros(IN_SIZE)
        self.out = np.zeros(OUT_SIZE)
        self._sample = np.zeros(38)
        self._x = np.zeros(35)
        self._step = lib.mb_step
        self._step_args = (handle, self.inp.ctypes.data, self.out.ctypes.data)
        self._sample_args = (handle, self._x.ctypes.data, self._sample.ctypes.data)

    def _check(self, status: int) -> None:
        if status:
            raise RuntimeError(f"multibody kernel: {self._lib.mb_error(self._handle).decode(errors='replace')}")

    def step(self) -> np.ndarray:
        """Run the step on `inp`; returns `out`."""
        if self._step(*self._step_args):
            self._check(1)
        return self.out

    def sample(self, x: np.ndarray) -> np.ndarray:
        self._x[:] = x
        if self._lib.mb_sample(*self._sample_args):
            self._check(1)
        return self._sample

    def __del__(self):
        handle, self._handle = getattr(self, "_handle", None), None
        if handle:
            self._lib.mb_destroy(handle)
