"""Helpers of the atomic file writes (temp file in the target folder, then ``os.replace``)."""

from __future__ import annotations

import os


def umask_mode(mode: int) -> int:
    """``mode`` under the process umask: ``mkstemp`` / ``mkdtemp`` create 0600 / 0700, a written result
    should get the permissions ``open()`` would have given it."""
    mask = os.umask(0)
    os.umask(mask)
    return mode & ~mask


__all__ = ["umask_mode"]
