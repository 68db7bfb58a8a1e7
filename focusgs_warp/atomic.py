"""Helpers of the atomic file writes (temp file in the target folder, then ``os.replace``)."""

from __future__ import annotations

import os
import tempfile


def umask_mode(mode: int) -> int:
    """``mode`` under the process umask: ``mkstemp`` / ``mkdtemp`` create 0600 / 0700, a written result
    should get the permissions ``open()`` would have given it."""
    mask = os.umask(0)
    os.umask(mask)
    return mode & ~mask


def write_bytes_atomic(path: str, data: bytes) -> str:
    """Write ``data`` to ``path`` via a temp file in the same folder and ``os.replace`` (a reader never sees
    a partial file); the folder is created if needed. Returns ``path``."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.splitext(path)[1])
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, umask_mode(0o666))  # mkstemp creates 0600
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


__all__ = ["umask_mode", "write_bytes_atomic"]
