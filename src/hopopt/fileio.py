"""Writing outputs whole or not at all: a temporary file in the target folder, then an atomic rename."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def write_bytes_atomically(path: str | Path, data: bytes) -> Path:
    """Write `data` to `path` whole or not at all (the parent folder is created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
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
