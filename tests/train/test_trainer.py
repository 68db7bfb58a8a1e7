"""Tests of focusgs_warp.train.trainer: exact resume, interruption, logs, clipping, schedule, errors."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import signal
import sys

import pytest
import torch
import torch.nn as nn
from torch.utils.data import Dataset

from focusgs_warp.train.checkpoint import latest_checkpoint, list_checkpoints, read_checkpoint
from focusgs_warp.train.schedule import WarmupCosine
from focusgs_warp.train.trainer import Trainer, move_to_device
from focusgs_warp.train.trainer_config import TrainerConfig


class Tiny(nn.Module):
    """backbone (linear + dropout) and head, so RNG state matters for every step."""

    def __init__(self) -> None:
        super().__init__()
        self.backbone = nn.Sequential(nn.Linear(4, 16), nn.ReLU(), nn.Dropout(0.5))
        self.head = nn.Sequential(nn.LayerNorm(16), nn.Linear(16, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.backbone(x))


class Pairs(Dataset):
    """10 fixed (x, y, index) samples; the index lets tests see the data order."""

    def __init__(self, n: int = 10) -> None:
        gen = torch.Generator().manual_seed(3)
        self.x = torch.randn(n, 4, generator=gen)
        self.y = torch.randn(n, 1, generator=gen)

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int):
        return {"x": self.x[i], "y": self.y[i], "index": torch.tensor(i)}


def mse_loss(model, batch):
    loss = (model(batch["x"]) - batch["y"]).square().mean()
    return loss, {"batch_mean": float(batch["x"].mean())}


def _cfg(tmp_path, name: str, **kw) -> TrainerConfig:
    base = dict(max_steps=6, batch_size=2, lr=1e-2, warmup_steps=2, log_every=2, checkpoint_every=0,
                out_dir=str(tmp_path / name), progress_bar=False, tensorboard=False, device="cpu", seed=4)
    base.update(kw)
    return TrainerConfig(**base)


def _model(seed: int = 1) -> Tiny:
    torch.manual_seed(seed)
    return Tiny()


def _params(model: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in model.parameters()]


def _assert_same(a: list[torch.Tensor], b: list[torch.Tensor]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert torch.equal(x, y)


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """Parameters after 6 uninterrupted steps (5 steps/epoch, so an epoch boundary is crossed)."""
    torch.manual_seed(0)
    tmp = tmp_path_factory.mktemp("straight")
    model = _model()
    result = Trainer(model, Pairs(), mse_loss, _cfg(tmp, "run")).fit()
    assert result.step == 6 and not result.interrupted
    return _params(model)


def test_resume_from_step_3_is_bitwise_exact(tmp_path, straight):
    """6 steps straight == (run saving at step 3) -> new model resumed from that file -> 3 more steps."""
    first = _model()
    Trainer(first, Pairs(), mse_loss, _cfg(tmp_path, "a", checkpoint_every=3, keep_checkpoints=None)).fit()
    step3 = os.path.join(tmp_path, "a", "checkpoints", "step_00000003.pt")
    assert read_checkpoint(step3)["step"] == 3
    torch.manual_seed(99)  # the resumed run must not depend on the RNG state it starts in
    resumed = _model(seed=123)
    result = Trainer(resumed, Pairs(), mse_loss, _cfg(tmp_path, "b")).fit(resume=step3)
    assert result.step == 6
    _assert_same(_params(resumed), straight)


def test_rng_and_seed_matter(tmp_path, straight):
    """Another seed (data order + dropout) gives other parameters, so the exactness test can fail."""
    model = _model()
    Trainer(model, Pairs(), mse_loss, _cfg(tmp_path, "s", seed=5)).fit()
    assert any(not torch.equal(a, b) for a, b in zip(_params(model), straight))


def test_keyboard_interrupt_leaves_usable_checkpoint(tmp_path, straight):
    """KeyboardInterrupt from loss_fn at the 4th call saves step 3; resuming reproduces the straight run."""
    calls = []

    def interrupting(model, batch):
        calls.append(1)
        if len(calls) == 4:
            torch.rand(3)  # the interrupted step consumed RNG before stopping
            raise KeyboardInterrupt
        return mse_loss(model, batch)

    cfg = _cfg(tmp_path, "k")
    with pytest.raises(KeyboardInterrupt):
        Trainer(_model(), Pairs(), interrupting, cfg).fit()
    assert latest_checkpoint(os.path.join(cfg.out_dir, "checkpoints")).endswith("step_00000003.pt")
    resumed = _model(seed=7)
    assert Trainer(resumed, Pairs(), mse_loss, cfg).fit(resume=True).step == 6
    _assert_same(_params(resumed), straight)


def test_sigterm_stops_after_the_step_and_resumes_exactly(tmp_path, straight):
    """SIGTERM during step 2 finishes that step, checkpoints step 2 and returns interrupted; resume is exact."""
    calls = []

    def terminating(model, batch):
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return mse_loss(model, batch)

    cfg = _cfg(tmp_path, "t")
    result = Trainer(_model(), Pairs(), terminating, cfg).fit()
    assert result.interrupted and result.step == 2
    assert result.checkpoint.endswith("step_00000002.pt")
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handler restored
    resumed = _model(seed=8)
    Trainer(resumed, Pairs(), mse_loss, cfg).fit(resume=True)
    _assert_same(_params(resumed), straight)


def test_worker_processes_keep_the_data_order(tmp_path, straight):
    """Loading in a worker process gives the same batches (and so parameters) as loading in-process."""
    model = _model()
    Trainer(model, Pairs(), mse_loss, _cfg(tmp_path, "w", num_workers=1)).fit()
    _assert_same(_params(model), straight)


def test_preview_logs_and_tensorboard(tmp_path, straight):
    """Scalars reach metrics.jsonl and TensorBoard; previews run in eval/no-grad and leave training unchanged."""
    seen = []

    def preview(model, batch):
        seen.append((model.training, torch.is_grad_enabled()))
        torch.rand(100)  # must not disturb the training RNG
        out = model(batch["x"]).detach()
        return {"rgb": out.expand(3, -1, 4).sigmoid(), "depth": out.expand(-1, 5)}

    cfg = _cfg(tmp_path, "p", preview_every=3, tensorboard=True, progress_bar=True)
    model = _model()
    Trainer(model, Pairs(), mse_loss, cfg, preview_fn=preview).fit()
    _assert_same(_params(model), straight)
    assert seen == [(False, False), (False, False)]
    rows = [json.loads(line) for line in open(os.path.join(cfg.out_dir, "metrics.jsonl"))]
    assert [r["step"] for r in rows] == [2, 4, 6]
    assert {"train/loss", "train/grad_norm", "train/batch_mean", "train/lr/backbone", "train/it_per_s"} <= set(rows[0])
    assert rows[0]["train/lr/backbone"] == pytest.approx(0.1 * rows[0]["train/lr/rest"])
    if importlib.util.find_spec("tensorboard") is not None:  # an optional dependency
        events = os.listdir(os.path.join(cfg.out_dir, "tensorboard"))
        assert any(name.startswith("events.out.tfevents") for name in events)


def test_missing_tensorboard_warns_and_continues(tmp_path, monkeypatch, caplog):
    """With torch.utils.tensorboard unimportable, training runs and a warning is logged."""
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    cfg = _cfg(tmp_path, "ntb", tensorboard=True, max_steps=2)
    with caplog.at_level("WARNING", logger="focusgs_warp.train"):
        assert Trainer(_model(), Pairs(), mse_loss, cfg).fit().step == 2
    assert "TensorBoard logging disabled" in caplog.text
    assert not os.path.exists(os.path.join(cfg.out_dir, "tensorboard"))


def test_schedule_clipping_and_checkpoint_rotation(tmp_path):
    """Group lrs follow warm-up/cosine (backbone 0.1x), grads are clipped, only K checkpoints are kept."""
    def big_loss(model, batch):
        loss, scalars = mse_loss(model, batch)
        return 1e3 * loss, scalars

    cfg = _cfg(tmp_path, "c", max_steps=5, grad_clip=0.01, checkpoint_every=1, keep_checkpoints=2)
    trainer = Trainer(_model(), Pairs(), big_loss, cfg)
    result = trainer.fit()
    factor = WarmupCosine(2, 5, cfg.min_lr_ratio)(5)
    lrs = {g["name"]: g["lr"] for g in trainer.optimizer.param_groups}
    assert lrs["rest"] == pytest.approx(cfg.lr * factor)
    assert lrs["backbone"] == pytest.approx(cfg.lr * 0.1 * factor)
    grads = torch.cat([p.grad.flatten() for p in trainer.model.parameters()])
    assert float(grads.norm()) <= 0.01 * (1 + 1e-5)
    assert result.scalars["grad_norm"] > 0.01  # the logged norm is the one before clipping
    names = [os.path.basename(p) for p in list_checkpoints(os.path.join(cfg.out_dir, "checkpoints"))]
    assert names == ["step_00000004.pt", "step_00000005.pt"]


def test_trainer_runs_on_device(tmp_path, device):
    """A few steps on every device (with AMP on CUDA) change the parameters and stay finite."""
    model = _model()
    before = _params(model)
    cfg = _cfg(tmp_path, "d", max_steps=3, device=str(device), amp=device.type == "cuda")
    result = Trainer(model, Pairs(), mse_loss, cfg).fit()
    after = [p.detach().cpu() for p in model.parameters()]
    assert all(p.device == device for p in model.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after))
    assert all(bool(torch.isfinite(p).all()) for p in after)
    assert result.step == 3 and result.checkpoint.endswith("step_00000003.pt")
    if cfg.amp:  # steps the grad scaler skipped are counted, and only finite norms are averaged
        assert 0.0 <= result.scalars["amp_skipped"] <= 1.0
    assert math.isfinite(result.scalars.get("grad_norm", 0.0))


def test_bad_configs_and_inputs(tmp_path):
    """AMP on CPU, oversize batches, reuse of a run folder and bad loss outputs fail clearly."""
    with pytest.raises(ValueError, match="amp"):
        Trainer(_model(), Pairs(), mse_loss, _cfg(tmp_path, "x", amp=True))
    with pytest.raises(ValueError, match="batch_size"):
        Trainer(_model(), Pairs(), mse_loss, _cfg(tmp_path, "x", batch_size=11))
    with pytest.raises(ValueError, match="warmup_steps"):
        _cfg(tmp_path, "x", warmup_steps=7)
    with pytest.raises(ValueError, match="keep_checkpoints"):
        _cfg(tmp_path, "x", keep_checkpoints=0)
    with pytest.raises(TypeError, match="loss_fn"):
        Trainer(_model(), Pairs(), None, _cfg(tmp_path, "x"))
    with pytest.raises(TypeError, match="loss_fn: expected a \\(loss, scalars\\)"):
        Trainer(_model(), Pairs(), lambda m, b: mse_loss(m, b)[0], _cfg(tmp_path, "y")).fit()
    with pytest.raises(ValueError, match="reserved key 'loss'"):
        Trainer(_model(), Pairs(), lambda m, b: (mse_loss(m, b)[0], {"loss": 1.0}), _cfg(tmp_path, "z")).fit()
    nan = lambda m, b: (mse_loss(m, b)[0] * float("nan"), {})  # noqa: E731
    with pytest.raises(FloatingPointError, match="non-finite loss"):
        Trainer(_model(), Pairs(), nan, _cfg(tmp_path, "n")).fit()
    cfg = _cfg(tmp_path, "r", max_steps=1, warmup_steps=0)
    with pytest.raises(FileNotFoundError, match="resume"):
        Trainer(_model(), Pairs(), mse_loss, cfg).fit(resume=True)
    Trainer(_model(), Pairs(), mse_loss, cfg).fit()
    with pytest.raises(ValueError, match="already holds checkpoints"):
        Trainer(_model(), Pairs(), mse_loss, cfg).fit()


def test_move_to_device_handles_nested_and_to_objects():
    """Tensors in dicts/lists/tuples and objects with .to() are moved; other values pass through."""
    class Box:
        def __init__(self):
            self.moved = None

        def to(self, device):
            self.moved = device
            return self

    out = move_to_device({"a": [torch.zeros(1), (torch.ones(1), 3)], "b": Box(), "c": "s"}, torch.device("cpu"))
    assert out["b"].moved == torch.device("cpu") and out["c"] == "s" and out["a"][1][1] == 3


class TinyPlus(Tiny):
    """Tiny with one module more, as FocusGS is a depth-init model with completion blocks more."""

    def __init__(self) -> None:
        super().__init__()
        self.extra = nn.Linear(4, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x) + self.extra(x)


def test_init_from_loads_matching_weights_and_freeze_keeps_them(tmp_path, caplog):
    """A fresh run from another run's weights: equal names copied, the new module left as initialised; frozen
    prefixes keep their loaded values and eval mode while the rest trains; init_from is ignored on resume."""
    first = _model()
    Trainer(first, Pairs(), mse_loss, _cfg(tmp_path, "a")).fit()
    source = latest_checkpoint(str(tmp_path / "a" / "checkpoints"))
    torch.manual_seed(5)
    plus = TinyPlus()
    extra_init = _params(plus.extra)
    cfg = _cfg(tmp_path, "b", max_steps=3, init_from=source, freeze=["backbone."])
    with caplog.at_level("INFO", logger="focusgs_warp.train"):
        trainer = Trainer(plus, Pairs(), mse_loss, cfg)
        assert all("backbone" not in group["name"] for group in trainer.optimizer.param_groups)
        trainer.fit()
    assert "init_from" in caplog.text and "6 weights loaded" in caplog.text and "extra.weight" in caplog.text
    _assert_same(_params(plus.backbone), _params(first.backbone))  # loaded, then never stepped
    assert not plus.backbone.training and plus.head.training  # frozen modules stay in eval mode (dropout off)
    assert not all(torch.equal(a, b) for a, b in zip(_params(plus.head), _params(first.head)))  # trained on
    assert not all(torch.equal(a, b) for a, b in zip(_params(plus.extra), extra_init))
    # resume: the run's own checkpoint wins, init_from is not even read
    again = TinyPlus()
    moved = _cfg(tmp_path, "b", max_steps=4, init_from=str(tmp_path / "gone.pt"), freeze=["backbone."])
    assert Trainer(again, Pairs(), mse_loss, moved).fit(resume=True).step == 4


def test_init_from_and_freeze_errors(tmp_path):
    Trainer(_model(), Pairs(), mse_loss, _cfg(tmp_path, "a", max_steps=2)).fit()
    source = latest_checkpoint(str(tmp_path / "a" / "checkpoints"))

    class Wider(Tiny):
        def __init__(self) -> None:
            super().__init__()
            self.head[1] = nn.Linear(16, 2)

    with pytest.raises(Exception, match=r"another shape.*head\.1\.weight \[1, 16\] vs \[2, 16\]"):
        Trainer(Wider(), Pairs(), mse_loss, _cfg(tmp_path, "w", init_from=source)).fit()
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        Trainer(_model(), Pairs(), mse_loss, _cfg(tmp_path, "m", init_from=str(tmp_path / "nope.pt"))).fit()
    with pytest.raises(ValueError, match=r"freeze: prefix 'backbon\.' names no parameter.*'backbone', 'head'"):
        Trainer(_model(), Pairs(), mse_loss, _cfg(tmp_path, "t", freeze=["backbon."]))
    with pytest.raises(ValueError, match="no trainable parameter"):
        Trainer(_model(), Pairs(), mse_loss, _cfg(tmp_path, "all", freeze=["backbone.", "head."]))
