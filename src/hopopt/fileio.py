"""Writing outputs whole or not at all: a temporary file in the target folder, then an atomic rename."""

from __future__ import annotations

import json
import os
import tempfile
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
