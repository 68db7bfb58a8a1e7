"""``atomic.write_bytes_atomic``: all or nothing, the umask's permissions, a failed write named by its path."""

import errno
import os

import pytest

from focusgs_warp import atomic
from focusgs_warp.errors import user_error_message


def test_write_replaces_whole_and_takes_the_umask(tmp_path):
    path = tmp_path / "sub" / "a.png"
    assert atomic.write_bytes_atomic(str(path), b"old") == str(path)
    atomic.write_bytes_atomic(str(path), b"new bytes")
    assert path.read_bytes() == b"new bytes" and os.listdir(path.parent) == ["a.png"]
    assert path.stat().st_mode & 0o777 == atomic.umask_mode(0o666)


def test_a_failed_write_names_the_path_and_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "a.png"
    path.write_bytes(b"old")
    real_fdopen = os.fdopen

    class Full:
        def __init__(self, fd, mode):
            self.f = real_fdopen(fd, mode)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic.os, "fdopen", Full)
    with pytest.raises(OSError) as info:
        atomic.write_bytes_atomic(str(path), b"new")
    assert user_error_message(info.value) == f"{path}: no space left on device"
    assert path.read_bytes() == b"old" and os.listdir(tmp_path) == ["a.png"]


def test_png_holds_the_rgb_image(tmp_path):
    import cv2
    import numpy as np

    rgb = np.zeros((3, 5, 3), np.uint8)
    rgb[..., 0], rgb[1, 2] = 200, (10, 20, 30)  # red, and one pixel whose channels differ
    path = atomic.write_png_atomic(str(tmp_path / "x.png"), rgb)
    assert np.array_equal(cv2.imread(path)[..., ::-1], rgb) and os.listdir(tmp_path) == ["x.png"]
