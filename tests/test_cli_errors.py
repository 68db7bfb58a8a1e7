"""The CLI's one error path: a user error prints one line naming the file or argument and exits 2; a bug keeps
its traceback. Real faults: a read-only and a full file system (tmpfs in a private mount namespace)."""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys

import pytest

from focusgs_warp.cli import main
from focusgs_warp.errors import user_error_message
from focusgs_warp.train.checkpoint import list_checkpoints
from tiny_model import tiny_train_args

ROOT = os.path.join(os.path.dirname(__file__), "..")


@pytest.fixture(scope="module")
def checkpoint(tiny_dataset, tmp_path_factory) -> str:
    out = tmp_path_factory.mktemp("errors_run")
    assert main(tiny_train_args(tiny_dataset, str(out / "run"), "trainer.max_steps=1")) == 0
    return list_checkpoints(out / "run" / "checkpoints")[-1]


def _one_line_error(capsys, argv, *needles):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, err
    return err


def test_config_errors(tmp_path, capsys):
    _one_line_error(capsys, ["train", "--config", str(tmp_path / "none.yaml")], "none.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: [unclosed\n")
    _one_line_error(capsys, ["train", "--config", str(bad)], "bad.yaml", "not valid YAML")
    bad.write_text("- a\n- b\n")
    _one_line_error(capsys, ["train", "--config", str(bad)], "bad.yaml", "top level, got a list")
    for override, needle in (("model.ambiguity.kernel_size=4", "model.ambiguity.kernel_size: expected an odd"),
                             ("model.ambiguity.depth_range=[100, 0]", "model.ambiguity.depth_range: expected min < max"),
                             ("model.pixel.num_views=5", "model.pixel.num_views: expected >= 6"),
                             ("row=xyz", "row: expected one of"),
                             ("loss.lambda_sky_rgb=1", "model.sky: loss.lambda_sky_rgb=1.0 needs a predicted sky")):
        _one_line_error(capsys, ["train", "--row", "focusgs", "--scale", "tiny", override], needle)
    _one_line_error(capsys, ["train", "--row", "focusgs"], "--row and --scale")
    _one_line_error(capsys, ["train"], "no config", "--config FILE")
    bad.write_text("trainer:\n  max_step: 5\n")
    _one_line_error(capsys, ["train", "--row", "focusgs", "--scale", "tiny", "--config", str(bad)], "bad.yaml",
                    "trainer.max_step: unknown key")


def test_checkpoint_errors(tmp_path, capsys, checkpoint):
    _one_line_error(capsys, ["eval", "--checkpoint", str(tmp_path / "none.pt")], "none.pt")
    cut = tmp_path / "cut.pt"
    cut.write_bytes(open(checkpoint, "rb").read()[:5000])
    _one_line_error(capsys, ["eval", "--checkpoint", str(cut)], "cut.pt", "not a readable checkpoint")
    _one_line_error(capsys, ["render", "--checkpoint", checkpoint, "--index", "1", "--out", str(tmp_path / "r")],
                    "--index: expected an int in [0, 1)")
    _one_line_error(capsys, ["eval", "--checkpoint", checkpoint, "--data-kind", "synthetic"], "--data-kind: give --data")


def test_train_into_a_run_with_checkpoints_without_resume(tiny_dataset, capsys, checkpoint):
    out = os.path.dirname(os.path.dirname(checkpoint))
    _one_line_error(capsys, tiny_train_args(tiny_dataset, out, "trainer.max_steps=1"), "already holds checkpoints")


@pytest.mark.parametrize("argv, needle", [
    (["render", "--checkpoint", "x.pt", "--out", "o", "--index", "-1"], "--index: expected an int >= 0"),
    (["bench", "model", "--resolution", "0x0"], "--resolution: expected H, W >= 16"),
    (["train", "--row", "focusgs", "--resume", "data.kind=online"],
     "--resume: expected a checkpoint file, got 'data.kind=online', which looks like a config override"),
    (["bench", "model", "--rows", "xyz"], "--rows: unknown row(s) ['xyz']"),
    (["bench", "raster", "--cases", "xyz"], "--cases: expected letters out of 'abc'"),
    (["bench", "raster", "--tile-test", "ellipse,disc"], "--tile-test: unknown tile test(s) ['disc']"),
    (["bench", "raster", "--cpu-threads", "1,0"], "--cpu-threads: expected an int >= 1, got 0"),
    (["eval", "--checkpoint", "x.pt", "--data", "d", "--data-kind", "disk"], "--data-kind: invalid choice: 'disk'"),
    (["data", "build", "--scenes", "a.usda", "--out", "o", "--split", "train", "--samples-per-scene", "0"],
     "--samples-per-scene: expected an int >= 1"),
])
def test_bad_arguments_exit_2(argv, needle, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2 and needle in capsys.readouterr().err


def test_truncated_usda_is_one_line_without_cpp_names(tmp_path, capsys):
    bad = tmp_path / "cut.usda"
    bad.write_text('#usda 1.0\ndef Xform "W" {\n  double3 xformOp:translate = (0, ')
    err = _one_line_error(capsys, ["export", "--input", str(bad), "--out", str(tmp_path / "x.ply")], "cut.usda",
                          "not a readable USD file")
    assert "pxrInternal" not in err and ".cpp" not in err


def test_a_bug_keeps_its_traceback(monkeypatch):
    from focusgs_warp.data import cli_scenes

    def broken(args):
        raise KeyError("internal")

    monkeypatch.setattr(cli_scenes, "main", broken)
    with pytest.raises(KeyError):
        main(["scenes", "generate", "--seed", "1", "--out", "x.usda"])


def test_disk_full_message_names_the_path(tmp_path, monkeypatch):
    """A write that fails with ENOSPC (no file name on the OSError) comes out as 'PATH: no space left on device'."""
    import torch

    from focusgs_warp.train import checkpoint as ck

    def full(obj, f):
        f.write(b"PK")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", full)
    path = tmp_path / "step_00000001.pt"
    with pytest.raises(OSError) as info:
        ck.save_checkpoint(path, model=torch.nn.Linear(1, 1), step=1)
    assert user_error_message(info.value) == f"{path}: no space left on device"
    assert os.listdir(tmp_path) == []  # the temp file is gone


def _unshare_available() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt 2>/dev/null || "
                            "mount -t tmpfs -o size=64k tmpfs \"$TMPDIR\""], capture_output=True,
                           env={**os.environ, "TMPDIR": "/tmp"})
    return probe.returncode == 0


@pytest.mark.skipif(not _unshare_available(), reason="needs unshare -rm (user + mount namespaces) to mount a tmpfs")
@pytest.mark.parametrize("fault, message", [("ro", "read-only file system"), ("full", "no space left on device")])
def test_eval_on_a_read_only_or_full_file_system(tmp_path, checkpoint, fault, message):
    """Real faults: eval's JSON goes to a read-only / full tmpfs. Exit 2, the path is named, the table was printed."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    setup = (f"mount -t tmpfs -o ro,size=64k tmpfs {mnt}" if fault == "ro" else
             f"mount -t tmpfs -o size=64k tmpfs {mnt} && (dd if=/dev/zero of={mnt}/filler bs=4k 2>/dev/null; true)")
    cmd = (f"{setup} && exec {sys.executable} -m focusgs_warp.cli eval --checkpoint {checkpoint} --warmup 0 "
           f"--device cpu --out {mnt}/eval.json")
    proc = subprocess.run(["unshare", "-rm", "sh", "-c", cmd], capture_output=True, text=True, cwd=ROOT, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 2, proc.stderr[-3000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("focusgs eval: error: ") and str(mnt) in last and message in last.lower(), last
    assert "PSNR" in proc.stdout  # the metrics were printed before the failed write


def test_eval_json_follows_the_umask(tmp_path, checkpoint):
    old = os.umask(0o022)
    try:
        assert main(["eval", "--checkpoint", checkpoint, "--warmup", "0", "--device", "cpu",
                     "--out", str(tmp_path / "eval.json")]) == 0
    finally:
        os.umask(old)
    assert os.stat(tmp_path / "eval.json").st_mode & 0o777 == 0o644
    assert os.stat(tmp_path / "eval.md").st_mode & 0o777 == 0o644


@pytest.mark.skipif(not _unshare_available(), reason="needs unshare -rm (user + mount namespaces) to mount a tmpfs")
def test_checkpoint_on_a_full_file_system_names_the_path(tmp_path):
    """Real fault: torch.save into a 64 KiB tmpfs fails as a RuntimeError ('unexpected pos'); it comes out as
    'PATH: no space left on device' and leaves no temp file."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    script = ("import os, torch; from focusgs_warp.train.checkpoint import save_checkpoint; "
              "from focusgs_warp.errors import user_error_message\n"
              "try:\n"
              f"    save_checkpoint('{mnt}/ck/step_00000001.pt', model=torch.nn.Linear(200, 200), step=1)\n"
              "except Exception as e:\n"
              f"    print(user_error_message(e)); print(os.listdir('{mnt}/ck'))\n")
    cmd = f"mount -t tmpfs -o size=64k tmpfs {mnt} && exec {sys.executable} -c \"$SCRIPT\""
    proc = subprocess.run(["unshare", "-rm", "sh", "-c", cmd], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "OMP_NUM_THREADS": "1", "SCRIPT": script})
    assert proc.stdout.splitlines() == [f"{mnt}/ck/step_00000001.pt: no space left on device", "[]"], proc.stderr
