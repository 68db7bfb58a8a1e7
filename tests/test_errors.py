"""focusgs_warp.errors: which exceptions are user errors, and their one-line messages."""

import errno

from focusgs_warp.config import ConfigError
from focusgs_warp.errors import user_error_message
from focusgs_warp.train.checkpoint import CheckpointError


def test_user_errors_and_their_messages():
    assert user_error_message(ConfigError("model.x: expected int")) == "model.x: expected int"
    assert user_error_message(CheckpointError("a.pt: truncated")) == "a.pt: truncated"
    assert user_error_message(FileNotFoundError("checkpoint not found: a.pt")) == "checkpoint not found: a.pt"
    assert user_error_message(OSError(errno.ENOSPC, "No space left on device", "/d/a.pt")) == \
        "/d/a.pt: no space left on device"
    assert user_error_message(OSError(errno.EROFS, "Read-only file system", "/d/.tmp-x.json")) == \
        "/d: read-only file system"  # a temp file of an atomic write is reported as its folder
    assert user_error_message(IsADirectoryError(errno.EISDIR, "Is a directory", "/d/.tmp-x.json", None, "/d/out")) == \
        "/d/out: is a directory"


def test_bugs_are_not_user_errors():
    for exc in (ValueError("x"), KeyError("k"), RuntimeError("r"), OSError(errno.EINVAL, "Invalid argument"),
                TypeError("t")):
        assert user_error_message(exc) is None
