"""Tests of focusgs_warp.train.checkpoint: exact round trips, atomic writes, rotation, clear errors."""

from __future__ import annotations

import os
import random

import numpy as np
import pytest
import torch
import torch.nn as nn

from focusgs_warp.train import checkpoint as ck
from focusgs_warp.train.schedule import WarmupCosine


def _setup(seed: int):
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4), nn.Linear(4, 1))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    sched = WarmupCosine(warmup_steps=2, total_steps=10).build(opt)
    return model, opt, sched


def _train(model, opt, sched, steps: int) -> None:
    for _ in range(steps):
        loss = model(torch.randn(5, 3)).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()


def _draws(gen: torch.Generator) -> tuple:
    return (random.random(), float(np.random.rand()), float(np.random.randn()), torch.rand(3).tolist(),
            torch.rand(2, generator=gen).tolist())


def test_round_trip_restores_training_exactly(tmp_path):
    """Save at step 3, keep training; a fresh setup loaded from the file reproduces the continuation."""
    model, opt, sched = _setup(0)
    _train(model, opt, sched, 3)
    np.random.randn()  # leaves a cached gaussian in numpy's state
    path = ck.save_checkpoint(tmp_path / "c.pt", model=model, optimizer=opt, scheduler=sched, step=3, epoch=1,
                              config_dict={"a": 1}, extra={"note": "x"})
    _train(model, opt, sched, 2)
    expected = [p.detach().clone() for p in model.parameters()] + [model[1].running_mean.clone()]
    model2, opt2, sched2 = _setup(7)
    loaded = ck.load_checkpoint(path, model=model2, optimizer=opt2, scheduler=sched2)
    assert (loaded.step, loaded.epoch, loaded.config, loaded.extra) == (3, 1, {"a": 1}, {"note": "x"})
    _train(model2, opt2, sched2, 2)
    got = [p.detach() for p in model2.parameters()] + [model2[1].running_mean]
    for a, b in zip(expected, got):
        assert torch.equal(a, b)
    assert opt2.param_groups[0]["lr"] == opt.param_groups[0]["lr"]


def test_rng_states_round_trip_including_generators(tmp_path):
    """python, numpy (with cached gaussian), torch and named generator states are restored."""
    gen = torch.Generator().manual_seed(5)
    np.random.randn()
    state = ck.capture_rng_state(generators={"data": gen})
    first = _draws(gen)
    ck.save_checkpoint(tmp_path / "c.pt", model=nn.Linear(1, 1), step=0, rng=state)
    _draws(gen)
    ck.load_checkpoint(tmp_path / "c.pt", generators={"data": gen})
    assert _draws(gen) == first
    with pytest.raises(ValueError, match="other"):
        ck.restore_rng_state(state, generators={"other": torch.Generator()})


def test_per_rank_rng_list_picks_own_rank(tmp_path):
    """A list of RNG states restores entry `rank`."""
    torch.manual_seed(1)
    s1 = ck.capture_rng_state()
    torch.manual_seed(2)
    s2 = ck.capture_rng_state()
    expected = torch.rand(4)  # what rank 1 (state s2) draws next
    ck.save_checkpoint(tmp_path / "c.pt", model=nn.Linear(1, 1), step=0, rng=[s1, s2])
    ck.load_checkpoint(tmp_path / "c.pt", rank=1)
    assert torch.equal(torch.rand(4), expected)


def test_wrapped_model_is_unwrapped(tmp_path):
    """A DataParallel wrapper is saved as its module (no 'module.' prefix)."""
    inner = nn.Linear(2, 2)
    ck.save_checkpoint(tmp_path / "c.pt", model=nn.DataParallel(inner), step=1)
    state = ck.read_checkpoint(tmp_path / "c.pt")
    assert set(state["model"]) == {"weight", "bias"}
    other = nn.Linear(2, 2)
    ck.load_checkpoint(tmp_path / "c.pt", model=nn.DataParallel(other))
    assert torch.equal(other.weight, inner.weight)


def test_atomic_write_keeps_old_file_on_failure(tmp_path, monkeypatch):
    """A failing save leaves the previous checkpoint intact and no temp file behind."""
    path = tmp_path / "c.pt"
    ck.save_checkpoint(path, model=nn.Linear(1, 1), step=1)

    def broken(obj, f):
        f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken)
    with pytest.raises(OSError, match="disk full"):
        ck.save_checkpoint(path, model=nn.Linear(1, 1), step=2)
    monkeypatch.undo()
    assert os.listdir(tmp_path) == ["c.pt"]
    assert ck.read_checkpoint(path)["step"] == 1


def test_latest_and_keep_last(tmp_path):
    """Checkpoints sort by step; keep_last prunes the oldest; other files are ignored."""
    assert ck.latest_checkpoint(tmp_path / "missing") is None
    (tmp_path / "notes.txt").write_text("x")
    for step in (5, 20, 10, 100):
        ck.save_checkpoint(ck.checkpoint_path(tmp_path, step), model=nn.Linear(1, 1), step=step, keep_last=3)
    names = [os.path.basename(p) for p in ck.list_checkpoints(tmp_path)]
    assert names == ["step_00000010.pt", "step_00000020.pt", "step_00000100.pt"]
    assert ck.latest_checkpoint(tmp_path) == str(tmp_path / "step_00000100.pt")
    assert (tmp_path / "notes.txt").exists()


def test_missing_corrupt_and_foreign_files_name_the_file(tmp_path):
    """Missing -> FileNotFoundError, garbage/truncated/foreign -> CheckpointError, each naming the path."""
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        ck.load_checkpoint(tmp_path / "nope.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ck.CheckpointError, match="garbage.pt"):
        ck.load_checkpoint(garbage)
    good = ck.save_checkpoint(tmp_path / "good.pt", model=nn.Linear(8, 8), step=1)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(open(good, "rb").read()[:300])
    with pytest.raises(ck.CheckpointError, match="truncated.pt"):
        ck.load_checkpoint(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(1)}, foreign)
    with pytest.raises(ck.CheckpointError, match="foreign.pt.*format"):
        ck.load_checkpoint(foreign)


def test_mismatched_objects_raise(tmp_path):
    """A model of another shape or a missing optimiser state is a CheckpointError naming the file."""
    path = ck.save_checkpoint(tmp_path / "c.pt", model=nn.Linear(2, 2), step=1)
    with pytest.raises(ck.CheckpointError, match="c.pt.*match"):
        ck.load_checkpoint(path, model=nn.Linear(3, 3))
    model = nn.Linear(2, 2)
    with pytest.raises(ck.CheckpointError, match="no optimizer"):
        ck.load_checkpoint(path, model=model, optimizer=torch.optim.SGD(model.parameters(), lr=1.0))
    with pytest.raises(ValueError, match="step"):
        ck.save_checkpoint(tmp_path / "d.pt", model=model, step=-1)


def test_export_weights_is_loadable_for_inference_and_keeps_provenance(tmp_path):
    """export_weights: format, weights (float16 with half) and run config, what the run used; the result loads
    through model_from_checkpoint and gives the shipped model up to float16 rounding."""
    from focusgs_warp.demo import ASSET
    from focusgs_warp.restore import model_from_checkpoint
    from focusgs_warp.train.checkpoint import export_weights

    dst = tmp_path / "half.pt"
    slim = export_weights(ASSET, dst, half=True)
    assert set(slim) == {"format", "model", "config", "step", "extra"}
    assert all(v.dtype == torch.float16 for v in slim["model"].values() if v.is_floating_point())
    assert slim["extra"]["init_seed"] == 0 and "backbone_init" in slim["extra"]
    model, cfg, _ = model_from_checkpoint(str(dst))
    ref, _, _ = model_from_checkpoint(ASSET)
    for (name, a), b in zip(model.state_dict().items(), ref.state_dict().values()):
        if a.is_floating_point():
            torch.testing.assert_close(a, b.half().float(), rtol=0, atol=0, msg=name)
