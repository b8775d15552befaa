"""Files in and out: one TOML reader, checks of output paths before any work, and atomic writes.

* `read_toml(path, what, error)`: the package's only TOML reader; every
  failure is one line naming the file (missing, a folder, not UTF-8 text,
  a syntax error with its line and column).
* `check_output_dir(path, create_parents, flag)` / `check_output_file(path, flag)`:
  what the CLI calls on `--out` / `--json` before building a controller or
  starting a simulation, so a bad path is an error in well under a second
  and not a traceback after the work. They create nothing.
* `write_*_atomically`: outputs whole or not at all (a temporary file in the
  target folder, then an atomic rename).
"""

from __future__ import annotations

import json
import os
import stat
import tempfile
import tomllib
from pathlib import Path


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_NEW_FILE_MODE = 0o666 & ~_read_umask()  # what open() gives a new file here (read once: os.umask is process-wide)


def mkstemp_public(dir, prefix: str = "", suffix: str = "") -> tuple[int, str]:
    """`tempfile.mkstemp`, but with the permissions a newly created file gets (0644 under the usual umask).

    mkstemp makes its files 0600, which an atomic rename would carry to the
    output: a run's files would then differ in permissions by how they were
    written. Returns (file descriptor, path) like mkstemp.
    """
    fd, tmp = tempfile.mkstemp(dir=dir, prefix=prefix, suffix=suffix)
    os.fchmod(fd, _NEW_FILE_MODE)
    return fd, tmp


def write_bytes_atomically(path: str | Path, data: bytes) -> Path:
    """Write `data` to `path` whole or not at all (the parent folder is created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = mkstemp_public(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_json_atomically(path: str | Path, payload) -> Path:
    """Write `payload` as indented JSON to `path`; a reader never sees a partial file."""
    return write_bytes_atomically(path, (json.dumps(payload, indent=2, default=str) + "\n").encode())


def write_text_atomically(path: str | Path, text: str) -> Path:
    """Write `text` to `path` whole or not at all."""
    return write_bytes_atomically(path, text.encode())


# --------------------------------------------------------------------------- #
# Reading TOML
# --------------------------------------------------------------------------- #


def read_toml(path: str | Path, what: str = "TOML file", error: type[ValueError] = ValueError) -> dict:
    """The parsed TOML of the file at `path`; every failure names it as `what` (e.g. "scenario file").

    Raises FileNotFoundError when nothing is at `path`, and `error` (a
    ValueError subclass: the caller's ParameterError, ScenarioError, ...) when
    it is a folder, cannot be read, is not UTF-8 text (a binary file) or is
    not valid TOML (the message carries tomllib's line and column).
    """
    path = Path(path)
    label = f"{what} {path}"
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} not found: {path}") from None
    except OSError as err:
        raise error(f"{label}: cannot be read ({err.strerror or err})") from None
    if stat.S_ISDIR(mode):
        raise error(f"{label}: is a directory, not a TOML file")
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise error(f"{label}: cannot be read ({err.strerror or err})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise error(f"{label}: not a text TOML file (not UTF-8)") from None
    if "\x00" in text:
        raise error(f"{label}: not a text TOML file (binary: it holds NUL bytes)")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise error(f"{label}: not valid TOML ({err})") from None


# --------------------------------------------------------------------------- #
# Output paths, checked before any work
# --------------------------------------------------------------------------- #


def _writable(folder: Path) -> bool:
    """Whether new entries can be made in `folder` (write and search permission)."""
    return os.access(folder, os.W_OK | os.X_OK)


def _lexists(path: Path, label: str) -> bool:
    """Whether anything (a broken symbolic link included) is at `path`; a ValueError if it cannot be looked at."""
    try:
        os.lstat(path)
    except (FileNotFoundError, NotADirectoryError):
        return False
    except OSError as err:
        raise ValueError(f"{label}: cannot be checked ({err.strerror or err})") from None
    return True


def _nearest_existing(path: Path, label: str) -> Path:
    """`path`'s closest ancestor that exists (`.` or `/` at the latest)."""
    parent = path.parent
    while not _lexists(parent, label) and parent != parent.parent:
        parent = parent.parent
    return parent


def check_output_dir(path: str | Path, create_parents: bool = False, flag: str | None = "--out") -> Path:
    """Check that `path` is, or can be made, a writable folder; a one-line ValueError naming it otherwise.

    create_parents: missing parent folders will be created (the default
    outputs, e.g. runs/indoor_hfa_srb); False, for a folder the user gave, the
    parent must already exist (a typo in it is reported, not silently made).
    flag: the option named in the message ("--out"), or None. Nothing is
    created or changed. Returns `path` as a Path.
    """
    path = Path(path)
    label = f"{flag} {path}" if flag else str(path)
    if _lexists(path, label):
        if not path.is_dir():
            what = "a broken symbolic link" if path.is_symlink() and not path.exists() else "not a folder"
            raise ValueError(f"{label}: exists and is {what}")
        if not _writable(path):
            raise ValueError(f"{label}: folder is not writable")
        return path
    ancestor = _nearest_existing(path, label)
    if not ancestor.is_dir():
        raise ValueError(f"{label}: cannot create it, {ancestor} is not a folder")
    if not create_parents and ancestor != path.parent:
        raise ValueError(f"{label}: parent folder {path.parent} does not exist")
    if not _writable(ancestor):
        raise ValueError(f"{label}: cannot create it, folder {ancestor} is not writable")
    return path


def check_output_file(path: str | Path, flag: str | None = "--out") -> Path:
    """Check that a file can be written at `path`: its parent is an existing writable folder, and `path`
    is not a folder (nor a device or other special file). One-line ValueError naming it otherwise; nothing created."""
    path = Path(path)
    label = f"{flag} {path}" if flag else str(path)
    if _lexists(path, label):
        if path.is_dir():
            raise ValueError(f"{label}: is a folder; give a file path")
        if path.exists() and not path.is_file():
            raise ValueError(f"{label}: exists and is not a regular file")
    parent = path.parent
    if not _lexists(parent, label):
        ancestor = _nearest_existing(path, label)
        if not ancestor.is_dir():
            raise ValueError(f"{label}: cannot write it, {ancestor} is not a folder")
        raise ValueError(f"{label}: parent folder {parent} does not exist")
    if not parent.is_dir():
        raise ValueError(f"{label}: cannot write it, {parent} is not a folder")
    if not _writable(parent):
        raise ValueError(f"{label}: cannot write in {parent} (folder not writable)")
    return path
