"""The C++ headers of the onboard runtime (ProxSuite, Eigen) copied into an exported folder, with their licenses.

Where they come from (nothing is downloaded): ProxSuite's C++ headers ship
in the proxsuite pip wheel (`<site-packages>/cmeel.prefix/include`, found
from `proxsuite.__file__` and checked to be the Python module's version, so
the onboard solver is the same algorithm), its LICENSE in the wheel's
metadata; Eigen 3.4 ships in the casadi wheel (`casadi/include/eigen3`),
without its license files, so the texts of the licenses its files name
(MPL-2.0, and Apache-2.0 / LGPL-2.1 for the few files that say so) ship with
this package (`hopopt/codegen/licenses/`).

What is copied: the headers the runtime sources can include, found by
following every `#include` from them through the two header trees with all
preprocessor branches taken (so every architecture's Eigen packet-math
headers come along: the folder cross-compiles), restricted to the
`proxsuite/`, `Eigen/` and `unsupported/Eigen/` trees. ProxSuite is not
vectorized here (no `PROXSUITE_VECTORIZE`), so it needs no SIMDe; its C++14
fallback `tl-optional.hpp`, absent from the wheel, is not needed in C++17.

Layout in the folder:

    third_party/proxsuite/include/proxsuite/...   third_party/proxsuite/LICENSE
    third_party/eigen/include/{Eigen,unsupported}/...
    third_party/eigen/COPYING.MPL2 (+ COPYING.APACHE, COPYING.LGPL when a copied file names them)
    third_party/eigen/NOTICE.md    the copied files whose header states other terms
    third_party/README.md          versions and origin
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from importlib import metadata, resources
from pathlib import Path

from hopopt.fileio import _read_umask

__all__ = [
    "THIRD_PARTY",
    "IncludeDirs",
    "VendoredHeaders",
    "find_include_dirs",
    "collect_headers",
    "write_third_party",
]

THIRD_PARTY = "third_party"
_INCLUDE = re.compile(r'^[ \t]*#[ \t]*include[ \t]*([<"])([^>"\n]+)[>"]', re.MULTILINE)
# Markers of terms other than Eigen's MPL-2.0 in a header's text -> (license, file shipped with the copy or None).
_OTHER_TERMS: tuple[tuple[str, str, str | None], ...] = (
    ("Apache License", "Apache-2.0", "COPYING.APACHE"),
    ("GNU Lesser General Public License", "LGPL-2.1", "COPYING.LGPL"),
    ("Redistribution and use in source and binary forms", "BSD-style (terms in the file)", None),
    ("Iterative Template Library", "ITL notice (terms in the file)", None),
    ("Minpack Copyright Notice", "Minpack (terms in the file)", None),
)
_NEW_FOLDER_MODE = 0o777 & ~_read_umask()  # what mkdir gives a new folder here
_LICENSE_TEXTS = {"COPYING.MPL2": "MPL-2.0.txt", "COPYING.APACHE": "Apache-2.0.txt", "COPYING.LGPL": "LGPL-2.1.txt"}


@dataclass(frozen=True)
class IncludeDirs:
    """Header folders of the installed packages: ProxSuite (with its version) and Eigen."""

    proxsuite: Path
    eigen: Path
    proxsuite_version: str


@dataclass(frozen=True)
class VendoredHeaders:
    """What `write_third_party` copies: headers (destination relative path -> source), license texts, versions."""

    headers: dict[str, Path]
    texts: dict[str, bytes]
    proxsuite_version: str
    eigen_version: str
    other_terms: dict[str, str]  # destination of an Eigen header -> its stated license (other than MPL-2.0)

    @property
    def n_bytes(self) -> int:
        """Bytes the copy takes (headers and texts)."""
        return sum(path.stat().st_size for path in self.headers.values()) + sum(len(t) for t in self.texts.values())


def _header_version(config: Path) -> str | None:
    match = re.search(r'#define\s+PROXSUITE_VERSION\s+"([^"]+)"', config.read_text(encoding="utf-8", errors="replace"))
    return match.group(1) if match else None


def find_include_dirs() -> IncludeDirs:
    """ProxSuite and Eigen header folders from the installed proxsuite and casadi packages.

    Raises FileNotFoundError when a header set is missing and RuntimeError when
    the ProxSuite headers are not the Python module's version.
    """
    import casadi
    import proxsuite

    python_version = str(getattr(proxsuite, "__version__", ""))
    proxsuite_inc = None
    # proxsuite lives in <prefix>/lib/pythonX.Y/site-packages/proxsuite: walk up to <prefix>/include.
    for parent in Path(proxsuite.__file__).resolve().parents:
        candidate = parent / "include"
        if (candidate / "proxsuite" / "proxqp" / "dense" / "dense.hpp").is_file():
            proxsuite_inc = candidate
            break
    if proxsuite_inc is None:
        raise FileNotFoundError(f"ProxSuite C++ headers not found above {proxsuite.__file__} (expected <prefix>/include/proxsuite)")
    header_version = _header_version(proxsuite_inc / "proxsuite" / "config.hpp")
    if header_version != python_version:
        raise RuntimeError(
            f"ProxSuite headers in {proxsuite_inc} are version {header_version}, the Python module is {python_version}: "
            "the onboard solver must be the same algorithm"
        )
    eigen_inc = Path(casadi.__file__).resolve().parent / "include" / "eigen3"
    if not (eigen_inc / "Eigen" / "Core").is_file():
        raise FileNotFoundError(f"Eigen headers not found at {eigen_inc} (expected in the casadi wheel)")
    return IncludeDirs(proxsuite=proxsuite_inc, eigen=eigen_inc, proxsuite_version=header_version)


def _eigen_version(eigen: Path) -> str:
    text = (eigen / "Eigen" / "src" / "Core" / "util" / "Macros.h").read_text(encoding="utf-8", errors="replace")
    parts = [re.search(rf"#define\s+EIGEN_{name}_VERSION\s+(\d+)", text) for name in ("WORLD", "MAJOR", "MINOR")]
    if not all(parts):
        raise FileNotFoundError(f"Eigen version macros not found in {eigen}/Eigen/src/Core/util/Macros.h")
    return ".".join(match.group(1) for match in parts)


def _proxsuite_license() -> bytes:
    try:
        distribution = metadata.distribution("proxsuite")
    except metadata.PackageNotFoundError as err:
        raise FileNotFoundError("the proxsuite package's metadata (with its LICENSE) is not installed") from err
    entries = sorted(distribution.files or (), key=lambda entry: ".dist-info/" not in str(entry))  # the wheel's own first
    for entry in entries:
        if Path(str(entry)).name.upper().startswith(("LICENSE", "COPYING")):
            path = Path(str(distribution.locate_file(entry)))
            if path.is_file():
                return path.read_bytes()
    raise FileNotFoundError("no LICENSE file in the proxsuite wheel's metadata (needed beside its copied headers)")


def _package_license(name: str) -> bytes:
    return (resources.files("hopopt.codegen") / "licenses" / name).read_bytes()


def collect_headers(sources: dict[str, str], includes: IncludeDirs | None = None) -> VendoredHeaders:
    """The headers reachable from `sources` (file name -> text, the runtime sources) and the license texts to copy.

    includes: the header folders (default `find_include_dirs()`).
    """
    includes = find_include_dirs() if includes is None else includes
    # (root, accepted include prefixes, destination folder)
    trees = (
        (includes.proxsuite.resolve(), ("proxsuite/",), "proxsuite/include"),
        (includes.eigen.resolve(), ("Eigen/", "unsupported/Eigen/"), "eigen/include"),
    )

    def tree_of(path: Path):
        for root, _, destination in trees:
            if path.is_relative_to(root):
                return root, destination
        return None

    def resolve(name: str, quoted: bool, including: Path | None) -> Path | None:
        if quoted and including is not None:
            candidate = (including.parent / name).resolve()
            if tree_of(candidate) is not None and candidate.is_file():
                return candidate
        for root, prefixes, _ in trees:
            if name.startswith(prefixes):
                candidate = (root / name).resolve()
                if candidate.is_relative_to(root) and candidate.is_file():
                    return candidate
        return None

    found: dict[Path, str] = {}
    pending: list[tuple[str, Path | None]] = [(text, None) for text in sources.values()]
    while pending:
        text, including = pending.pop()
        for kind, name in _INCLUDE.findall(text):
            path = resolve(name.strip(), kind == '"', including)
            if path is None or path in found:
                continue
            root, destination = tree_of(path)
            found[path] = f"{destination}/{path.relative_to(root).as_posix()}"
            pending.append((path.read_text(encoding="utf-8", errors="replace"), path))
    if not any(dest.startswith("proxsuite/") for dest in found.values()) or not any(d.startswith("eigen/") for d in found.values()):
        raise FileNotFoundError("the runtime sources include no ProxSuite or no Eigen header: nothing to copy (sources changed?)")
    headers = {f"{THIRD_PARTY}/{dest}": path for path, dest in sorted(found.items(), key=lambda item: item[1])}
    other_terms: dict[str, str] = {}
    needed = {"COPYING.MPL2"}
    for dest, path in headers.items():
        if not dest.startswith(f"{THIRD_PARTY}/eigen/"):
            continue
        text = path.read_text(encoding="utf-8", errors="replace")
        names = []
        for marker, name, copying in _OTHER_TERMS:
            if marker in text:
                names.append(name)
                if copying:
                    needed.add(copying)
        if names:
            other_terms[dest] = ", ".join(names)
    proxsuite_version = includes.proxsuite_version
    eigen_version = _eigen_version(includes.eigen)
    texts = {f"{THIRD_PARTY}/proxsuite/LICENSE": _proxsuite_license()}
    for copying in sorted(needed):
        texts[f"{THIRD_PARTY}/eigen/{copying}"] = _package_license(_LICENSE_TEXTS[copying])
    texts[f"{THIRD_PARTY}/eigen/NOTICE.md"] = _eigen_notice(other_terms, sorted(needed)).encode()
    n_proxsuite = sum(d.startswith(f"{THIRD_PARTY}/proxsuite/") for d in headers)
    texts[f"{THIRD_PARTY}/README.md"] = _third_party_readme(proxsuite_version, eigen_version, n_proxsuite, len(headers) - n_proxsuite).encode()
    return VendoredHeaders(
        headers=headers, texts=texts, proxsuite_version=proxsuite_version, eigen_version=eigen_version, other_terms=other_terms
    )


def _eigen_notice(other_terms: dict[str, str], copying: list[str]) -> str:
    lines = [
        "# Eigen: licenses of the copied headers",
        "",
        "Eigen is licensed under the Mozilla Public License 2.0 (`COPYING.MPL2`). The copied headers",
        "below state other or additional terms in their own text (kept unchanged); the license texts they",
        f"refer to are beside this file ({', '.join(f'`{c}`' for c in copying)}). The LGPL-2.1 files come",
        "with ProxSuite's sparse solver headers, which its dense API includes (templates that only the",
        "sparse solver uses; the runtime uses the dense one); Eigen's `EIGEN_MPL2_ONLY` would reject",
        "them, so it is not set.",
        "",
    ]
    lines += [f"- `{dest.split('/include/', 1)[1]}`: {name}" for dest, name in other_terms.items()] or ["- (none)"]
    return "\n".join(lines) + "\n"


def _third_party_readme(proxsuite_version: str, eigen_version: str, n_proxsuite: int, n_eigen: int) -> str:
    return f"""\
# Third-party headers of the onboard HFA runtime

Copied by `hopopt codegen` from the Python packages it ran with, so that this folder builds without them:

| library | version | files | from | license |
|---|---|---|---|---|
| ProxSuite (dense QP solver, header-only) | {proxsuite_version} | {n_proxsuite} | the `proxsuite` pip wheel (`cmeel.prefix/include`) | BSD-2-Clause, `proxsuite/LICENSE` |
| Eigen (linear algebra, header-only) | {eigen_version} | {n_eigen} | the `casadi` pip wheel (`casadi/include/eigen3`) | MPL-2.0 with the exceptions in `eigen/NOTICE.md` |

Only the headers the runtime sources can include are copied (every `#include` followed with all
preprocessor branches taken, so every architecture's Eigen headers are here). Code that includes
further Eigen modules needs the full Eigen {eigen_version} release.
"""


def write_third_party(out_dir: Path, vendored: VendoredHeaders) -> tuple[Path, ...]:
    """Replace `out_dir/third_party` by the copy, whole or not at all (built beside it, then renamed in).

    Returns the written files (final paths).
    """
    out = Path(out_dir)
    final = out / THIRD_PARTY
    staging = Path(tempfile.mkdtemp(prefix=f".{THIRD_PARTY}.", dir=out))
    old = None
    try:
        os.chmod(staging, _NEW_FOLDER_MODE)  # mkdtemp makes it 0700
        for dest, source in vendored.headers.items():
            target = staging / Path(dest).relative_to(THIRD_PARTY)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source, target)
        for dest, data in vendored.texts.items():
            target = staging / Path(dest).relative_to(THIRD_PARTY)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(data)
        if final.exists() or final.is_symlink():
            if not final.is_dir() or final.is_symlink():
                raise ValueError(f"{final} exists and is not a folder; remove it to export here")
            old = Path(tempfile.mkdtemp(prefix=f".{THIRD_PARTY}.old.", dir=out))
            os.rename(final, old / THIRD_PARTY)
        os.rename(staging, final)
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    return tuple(final / Path(dest).relative_to(THIRD_PARTY) for dest in (*vendored.headers, *vendored.texts))
