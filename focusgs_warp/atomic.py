"""Helpers of the atomic file writes (temp file in the target folder, then ``os.replace``)."""

from __future__ import annotations

import os
import tempfile

from focusgs_warp.errors import writing


def umask_mode(mode: int) -> int:
    """``mode`` under the process umask: ``mkstemp`` / ``mkdtemp`` create 0600 / 0700, a written result
    should get the permissions ``open()`` would have given it."""
    mask = os.umask(0)
    os.umask(mask)
    return mode & ~mask


def write_bytes_atomic(path: str, data: bytes) -> str:
    """Write ``data`` to ``path`` via a temp file in the same folder and ``os.replace`` (a reader never sees
    a partial file, a failed write leaves no temp file and names ``path``); the folder is created if needed.
    Returns ``path``."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.splitext(path)[1])
    try:
        with writing(path), os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, umask_mode(0o666))  # mkstemp creates 0600
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def write_png_atomic(path: str, rgb) -> str:
    """Write a uint8 RGB image ``rgb`` [H, W, 3] (numpy) as a PNG with :func:`write_bytes_atomic`; returns ``path``."""
    import cv2
    import numpy as np

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    return write_bytes_atomic(path, buf.tobytes())


__all__ = ["umask_mode", "write_bytes_atomic", "write_png_atomic"]
