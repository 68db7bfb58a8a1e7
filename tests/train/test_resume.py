"""Tests of focusgs_warp.train.resume and the trainer's resume: per-field policy, continuous schedule,
crash debris (temp files, metrics log, truncated checkpoints)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest
import torch

from focusgs_warp.train.checkpoint import checkpoint_path, list_checkpoints, read_checkpoint
from focusgs_warp.train.resume import ResumeConfigError, refused_changes
from focusgs_warp.train.schedule import WarmupCosine
from focusgs_warp.train.trainer import Trainer
from train.test_trainer import Pairs, _assert_same, _cfg, _model, _params, mse_loss, straight  # noqa: F401

RUN = {"model": {"width": 16, "dropout": 0.5}, "loss": {"w": 1.0}, "data": {"root": "a", "kind": "synthetic"},
       "row": "focusgs"}


def _lrs(tmp_path, name, legs):
    """A 6-step run stopped at step 4 (its step-6 checkpoint removed), then resumed to each ``legs`` max_steps;
    the logged lr of every step, from metrics.jsonl."""
    cfg = _cfg(tmp_path, name, max_steps=6, log_every=1, checkpoint_every=2, keep_checkpoints=None)
    Trainer(_model(), Pairs(), mse_loss, cfg, config_dict=RUN).fit()
    os.remove(checkpoint_path(tmp_path / name / "checkpoints", 6))
    for max_steps in legs:
        cfg = _cfg(tmp_path, name, max_steps=max_steps, log_every=1, checkpoint_every=2, keep_checkpoints=None)
        Trainer(_model(), Pairs(), mse_loss, cfg, config_dict=RUN).fit(resume=True)
    rows = [json.loads(line) for line in open(tmp_path / name / "metrics.jsonl")]
    return [r["step"] for r in rows], [r["train/lr/rest"] for r in rows]


@pytest.mark.parametrize("new_max", [12, 5])
def test_changed_max_steps_keeps_the_lr_continuous_and_ends_at_min_lr(tmp_path, new_max):
    """max_steps 6 -> 12 (or 5) at step 4: the lr goes on from its value at step 4, then decays to min_lr."""
    steps, lrs = _lrs(tmp_path, "run", [new_max])
    assert steps == list(range(1, new_max + 1))  # no step repeated in metrics.jsonl
    old = WarmupCosine(2, 6, 0.1)
    new = old.replanned(4, new_max)
    assert lrs[3] == pytest.approx(1e-2 * old(4))
    assert lrs[4:] == pytest.approx([1e-2 * new(s) for s in range(5, new_max + 1)])
    assert lrs[-1] == pytest.approx(1e-2 * 0.1)
    if new_max > 6:  # longer: no step changes the lr more than the old schedule's own steps did
        assert abs(lrs[4] - lrs[3]) <= abs(lrs[3] - lrs[2]) + 1e-12
        plain = WarmupCosine(2, new_max, 0.1)  # what a rebuilt schedule would have jumped to
        assert abs(plain(5) - old(4)) > 2 * abs(new(5) - old(4))
    ckpt = read_checkpoint(list_checkpoints(tmp_path / "run" / "checkpoints")[-1])
    assert ckpt["extra"]["schedule"]["total_steps"] == new_max and ckpt["extra"]["schedule"]["anchor"][0] == 4


def test_replanned_schedule_survives_a_second_resume(tmp_path):
    """4 -> 12 stopped at 8, resumed to 12 again: the same lrs as 4 -> 12 in one leg."""
    _, once = _lrs(tmp_path, "once", [12])
    _lrs(tmp_path, "twice", [12])
    for step in (12, 10):
        os.remove(checkpoint_path(tmp_path / "twice" / "checkpoints", step))
    cfg = _cfg(tmp_path, "twice", max_steps=12, log_every=1, checkpoint_every=2, keep_checkpoints=None)
    Trainer(_model(), Pairs(), mse_loss, cfg, config_dict=RUN).fit(resume=True)
    again = [json.loads(x)["train/lr/rest"] for x in open(tmp_path / "twice" / "metrics.jsonl")]
    assert again == once


@pytest.mark.parametrize("field, value", [("lr", 0.5), ("batch_size", 1), ("seed", 9), ("warmup_steps", 1)])
def test_refused_trainer_changes_list_the_fields_and_write_nothing(tmp_path, field, value):
    Trainer(_model(), Pairs(), mse_loss, _cfg(tmp_path, "run", max_steps=2), config_dict=RUN).fit()
    before = sorted(os.listdir(tmp_path / "run" / "checkpoints"))
    stored = read_checkpoint(list_checkpoints(tmp_path / "run" / "checkpoints")[-1])
    cfg = _cfg(tmp_path, "run", max_steps=4, **{field: value})
    with pytest.raises(ResumeConfigError, match=rf"trainer\.{field} "):
        Trainer(_model(), Pairs(), mse_loss, cfg, config_dict=RUN).fit(resume=True)
    assert sorted(os.listdir(tmp_path / "run" / "checkpoints")) == before
    after = read_checkpoint(list_checkpoints(tmp_path / "run" / "checkpoints")[-1])
    assert after["config"] == stored["config"] and after["extra"]["trainer"] == stored["extra"]["trainer"]


def test_model_and_loss_changes_are_refused_together(tmp_path):
    Trainer(_model(), Pairs(), mse_loss, _cfg(tmp_path, "run", max_steps=2), config_dict=RUN).fit()
    changed = {**RUN, "model": {"width": 16, "dropout": 0.1}, "loss": {"w": 2.0}}
    with pytest.raises(ResumeConfigError, match=r"2 field\(s\).*loss\.w 1\.0 -> 2\.0; model\.dropout 0\.5 -> 0\.1"):
        Trainer(_model(), Pairs(), mse_loss, _cfg(tmp_path, "run", max_steps=3), config_dict=changed).fit(resume=True)


def test_free_fields_may_change():
    saved = {"max_steps": 5, "log_every": 1, "lr": 0.1}
    assert refused_changes(saved, {"max_steps": 9, "log_every": 3, "lr": 0.1},
                           {**RUN, "data": {"root": "a", "kind": "synthetic"}},
                           {**RUN, "data": {"root": "moved", "kind": "synthetic"}}) == []
    assert refused_changes(saved, {"max_steps": 5, "log_every": 1, "lr": 0.1}, RUN,
                           {**RUN, "data": {"root": "a", "kind": "re10k"}}) == [("data.kind", "synthetic", "re10k")]


def test_stale_temp_files_are_removed_at_start(tmp_path):
    """A SIGKILL during torch.save (a real kill of a real write) leaves .tmp-*.pt; the next run removes it."""
    script = textwrap.dedent(f"""
        import os, signal, sys, torch
        sys.path.insert(0, {os.path.dirname(os.path.dirname(__file__))!r})
        from train.test_trainer import Pairs, _cfg, _model, mse_loss
        from focusgs_warp.train import checkpoint
        from focusgs_warp.train.trainer import Trainer
        import pathlib
        real = torch.save
        def dying_save(obj, f):
            f.write(b"PK\\x03\\x04 partial")
            f.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        torch.save = dying_save
        Trainer(_model(), Pairs(), mse_loss, _cfg(pathlib.Path({str(tmp_path)!r}), "run", max_steps=2)).fit()
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120)
    assert proc.returncode == -9, proc.stderr.decode()[-2000:]
    folder = tmp_path / "run" / "checkpoints"
    assert [n for n in os.listdir(folder) if n.startswith(".tmp-")], os.listdir(folder)
    Trainer(_model(), Pairs(), mse_loss, _cfg(tmp_path, "run", max_steps=2)).fit()
    assert sorted(os.listdir(folder)) == ["step_00000002.pt"]


def test_truncated_latest_checkpoint_falls_back_with_a_warning(tmp_path, straight):
    """step 6 truncated -> resume from step 3 (warning names the file and why) and end exactly as uninterrupted."""
    cfg = _cfg(tmp_path, "run", max_steps=6, checkpoint_every=3, keep_checkpoints=None)
    Trainer(_model(), Pairs(), mse_loss, cfg).fit()
    last = checkpoint_path(tmp_path / "run" / "checkpoints", 6)
    with open(last, "r+b") as f:
        f.truncate(os.path.getsize(last) // 2)
    resumed = _model()
    with pytest.warns(UserWarning, match=r"skipped .*step_00000006\.pt \(not a readable checkpoint"):
        result = Trainer(resumed, Pairs(), mse_loss, cfg).fit(resume=True)
    assert result.step == 6
    _assert_same(_params(resumed), straight)


def test_metrics_log_is_trimmed_to_the_resumed_step(tmp_path):
    """Steps logged after the last checkpoint (and a half-written line) are dropped, not repeated."""
    cfg = _cfg(tmp_path, "run", max_steps=4, log_every=1, checkpoint_every=2)
    Trainer(_model(), Pairs(), mse_loss, cfg).fit()
    os.remove(checkpoint_path(tmp_path / "run" / "checkpoints", 4))  # as if killed after step 4 was logged
    with open(tmp_path / "run" / "metrics.jsonl", "a") as f:
        f.write('{"step": 5, "tim')
    Trainer(_model(), Pairs(), mse_loss, _cfg(tmp_path, "run", max_steps=5, log_every=1, checkpoint_every=2)).fit(
        resume=True)
    steps = [json.loads(line)["step"] for line in open(tmp_path / "run" / "metrics.jsonl")]
    assert steps == [1, 2, 3, 4, 5]


def test_checkpoints_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        Trainer(_model(), Pairs(), mse_loss, _cfg(tmp_path, "run", max_steps=2)).fit()
    finally:
        os.umask(old)
    path = list_checkpoints(tmp_path / "run" / "checkpoints")[-1]
    assert os.stat(path).st_mode & 0o777 == 0o644
    torch.load(path, weights_only=True)


def test_resume_compares_the_checkpoint_config_after_migrate_config(tmp_path):
    """A checkpoint whose stored config has an older layout resumes when ``migrate_config`` maps it to
    today's; without the migration the moved field is a refused change."""
    old = {**RUN, "model": {**RUN["model"], "moved": 0.1}}
    new = {**RUN, "loss": {**RUN["loss"], "moved": 0.1}}

    def migrate(d):
        d = json.loads(json.dumps(d))
        d.setdefault("loss", {})["moved"] = d["model"].pop("moved")
        return d

    Trainer(_model(), Pairs(), mse_loss, _cfg(tmp_path, "run", max_steps=2), config_dict=old).fit()
    with pytest.raises(ResumeConfigError, match="moved"):
        Trainer(_model(), Pairs(), mse_loss, _cfg(tmp_path, "run", max_steps=3), config_dict=new).fit(resume=True)
    result = Trainer(_model(), Pairs(), mse_loss, _cfg(tmp_path, "run", max_steps=3), config_dict=new,
                     migrate_config=migrate).fit(resume=True)
    assert result.step == 3
