"""A tiny six-camera sample and small row configs shared by the model, training and evaluation tests.

Imported as ``tiny_model``: pytest puts ``tests/`` (the folder of the root conftest.py) on ``sys.path``.
"""

import dataclasses
import math

import torch

from focusgs_warp.data.sample import Sample, Views
from focusgs_warp.geometry import look_at_viewmat
from focusgs_warp.model.focusgs import FocusGSConfig
from focusgs_warp.model.volume_branch import VolumeBranchConfig
from focusgs_warp.presets import preset

YAWS = (0.0, -55.0, 55.0, 180.0, 110.0, -110.0)


def tiny_sample(height=32, width=64, seed=0) -> Sample:
    """Six surround cameras, random images, a depth map with one vertical discontinuity per view."""
    g = torch.Generator().manual_seed(seed)
    vms = torch.stack([look_at_viewmat((0.0, 0.0, 1.5), (-math.sin(math.radians(y)) * 10, math.cos(math.radians(y)) * 10, 1.5))
                       for y in YAWS])
    K = torch.tensor([[0.8 * width, 0.0, width / 2], [0.0, 0.8 * width, height / 2], [0.0, 0.0, 1.0]]).repeat(6, 1, 1)
    depth = torch.full((6, height, width), 10.0)
    depth[:, :, width // 3: width // 2] = 4.0
    views = Views(images=torch.rand(6, height, width, 3, generator=g), Ks=K, viewmats=vms, depths=depth)
    return Sample(key=f"tiny{seed}", inputs=views, targets=views, pseudo_depth=depth,
                  pseudo_conf=torch.ones(6, height, width), novel=[False] * 6)


def tiny_config(row: str, n_queries=200) -> FocusGSConfig:
    cfg = preset(row, scale="cpu", n_queries=n_queries, n_blocks=2)
    # tiny images: keep tau_g at its 224x400 value (the scaled one would miss the sample's 6 m jump at 64 px)
    cfg = dataclasses.replace(cfg, ambiguity=dataclasses.replace(cfg.ambiguity, tau_g_reference_width=None))
    if cfg.volume is not None:
        cfg = dataclasses.replace(cfg, volume=VolumeBranchConfig.for_tests(pixel_feature_channels=32, channels=16, value_channels=64))
    return cfg


def tiny_train_args(data: str, out: str, *extra: str) -> list[str]:
    """``focusgs train`` arguments of a seconds-long CPU run on :func:`tiny_dataset`."""
    return ["train", "--row", "focusgs", "--scale", "tiny", "--device", "cpu", f"data.root={data}",
            f"trainer.out_dir={out}", "trainer.warmup_steps=1", "trainer.progress_bar=false", "model.completion.n_queries=50",
            "model.completion.n_blocks=1", "trainer.tensorboard=false", "trainer.preview_every=0", *extra]
