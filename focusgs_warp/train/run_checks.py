"""Checks of a whole run config that no single section can make (they need two sections or the presets).

Run at load time by ``RunConfig.__post_init__``, so a value that would only fail at the first forward
pass (e.g. fewer camera embeddings than the dataset has cameras) fails with its dotted field path.
"""

from __future__ import annotations

from focusgs_warp import paper
from focusgs_warp.config import ConfigError
from focusgs_warp.configs import ROWS
from focusgs_warp.data.registry import DataKind

RIG_CAMERAS = {DataKind.SYNTHETIC: paper.NUM_VIEWS, DataKind.OMNISCENE: paper.NUM_VIEWS}
"""Input cameras per sample of each dataset kind (nuScenes' six-camera rig)."""


def check_run_config(cfg) -> None:
    """Raise :class:`ConfigError` naming the field when ``cfg`` (a ``RunConfig``) cannot train."""
    if cfg.row not in ROWS:
        raise ConfigError(f"row: expected one of {', '.join(ROWS)}, got {cfg.row!r}")
    cameras = RIG_CAMERAS.get(cfg.data.kind)
    if cameras is not None and cfg.model.pixel.num_views < cameras:
        raise ConfigError(f"model.pixel.num_views: expected >= {cameras} (data.kind {cfg.data.kind.value!r} has "
                          f"{cameras} input cameras per sample), got {cfg.model.pixel.num_views}")
    if cfg.data.resolution is not None and min(cfg.data.resolution) < 16:
        raise ConfigError(f"data.resolution: expected [H, W] with H, W >= 16, got {list(cfg.data.resolution)}")
    sky_terms = [f"loss.{name}={getattr(cfg.loss, name)}" for name in ("lambda_sky", "lambda_sky_rgb")
                 if getattr(cfg.loss, name) > 0]
    if sky_terms and cfg.model.sky is None:
        raise ConfigError(f"model.sky: {', '.join(sky_terms)} needs a predicted sky (e.g. model.sky={{}}), got none")


__all__ = ["RIG_CAMERAS", "check_run_config"]
