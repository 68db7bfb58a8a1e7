"""scripts/gpu_train.py refuses a --work that holds the row's earlier run (on 2026-12-21 a second run on a warm GPU
machine failed at once, and the script reported the earlier run's checkpoint as the new one's)."""

import os
import subprocess
import sys

ROOT = os.path.join(os.path.dirname(__file__), "..", "..")


def _earlier_run(work, row="focusgs"):
    folder = os.path.join(work, row, "checkpoints")
    os.makedirs(folder)
    open(os.path.join(folder, "step_00000732.pt"), "wb").close()


def test_an_earlier_run_is_refused_unless_resumed(load_script, tmp_path):
    mod = load_script("gpu_train")
    run_dir = os.path.join(tmp_path, "focusgs")
    assert mod.earlier_checkpoint(run_dir, resume=False) is None  # nothing there yet
    _earlier_run(tmp_path)
    message = mod.earlier_checkpoint(run_dir, resume=False)
    assert message.startswith("--work:") and "step_00000732.pt" in message and "--resume" in message
    assert mod.earlier_checkpoint(run_dir, resume=True) is None


def test_the_script_stops_before_training(tmp_path):
    _earlier_run(tmp_path)
    out = subprocess.run([sys.executable, "scripts/gpu_train.py", "--row", "focusgs", "--work", str(tmp_path),
                          "--out", str(tmp_path / "out"), "--device", "cpu"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr[-2000:]
    assert "already holds checkpoints of this row" in out.stderr
    assert not os.path.exists(tmp_path / "focusgs.log")  # no training was started


def test_log_tail_drops_warnings_and_keeps_the_end(load_script, tmp_path):
    log = tmp_path / "row.log"
    log.write_text("".join(f"line {i}\n" for i in range(50)) + "UserWarning: noise\nTraceback: the cause\n")
    tail = load_script("gpu_train").log_tail(str(log), lines=3)
    assert tail == ["line 48", "line 49", "Traceback: the cause"]


def test_a_named_run_is_refused_under_its_own_name(tmp_path):
    """--name puts the run in WORK/NAME: an earlier run of the row under another name does not block it, and an
    earlier run under this name does (one row beside itself with and without an option, scripts/gpu/train_two.sh)."""
    _earlier_run(tmp_path, row="align")
    cmd = [sys.executable, "scripts/gpu_train.py", "--row", "focusgs", "--work", str(tmp_path),
           "--out", str(tmp_path / "out"), "--device", "cpu"]
    out = subprocess.run(cmd + ["--name", "align"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "already holds checkpoints" in out.stderr, out.stderr[-2000:]
    assert not os.path.exists(tmp_path / "align.log")


def test_a_name_must_be_a_folder_name(tmp_path):
    out = subprocess.run([sys.executable, "scripts/gpu_train.py", "--row", "focusgs", "--work", str(tmp_path),
                          "--out", str(tmp_path / "out"), "--device", "cpu", "--name", "a/b"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "--name: expected a folder name" in out.stderr, out.stderr[-2000:]


def test_train_two_refuses_two_runs_of_one_name(tmp_path):
    out = subprocess.run(["bash", "scripts/gpu/train_two.sh", "10", "1", "focusgs:x", "pixel_baseline:x"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60, env={**os.environ, "OUT": str(tmp_path)})
    assert out.returncode == 2 and "distinct names" in out.stdout, out.stdout + out.stderr
    assert list(tmp_path.iterdir()) == []  # nothing was started


def test_train_two_resumes_only_from_a_named_work_folder_that_holds_the_row(tmp_path):
    """RESUME_A continues ROW_A in the first call's WORK: without WORK, or with a WORK that holds no checkpoints of
    ROW_A, it stops before anything starts."""
    env = {**os.environ, "OUT": str(tmp_path / "out"), "RESUME_A": "1"}
    cmd = ["bash", "scripts/gpu/train_two.sh", "10", "1", "focusgs", "pixel_baseline"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 2 and "RESUME_A needs WORK" in out.stdout, out.stdout + out.stderr
    work = tmp_path / "work"
    _earlier_run(work, row="pixel_baseline")  # the other row's run is there, ROW_A's is not
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60, env={**env, "WORK": str(work)})
    assert out.returncode == 2 and "no checkpoints of focusgs" in out.stdout, out.stdout + out.stderr
    assert not (tmp_path / "out").exists() and sorted(os.listdir(work)) == ["pixel_baseline"]  # nothing started
