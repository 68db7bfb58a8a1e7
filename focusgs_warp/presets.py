"""The run configs of the paper's table rows at each scale, composed from the YAML files in ``focusgs_warp/configs``.

Layers, each on top of the one before (:func:`focusgs_warp.config.merge`: a mapping changes only the keys it
states, any other value replaces, ``null`` removes a section):

1. the dataclass defaults (each module's config, beside its code; the paper's shared numbers in
   :mod:`focusgs_warp.paper`);
2. ``configs/base.yaml``: what every row at every scale changes;
3. ``configs/scale/<scale>.yaml``: what a scale changes (sizes, schedule, data);
4. ``configs/row/<row>.yaml``: what a row changes, then the part of its ``at_scale:`` mapping named by the
   scale, if any (the rare change of a row that depends on the scale: ``omni_like``'s volume);
5. with :func:`load_run_config` (``focusgs train``): a ``--config`` file, then ``key.path=value`` overrides.

Each file is checked on its own first (an unknown key or a wrong type fails with the file and the field
path); the checks that relate fields run once the layers are merged. Two values are computed, not written,
unless a file states them: ``model.completion.n_queries`` is :func:`scaled_queries` of ``paper.N_QUERIES`` at
the files' ``data.resolution`` (the paper's queries per input pixel; an override of the resolution on the
command line leaves it alone), and ``trainer.out_dir`` is ``runs/<scale>/<row>``. ``row`` is the row's name.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence

from focusgs_warp import paper
from focusgs_warp.config import ConfigError, apply_overrides, check_layer, from_dict, merge, read_yaml
from focusgs_warp.configs import CONFIG_DIR, ROWS, SCALES, names
from focusgs_warp.model.focusgs import FocusGSConfig
from focusgs_warp.train.run import RunConfig


def scaled_queries(n_queries: int, height: int, width: int) -> int:
    """N_q scaled to a resolution so the queries per input pixel stay those of ``n_queries`` at the paper's
    :data:`~focusgs_warp.paper.RESOLUTION`."""
    ref_h, ref_w = paper.RESOLUTION
    return max(1, round(n_queries * height * width / (ref_h * ref_w)))


def compose(row: str, scale: str, *, root: str = CONFIG_DIR) -> dict:
    """The merged plain dict of ``row`` at ``scale`` (layers 2-4 and the computed values, module docstring)."""
    scales = names("scale", root)
    _check_name("row", row, names("row", root))
    _check_name("scale", scale, scales)
    row_path = os.path.join(root, "row", f"{row}.yaml")
    row_data = read_yaml(row_path)
    per_scale = row_data.pop("at_scale", None) or {}
    if not isinstance(per_scale, Mapping):
        raise ConfigError(f"{row_path}: at_scale: expected a mapping of scale -> changes, got "
                          f"{type(per_scale).__name__}")
    for name in per_scale:
        if name not in scales:
            raise ConfigError(f"{row_path}: at_scale.{name}: unknown scale (known: {', '.join(scales)})")
    base_path, scale_path = os.path.join(root, "base.yaml"), os.path.join(root, "scale", f"{scale}.yaml")
    data = {}
    for path, layer, where in ((base_path, read_yaml(base_path), ""), (scale_path, read_yaml(scale_path), ""),
                               (row_path, row_data, ""), (row_path, per_scale.get(scale), f"at_scale.{scale}")):
        data = merge(data, _checked(path, layer, where))
    _fill_n_queries(data)
    data.setdefault("trainer", {}).setdefault("out_dir", f"runs/{scale}/{row}")
    data["row"] = row
    return data


def run_preset(row: str, scale: str, overrides: Sequence[str] = (), *, root: str = CONFIG_DIR) -> RunConfig:
    """The run config of ``row`` at ``scale``, then ``key.path=value`` overrides."""
    return _build(apply_overrides(compose(row, scale, root=root), overrides), f"row {row} at scale {scale}")


def preset(row: str, *, scale: str = "paper", n_queries: int | None = None,
           n_blocks: int | None = None) -> FocusGSConfig:
    """The model config of ``row`` at ``scale``; ``n_queries`` / ``n_blocks`` replace the completion's (rows
    without completion ignore them)."""
    cfg = run_preset(row, scale).model
    if cfg.completion is None or (n_queries is None and n_blocks is None):
        return cfg
    comp = dataclasses.replace(cfg.completion,
                               n_queries=cfg.completion.n_queries if n_queries is None else n_queries,
                               n_blocks=cfg.completion.n_blocks if n_blocks is None else n_blocks)
    return dataclasses.replace(cfg, completion=comp)


def scale_resolution(scale: str) -> tuple[int, int]:
    """(H, W) that ``scale`` trains at (its ``data.resolution``)."""
    return run_preset("focusgs", scale).data.resolution


def load_run_config(path: str | None = None, overrides: Sequence[str] = (), *, row: str | None = None,
                    scale: str | None = None) -> RunConfig:
    """What ``focusgs train`` trains: the preset of ``row`` at ``scale`` (both or neither), then the YAML file
    ``path`` (a whole run config, or the changes to the preset), then ``key.path=value`` overrides."""
    if (row is None) != (scale is None):
        raise ConfigError("--row and --scale: give both (a table row at a scale) or neither")
    if row is None and path is None:
        raise ConfigError("no config: give --row ROW --scale SCALE, or --config FILE")
    data = compose(row, scale) if row is not None else {}
    if path is not None:
        data = merge(data, _checked(path, read_yaml(path), ""))
    return _build(apply_overrides(data, overrides), None if row is None else f"row {row} at scale {scale}")


def _check_name(kind: str, name: str, known: Sequence[str]) -> None:
    if name not in known:
        raise ConfigError(f"{kind}: expected one of {', '.join(known)}, got {name!r}")


def _checked(path: str, layer, where: str) -> dict:
    """``layer`` (one YAML file, or its ``where`` part) after :func:`check_layer`; errors name the file."""
    try:
        check_layer(RunConfig, layer, path=where)
    except ConfigError as exc:
        raise type(exc)(f"{path}: {exc}") from None
    return layer or {}


def _fill_n_queries(data: dict) -> None:
    """Set ``model.completion.n_queries`` from ``data.resolution`` unless a file stated it (module docstring)."""
    resolution = data.get("data", {}).get("resolution")
    model = data.setdefault("model", {})
    if resolution is None or model.get("completion", {}) is None:
        return
    model.setdefault("completion", {}).setdefault("n_queries", scaled_queries(paper.N_QUERIES, *resolution))


def _build(data: dict, preset_name: str | None) -> RunConfig:
    """The run config of the merged ``data``; an error names the preset it was built from, if any."""
    try:
        return from_dict(RunConfig, data)
    except ConfigError as exc:
        if preset_name is None:
            raise
        raise type(exc)(f"{preset_name}: {exc}") from exc


__all__ = ["ROWS", "SCALES", "compose", "load_run_config", "preset", "run_preset", "scale_resolution",
           "scaled_queries"]
