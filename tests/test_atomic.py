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


def test_json_and_text_writers_go_through_it(tmp_path):
    """report.write_json / write_text: whole files with the umask's mode; a payload JSON cannot hold raises before
    anything is written, so the old file stays and no temp file is left."""
    import json

    from focusgs_warp.report import write_json, write_text

    path = tmp_path / "r.json"
    write_json(str(path), {"psnr": 24.5, "rows": [1, 2]})
    assert json.loads(path.read_text()) == {"psnr": 24.5, "rows": [1, 2]}
    assert path.stat().st_mode & 0o777 == atomic.umask_mode(0o666)
    with pytest.raises(TypeError):
        write_json(str(path), {"bad": object()})
    assert json.loads(path.read_text())["psnr"] == 24.5 and os.listdir(tmp_path) == ["r.json"]
    write_text(str(tmp_path / "t.md"), "| PSNR | 24.5 dB \u00b1 0.1 |\n")
    assert (tmp_path / "t.md").read_text(encoding="utf-8") == "| PSNR | 24.5 dB \u00b1 0.1 |\n"
    assert sorted(os.listdir(tmp_path)) == ["r.json", "t.md"]


def test_trim_metrics_keeps_complete_rows_up_to_the_step(tmp_path):
    from focusgs_warp.train.logging import trim_metrics

    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 1, "a": 1}\n{"step": 2, "a": 2}\nnot json\n{"step": 3, "a": 3}\n{"step": 2, "b"')
    assert trim_metrics(str(path), 2) == 3
    assert path.read_text() == '{"step": 1, "a": 1}\n{"step": 2, "a": 2}\n'
    assert os.listdir(tmp_path) == ["metrics.jsonl"]
    assert trim_metrics(str(path), 2) == 0


def test_save_views_writes_every_view_into_the_gif(tmp_path):
    import torch
    from PIL import Image

    from focusgs_warp.eval.cli_render import save_views

    rgb = torch.stack([torch.full((4, 6, 3), v) for v in (0.0, 0.5, 1.0)])
    paths = save_views(rgb, ["a@0", "b@0", "c@0"], str(tmp_path / "out"))
    assert [os.path.basename(p) for p in paths] == ["a_0.png", "b_0.png", "c_0.png", "views.gif"]
    with Image.open(paths[-1]) as gif:
        assert gif.n_frames == 3 and gif.size == (6, 4)
    assert sorted(os.listdir(tmp_path / "out")) == ["a_0.png", "b_0.png", "c_0.png", "views.gif"]
