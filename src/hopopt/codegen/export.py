"""Export of the onboard HFA: the C of the CasADi Functions, the constants, the C++ runtime, the build and its headers.

`export_onboard(params, out_dir)` writes a folder that builds with only a
C99/C++17 compiler and GNU binutils (no Python; see its README.md):

* `hfa_generated.c`, `hfa_generated.h`: `ca.CodeGenerator` C code of every
  Function an `HFAController` step evaluates (`FUNCTION_NAMES`, from
  `HFAController(params).functions`), parameters baked in as constants;
* `hfa_config.h`: the constants the glue needs outside the Functions
  (tau_max for the flight torque flag, T_base / 3, the default h_des, the
  nominal held foot target and its IK, the stance QP row count, the
  friction coefficient of the disk finish, the default
  solver settings `EPS_ABS` / `MAX_ITER` of `hopopt.hfa.allocation`, the
  fingerprint), each float written with `repr` (shortest round trip, so the C
  double is the Python double);
* the runtime sources `hfa_runtime.hpp`, `hfa_runtime.cpp`, the QP solvers
  `hfa_disk_qp.hpp`, `hfa_small_qp.hpp` (default build) and
  `hfa_proxsuite_qp.hpp` (`HFA_SOLVER=proxsuite`), `hfa_arena.h`,
  `hfa_arena.cpp`, `hfa_replay.cpp` (copied from the package's `codegen/runtime/`);
* `build.sh`, `CMakeLists.txt`, `cmake/aarch64-linux-gnu.cmake`: the build
  (`hopopt.codegen.bundle`, relative paths only, tools overridable);
* `third_party/`: the ProxSuite and Eigen headers the runtime includes, with
  their licenses (`hopopt.codegen.vendor`);
* `README.md`: the C API's inputs and outputs (units, frames, shapes, byte
  offsets), the build and the replay file format (`hopopt.codegen.readme`);
* `hfa_manifest.json` (written last): fingerprint, Function names, versions.

The fingerprint is the SHA-256 of the generated code, the constants, the
runtime sources and the build description (build.sh, CMakeLists.txt): the
library built from a folder reports it (`hfa_fingerprint()`), and
`OnboardHFAController` refuses a library whose fingerprint is not the one its
own parameters produce. Every file is written whole or not at all (a
temporary file renamed into place; `third_party/` as one folder).
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Callable

import casadi as ca
import numpy as np

from hopopt.codegen.bundle import (
    BUILD_SCRIPT_NAME,
    CMAKE_NAME,
    CONFIG_NAME,
    GENERATED_NAME,
    MANIFEST_NAME,
    RUNTIME_SOURCES,
    TOOLCHAIN_NAME,
    render_build_script,
    render_cmakelists,
    render_toolchain,
)
from hopopt.codegen.readme import README_NAME, render_readme
from hopopt.codegen.vendor import THIRD_PARTY, collect_headers, write_third_party
from hopopt.fileio import write_text_atomically
from hopopt.hfa.allocation import EPS_ABS, MAX_ITER
from hopopt.hfa.controller import HFAController
from hopopt.models.leg3rsr import Leg3RSR
from hopopt.params import Params

__all__ = [
    "FUNCTION_NAMES",
    "GENERATED_NAME",
    "CONFIG_NAME",
    "MANIFEST_NAME",
    "RUNTIME_SOURCES",
    "ExportResult",
    "RenderedSources",
    "render_sources",
    "export_onboard",
    "fingerprint",
]

# Every Function the Python step evaluates (HFAController docstring, "Onboard twin").
FUNCTION_NAMES: tuple[str, ...] = (
    "hfa_phase_transition",
    "hfa_leg_state",
    "hfa_vertical_force",
    "hfa_attitude_moment",
    "hfa_foot_target",
    "hfa_flight_joint_pd",
    "hfa_flight_residual",
    "hfa_stance_qp_data",
    "hfa_stance_force_output",
    "hfa_propeller_qp_data",
    "hfa_propeller_output",
)



@dataclass(frozen=True)
class RenderedSources:
    """Every exported file's text by file name, and the fingerprint over them."""

    files: dict[str, str]
    fingerprint: str


@dataclass(frozen=True)
class ExportResult:
    """What `export_onboard` wrote.

    out_dir: the folder; files: the folder's own files (sources, build,
    README, manifest last), in write order; third_party: the copied headers
    and license texts under `out_dir/third_party`; functions, fingerprint;
    n_bytes: the size of all of them; proxsuite_version, eigen_version: of
    the copied headers.
    """

    out_dir: Path
    files: tuple[Path, ...]
    functions: tuple[str, ...]
    fingerprint: str
    third_party: tuple[Path, ...] = ()
    n_bytes: int = 0
    proxsuite_version: str = ""
    eigen_version: str = ""


def _check_params(params) -> Params:
    if not isinstance(params, Params):
        raise TypeError(f"params must be hopopt.params.Params, as returned by hopopt.params.load() (got {type(params).__name__})")
    return params


def _c_double(value: float) -> str:
    value = float(value)
    if not np.isfinite(value):
        raise ValueError(f"cannot write the non-finite constant {value!r} to C")
    text = repr(value)
    # repr is the shortest string that round-trips; make it a C double literal.
    return text if any(c in text for c in ".eE") else text + ".0"


def _c_array(values) -> str:
    return "{" + ", ".join(_c_double(v) for v in np.asarray(values, dtype=float).ravel()) + "}"


def _config_body(params: Params) -> str:
    limits = params.robot.limits
    l0 = params.robot.l0
    p_foot_nominal = np.array([0.0, 0.0, -l0])
    # The Python controller's held target before the first flight: (0, 0, -l0) and its IK.
    q_nominal = Leg3RSR(params).ik(p_foot_nominal)
    lines = [
        "/* Constants of one parameter set for the onboard HFA runtime; written by hopopt.codegen.export. */",
        "#ifndef HOPOPT_HFA_CONFIG_H",
        "#define HOPOPT_HFA_CONFIG_H",
        f"/* parameter file: {Path(params.source_path).name} */",
        f"#define HFA_RATE_HZ {_c_double(params.hfa.rate_hz)}",
        f"#define HFA_TAU_MAX {_c_double(limits.tau_max)}  /* N m, flight torque-bound flag */",
        f"#define HFA_T_BASE_PER_ROTOR {_c_double(limits.T_base / 3.0)}  /* N, safe thrust per rotor */",
        f"#define HFA_H_DES_DEFAULT {_c_double(params.hfa.h_des)}  /* m, Command(h_des=None) */",
        f"#define HFA_STANCE_N_IN {int(params.hfa.friction_polygon_sides) + 3}  /* polygon rows + 3 torque rows */",
        f"#define HFA_MU {_c_double(limits.mu)}  /* friction coefficient: the disk ||y|| <= mu of the stance QP */",
        f"#define HFA_EPS_ABS_DEFAULT {_c_double(EPS_ABS)}",
        f"#define HFA_MAX_ITER_DEFAULT {int(MAX_ITER)}",
        f"#define HFA_P_FOOT_NOMINAL {_c_array(p_foot_nominal)}  /* m, body */",
        f"#define HFA_Q_NOMINAL {_c_array(q_nominal)}  /* rad, IK of HFA_P_FOOT_NOMINAL */",
    ]
    return "\n".join(lines) + "\n"


def _runtime_text(name: str) -> str:
    return (resources.files("hopopt.codegen") / "runtime" / name).read_text(encoding="utf-8")


# Build files covered by the fingerprint (they set the compile flags); the toolchain example and README are not.
_BUILD_FILES = {BUILD_SCRIPT_NAME: render_build_script, CMAKE_NAME: render_cmakelists}


def render_sources(params: Params) -> RenderedSources:
    """All exported files but the README and the copied headers, as text (nothing written), with the fingerprint."""
    params = _check_params(params)
    functions = HFAController(params).functions
    missing = [name for name in FUNCTION_NAMES if name not in functions]
    extra = sorted(set(functions) - set(FUNCTION_NAMES))
    if missing or extra:
        # The runtime's glue calls exactly these; a change in hfa/ must be mirrored in the runtime.
        raise ValueError(f"HFAController Functions changed: missing {missing}, unknown {extra}; update hopopt.codegen")
    generator = ca.CodeGenerator(f"{GENERATED_NAME}.c", {"with_header": True})
    for name in FUNCTION_NAMES:
        generator.add(functions[name])
    with tempfile.TemporaryDirectory(prefix="hopopt_codegen_") as tmp:
        generator.generate(tmp + "/")
        generated_c = (Path(tmp) / f"{GENERATED_NAME}.c").read_text(encoding="utf-8")
        generated_h = (Path(tmp) / f"{GENERATED_NAME}.h").read_text(encoding="utf-8")
    body = _config_body(params)
    runtime = {name: _runtime_text(name) for name in RUNTIME_SOURCES}
    build = {name: render() for name, render in _BUILD_FILES.items()}
    digest = hashlib.sha256()
    for text in (generated_c, generated_h, body, *runtime.values(), *build.values()):
        digest.update(text.encode("utf-8"))
        digest.update(b"\0")
    fingerprint_hex = digest.hexdigest()
    config = body.replace(
        "#define HOPOPT_HFA_CONFIG_H\n",
        f'#define HOPOPT_HFA_CONFIG_H\n#define HFA_FINGERPRINT "{fingerprint_hex}"\n',
        1,
    ) + "#endif /* HOPOPT_HFA_CONFIG_H */\n"
    files = {
        f"{GENERATED_NAME}.c": generated_c,
        f"{GENERATED_NAME}.h": generated_h,
        CONFIG_NAME: config,
        **runtime,
        **build,
        TOOLCHAIN_NAME: render_toolchain(),
    }
    return RenderedSources(files=files, fingerprint=fingerprint_hex)


def fingerprint(params: Params) -> str:
    """Fingerprint of the sources `export_onboard(params, ...)` would write (nothing written)."""
    return render_sources(params).fingerprint


def _say(verbose: bool) -> Callable[[str], None]:
    if not isinstance(verbose, bool):
        raise TypeError(f"verbose must be a bool (got {type(verbose).__name__})")
    return (lambda line: print(line, flush=True)) if verbose else (lambda line: None)


def export_onboard(params: Params, out_dir, *, verbose: bool = False) -> ExportResult:
    """Write the self-contained onboard folder for `params` into `out_dir` (created if needed; see the module docstring).

    verbose: print a line to stdout (flushed) before each step. Existing
    files of the same names are replaced (each whole); `third_party/` is
    replaced as a whole; build outputs of an earlier build are left (build.sh
    rebuilds every object).
    """
    params = _check_params(params)
    say = _say(verbose)
    if not isinstance(out_dir, (str, Path)):
        raise TypeError(f"out_dir must be a path (got {type(out_dir).__name__})")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir {str(out)!r} exists and is not a folder")
    third_party = out / THIRD_PARTY
    if (third_party.exists() or third_party.is_symlink()) and (third_party.is_symlink() or not third_party.is_dir()):
        raise ValueError(f"{third_party} exists and is not a folder; remove it to export here")
    say(f"generating the C code of the {len(FUNCTION_NAMES)} CasADi Functions of the HFA controller ...")
    rendered = render_sources(params)
    say("finding the ProxSuite and Eigen headers the runtime includes ...")
    vendored = collect_headers({name: rendered.files[name] for name in RUNTIME_SOURCES})
    out.mkdir(parents=True, exist_ok=True)
    readme = render_readme(
        params=params,
        fingerprint=rendered.fingerprint,
        runtime_header=rendered.files["hfa_runtime.hpp"],
        proxsuite_version=vendored.proxsuite_version,
        eigen_version=vendored.eigen_version,
    )
    texts = {**rendered.files, README_NAME: readme}
    say(f"writing the sources, build.sh, CMakeLists.txt and README.md to {out} ...")
    written = [write_text_atomically(out / name, text) for name, text in texts.items()]
    say(
        f"copying {len(vendored.headers)} headers (ProxSuite {vendored.proxsuite_version}, Eigen {vendored.eigen_version}, "
        f"{vendored.n_bytes / 1e6:.1f} MB with their licenses) into {out / THIRD_PARTY} ..."
    )
    third_party = write_third_party(out, vendored)
    manifest = {
        "fingerprint": rendered.fingerprint,
        "functions": list(FUNCTION_NAMES),
        "parameter_file": Path(params.source_path).name,
        "casadi_version": ca.__version__,
        "proxsuite_version": vendored.proxsuite_version,
        "eigen_version": vendored.eigen_version,
        "files": sorted(texts),
        "third_party_files": len(third_party),
    }
    written.append(write_text_atomically(out / MANIFEST_NAME, json.dumps(manifest, indent=2) + "\n"))
    n_bytes = sum(path.stat().st_size for path in (*written, *third_party))
    return ExportResult(
        out_dir=out,
        files=tuple(written),
        functions=FUNCTION_NAMES,
        fingerprint=rendered.fingerprint,
        third_party=third_party,
        n_bytes=n_bytes,
        proxsuite_version=vendored.proxsuite_version,
        eigen_version=vendored.eigen_version,
    )
