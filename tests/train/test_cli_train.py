"""``focusgs train``: seeded initialisation, exit codes after a stop signal."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest
import torch

from focusgs_warp.cli import main
from focusgs_warp.train.checkpoint import list_checkpoints, read_checkpoint
from tiny_model import tiny_train_args

ROOT = os.path.join(os.path.dirname(__file__), "..", "..")


def test_two_fresh_runs_give_bitwise_equal_weights(tmp_path, tiny_dataset):
    """Same config -> same initial weights and the same weights after 2 steps, whatever the global RNG did before."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    weights = []
    try:
        for offset in (11, 23):
            torch.manual_seed(offset)  # a different global RNG state, as after a fresh `import torch`
            assert main(tiny_train_args(tiny_dataset, str(tmp_path / str(offset)), "trainer.max_steps=2")) == 0
            ckpt = read_checkpoint(list_checkpoints(tmp_path / str(offset) / "checkpoints")[-1])
            assert ckpt["extra"]["init_seed"] == 0
            assert ckpt["extra"]["backbone_init"] == "random"  # the tiny trunk trains from scratch
            assert ckpt["extra"]["lpips"] in ("off",) or ckpt["extra"]["lpips"].startswith(("unavailable", "vgg:"))
            weights.append(ckpt["model"])
    finally:
        torch.set_num_threads(threads)
    assert weights[0].keys() == weights[1].keys()
    for key in weights[0]:
        assert torch.equal(weights[0][key], weights[1][key]), key


def test_focusgs_starts_from_a_depth_init_run_with_its_base_frozen(tmp_path, tiny_dataset, capsys):
    """`focusgs train --row focusgs trainer.init_from=<depth_init run> trainer.freeze=[...]`: the shared weights are
    copied and stay, completion is new; stderr reports what was loaded."""
    args = tiny_train_args(tiny_dataset, str(tmp_path / "b"), "trainer.max_steps=2")
    args[args.index("focusgs")] = "depth_init"
    args = [a for a in args if not a.startswith("model.completion.")]
    assert main(args) == 0
    source = list_checkpoints(tmp_path / "b" / "checkpoints")[-1]
    frozen = "trainer.freeze=[backbone.,pixel.]"
    assert main(tiny_train_args(tiny_dataset, str(tmp_path / "d"), "trainer.max_steps=2",
                                f"trainer.init_from={source}", frozen)) == 0
    err = capsys.readouterr().err
    assert f"init_from {source}:" in err and "completion." in err  # the new blocks are listed as not loaded
    base, d = read_checkpoint(source)["model"], read_checkpoint(list_checkpoints(tmp_path / "d" / "checkpoints")[-1])["model"]
    assert any(k.startswith("completion.") for k in d) and not any(k.startswith("completion.") for k in base)
    for key in base:
        if key.startswith(("backbone.", "pixel.")):
            assert torch.equal(base[key], d[key]), key

def test_provenance_says_what_the_run_used(tmp_path):
    """The checkpoint's provenance: backbone weights file vs random, and LPIPS off / dropped / used."""
    import torchvision

    from focusgs_warp.model.backbone import Backbone, BackboneConfig
    from focusgs_warp.train.cli_train import provenance
    from focusgs_warp.train.losses import FocusGSLoss, LossConfig

    class M(torch.nn.Module):
        def __init__(self, backbone):
            super().__init__()
            self.backbone = backbone

    path = tmp_path / "r18.pth"
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), path)
    with_weights = M(Backbone(BackboneConfig(name="resnet18", fpn_channels=16, weights_path=str(path))))
    off = FocusGSLoss(LossConfig(lambda_lpips=0.0, lambda_comp_lpips=0.0))
    assert provenance(with_weights, off) == {"backbone_init": f"weights:{path}", "lpips": "off"}
    dropped = FocusGSLoss(LossConfig(vgg_weights=str(tmp_path / "missing_vgg.pth")))
    random = M(Backbone(BackboneConfig(name="resnet18", fpn_channels=16, frozen_bn=False)))
    got = provenance(random, dropped)
    assert got["backbone_init"] == "random" and got["lpips"].startswith("unavailable: ")


def test_another_seed_gives_other_initial_weights(tmp_path, tiny_dataset):
    from focusgs_warp.presets import run_preset
    from focusgs_warp.train.cli_train import build_model

    a, seed_a = build_model(run_preset("focusgs", "tiny"))
    b, seed_b = build_model(run_preset("focusgs", "tiny", ["trainer.seed=1"]))
    assert (seed_a, seed_b) == (0, 1)
    assert not torch.equal(next(a.parameters()), next(b.parameters()))


def test_checkpoint_without_init_seed_still_loads(tmp_path):
    """Checkpoints written before the seeded initialisation (no extra.init_seed / provenance) load as before;
    the shipped demo checkpoint records its init seed and provenance."""
    from focusgs_warp.demo import ASSET
    from focusgs_warp.restore import model_from_checkpoint

    shipped = torch.load(ASSET, map_location="cpu", weights_only=False)
    assert shipped["extra"]["init_seed"] == 0 and shipped["extra"]["backbone_init"] == "random"
    old = dict(shipped, extra={"resolution": shipped["extra"]["resolution"]})
    torch.save(old, tmp_path / "old.pt")
    model, cfg, ckpt = model_from_checkpoint(str(tmp_path / "old.pt"))
    assert "init_seed" not in ckpt["extra"] and cfg.row == "focusgs"
    ref, _, _ = model_from_checkpoint(ASSET)
    for a, b in zip(model.state_dict().values(), ref.state_dict().values()):
        assert torch.equal(a, b)


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_stop_signal_saves_then_exits_128_plus_it(tmp_path, tiny_dataset, sig, code):
    """SIGTERM or a first Ctrl-C (SIGINT) mid-run: a checkpoint of the stop step is written, the exit code is
    128 + the signal (143 / 130, so `train && eval` stops) and stderr names the signal."""
    out = tmp_path / "run"
    args = tiny_train_args(tiny_dataset, str(out), "trainer.max_steps=400", "trainer.log_every=1")
    proc = subprocess.Popen([sys.executable, "-m", "focusgs_warp.cli", *args], cwd=ROOT, stderr=subprocess.PIPE,
                            stdout=subprocess.PIPE, env={**os.environ, "OMP_NUM_THREADS": "1"})
    metrics = out / "metrics.jsonl"
    try:
        while not (metrics.is_file() and metrics.stat().st_size > 0):  # training has started
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            subprocess.run(["sleep", "0.2"])
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, err.decode()[-2000:]
    assert f"interrupted by {sig.name}" in err.decode()
    step = read_checkpoint(list_checkpoints(out / "checkpoints")[-1])["step"]
    assert 0 < step < 400


def test_comp_off_last_leaves_the_masked_terms_out_of_the_last_steps(tmp_path, tiny_dataset):
    """loss.comp_off_last=1 of 3 steps: steps 1 and 2 log L_comp's terms, step 3 only the full terms."""
    import json

    out = tmp_path / "run"
    args = tiny_train_args(tiny_dataset, str(out), "trainer.max_steps=3", "trainer.log_every=1",
                           "loss.comp_off_last=1")
    assert main(args) == 0
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    has_comp = {r["step"]: "train/comp_l1" in r for r in rows if "train/loss" in r}
    assert has_comp == {1: True, 2: True, 3: False}, has_comp
