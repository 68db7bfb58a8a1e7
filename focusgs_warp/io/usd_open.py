"""Open a USD stage with a one-line error: pxr reports a non-USD or truncated file as a C++ error dump."""

from __future__ import annotations

import os
import re

from focusgs_warp.errors import UserError

_DETAIL = re.compile(r" in file \S+ : '(.*)'\s*$", re.DOTALL)
_INTERNAL = re.compile(r"pxrInternal_v\d+_\d+(_\d+)?__pxrReserved__::")


class UsdReadError(UserError):
    """A file is not a readable USD stage."""


def pxr_message(exc: BaseException) -> str:
    """The first message of a ``pxr.Tf.ErrorException``, without the C++ function and source-file names."""
    chunks = [c for c in str(exc).split("Error in ") if c.strip()]
    details = [m.group(1) for m in (_DETAIL.search(c) for c in chunks) if m]
    text = details[0] if details else str(exc)
    return " ".join(_INTERNAL.sub("", text).split())[:300]


def open_stage(path, *, what: str = "path"):
    """``Usd.Stage.Open(path)``; raises FileNotFoundError / :class:`UsdReadError` naming ``what`` and the file."""
    from pxr import Tf, Usd

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what}: file not found: {path!r}")
    try:
        stage = Usd.Stage.Open(path)
    except Tf.ErrorException as exc:
        raise UsdReadError(f"{what}: {path!r} is not a readable USD file ({pxr_message(exc)})") from None
    if stage is None:
        raise UsdReadError(f"{what}: {path!r} could not be opened as a USD stage")
    return stage


__all__ = ["UsdReadError", "open_stage", "pxr_message"]
