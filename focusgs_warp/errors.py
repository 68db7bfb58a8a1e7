"""User errors versus bugs: what the ``focusgs`` command prints as one line (exit code 2).

A :class:`UserError` (and its subclasses ``ConfigError``, ``CheckpointError``, ``DataError``) is a
problem with what the user gave: a file, an argument, a config value. File-system errors that name a
path (not found, permission denied, read-only file system, no space left on device, ...) are user
errors too. Everything else is a bug and keeps its traceback.

:func:`writing` turns an ``OSError`` raised while writing a file into one that names that file (a
failed ``write()`` carries no file name), so "no space left on device" always says where.
"""

from __future__ import annotations

import contextlib
import errno
import os

# errnos that describe the user's files or machine, not a bug in this code
_USER_ERRNOS = {errno.ENOENT, errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT, errno.EISDIR,
                errno.ENOTDIR, errno.EEXIST, errno.ENOTEMPTY, errno.ENAMETOOLONG, errno.EFBIG, errno.EIO}


class UserError(ValueError):
    """A problem with the user's input; the message names the file or argument and what was expected."""


class DataError(UserError):
    """A dataset folder or file is missing, inconsistent or would be overwritten."""


@contextlib.contextmanager
def writing(path):
    """Re-raise an OSError without a file name (e.g. ENOSPC from ``write``) as one that names ``path``."""
    try:
        yield
    except OSError as exc:
        if exc.filename is None and exc.errno is not None:
            raise OSError(exc.errno, os.strerror(exc.errno), os.fspath(path)) from exc
        raise
    except RuntimeError as exc:  # torch.save reports a failed write as a RuntimeError ("unexpected pos ...")
        cause = exc.__cause__ or exc.__context__
        code = cause.errno if isinstance(cause, OSError) and cause.errno else _disk_errno(os.fspath(path))
        if code is None:
            raise
        raise OSError(code, os.strerror(code), os.fspath(path)) from exc


def _disk_errno(path: str) -> int | None:
    """ENOSPC when the file system of ``path`` has no free block left, else None."""
    folder = os.path.dirname(os.path.abspath(path)) or "."
    try:
        st = os.statvfs(folder)
    except OSError:
        return None
    return errno.ENOSPC if st.f_bavail == 0 else None


def user_error_message(exc: BaseException) -> str | None:
    """The one-line message of a user error, or None when ``exc`` is a bug (or not an error)."""
    if isinstance(exc, UserError):
        return str(exc)
    if isinstance(exc, (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError,
                        FileExistsError)) and exc.errno is None:
        return str(exc)  # raised by this package with a message that already names the file
    if isinstance(exc, OSError) and exc.errno in _USER_ERRNOS:
        where, target = exc.filename, getattr(exc, "filename2", None)
        if where is not None and os.path.basename(os.fspath(where)).startswith(".tmp-"):
            # a temp file of an atomic write: name the file it was for, else its folder
            where, target = (target, None) if target is not None else (os.path.dirname(os.fspath(where)), None)
        reason = (exc.strerror or str(exc)).strip()
        if exc.errno == errno.ENOSPC:
            reason = "no space left on device"
        if where is None:
            return reason
        extra = f" -> {target}" if target is not None else ""
        return f"{where}{extra}: {reason[0].lower() + reason[1:] if reason else reason}"
    return None


__all__ = ["DataError", "UserError", "user_error_message", "writing"]
