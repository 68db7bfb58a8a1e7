"""nuScenes in Omni-Scene's bin layout (no devkit needed), as :class:`focusgs_warp.data.sample.Sample`.

Conventions of ``docs/conventions.md``: world frame = the LiDAR_TOP frame of the bin's centre frame
(x right, y forward, z up), ``viewmats`` world-to-camera OpenCV, ``Ks`` in pixels, images float32
[V, H, W, 3] in [0, 1]. The devkit's table layout is read by :mod:`focusgs_warp.data.nuscenes`.

**Omni-Scene bin layout** (``root`` = Omni-Scene's ``data/nuScenes``)::

    root/interp_12Hz_trainval/bins_{train,val}_3.2m.json      {"bins": [bin_token, ...]}
    root/interp_12Hz_trainval/bin_infos_3.2m/<bin_token>.pkl  {"sensor_info": {sensor: [centre, first, last]}}
    root/samples_small/<CAM>/<stem>.jpg                       224x400 RGB
    root/samples_param_small/<CAM>/<stem>.json                {"camera_intrinsic": 3x3, pixels at 224x400}
    root/samples_dptm_small/<CAM>/<stem>_dpt.npy, _conf.npy   pseudo metric depth [m] and confidence
    root/samples_dpt_small/<CAM>/<stem>.npy                   relative disparity (Depth-Anything-v2)

(``sweeps_*`` likewise for non-key frames). Each sensor_info record holds ``data_path`` (the original
nuScenes path, e.g. ``/datasets/nuScenes/samples/CAM_FRONT/<stem>.jpg``) and the camera-to-LiDAR pose
``sensor2lidar_transform`` (4x4, OpenCV camera) and/or ``sensor2lidar_rotation`` (3x3) +
``sensor2lidar_translation`` (3,). Path mapping (:func:`bin_asset_paths`): the part of ``data_path``
after its last ``samples`` or ``sweeps`` component (``<CAM>/<stem>.jpg``) is re-rooted under
``root/<split>_small``, ``<split>_param_small`` (suffix .json), ``<split>_dptm_small`` (``_dpt.npy`` /
``_conf.npy``) and ``<split>_dpt_small`` (.npy). Omni-Scene does the same by string replacement of
``samples`` -> ``samples_small`` etc. after swapping its dataset prefix for the data root; re-rooting
by path component gives the same files whatever the prefix was.

Protocol (Omni-Scene ``data/dataloader.py``): inputs = the 6 cameras at frame 0 in the order of
:data:`CAMERAS`; targets = cam0[1], cam0[2], cam1[1], ..., cam5[2] (12 novel), then cam0[0] .. cam5[0].
Optional resizing (e.g. 112x200) scales ``Ks`` by the per-axis size ratio (exact for pixel centres at
+0.5); images use area interpolation, depth / confidence / disparity bilinear (Omni-Scene uses PIL's
bicubic / bilinear filters, so resized values differ slightly from theirs).
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from focusgs_warp.data._camera_io import (
    CAMERAS, _check_resolution, _read_json, _rigid_inverse, _stack_views, read_image, resize_view,
)
from focusgs_warp.data.sample import Sample

BIN_VERSION = "interp_12Hz_trainval"


class BinSplit(str, Enum):
    """Omni-Scene's splits: train = all train bins, val = bins_val[:30000:3000][:10] (monitoring),
    test = all val bins (the official evaluation), mini-test = bins_val[0::14][:2048]."""

    TRAIN = "train"
    VAL = "val"
    TEST = "test"
    MINI_TEST = "mini-test"


# ----------------------------------------------------------------------------------------------
# file helpers: every error names the file


def _read_npy(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A float32 [H, W] array; ``shape`` is the expected (H, W)."""
    if not path.is_file():
        raise FileNotFoundError(f"missing file: {path}")
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise ValueError(f"{path}: not a valid .npy array ({exc})") from exc
    arr = np.squeeze(np.asarray(arr, dtype=np.float32))
    if arr.shape != tuple(shape):
        raise ValueError(f"{path}: expected an array of shape {list(shape)} (its image), got {list(arr.shape)}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{path}: contains NaN or inf values")
    return arr


def _resize_array(arr: np.ndarray, resolution: tuple[int, int] | None) -> np.ndarray:
    if resolution is None or resolution == arr.shape:
        return arr
    return cv2.resize(arr, (resolution[1], resolution[0]), interpolation=cv2.INTER_LINEAR)


def relative_depth_from_disparity(disparity: np.ndarray, *, name: str = "disparity") -> np.ndarray:
    """Omni-Scene's relative depth from a relative disparity map [H, W] (Depth-Anything-v2).

    ``ratio = min(max / (min + 0.001), 50)``; ``depth = 1 / max(disp, max / ratio)`` (the far end is
    clamped at 50x the nearest depth); then min-max normalised to [0, 1]. Raises ValueError (naming
    ``name``) for negative disparities, no positive maximum or a constant map (result undefined).
    """
    disp = np.asarray(disparity, dtype=np.float32)
    d_max, d_min = float(disp.max()), float(disp.min())
    if not (d_max > 0 and d_min >= 0):
        raise ValueError(f"{name}: relative disparity must be >= 0 with a positive maximum, "
                         f"got min {d_min}, max {d_max}")
    ratio = min(d_max / (d_min + 0.001), 50.0)
    depth = 1.0 / np.maximum(disp, np.float32(d_max / ratio))
    span = float(depth.max() - depth.min())
    if not span > 0:
        raise ValueError(f"{name}: relative disparity is constant, its normalised depth is undefined")
    return ((depth - depth.min()) / span).astype(np.float32)


def _check_rotation(R: np.ndarray, where: str) -> None:
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise ValueError(f"{where}: not a rotation matrix: {R.tolist()}")


# ----------------------------------------------------------------------------------------------
# Omni-Scene bins


@dataclass(frozen=True)
class BinAssetPaths:
    """The files of one camera frame in Omni-Scene's layout (see the module docstring)."""

    image: Path
    intrinsics: Path
    metric_depth: Path
    metric_conf: Path
    rel_disparity: Path


def bin_asset_paths(root, data_path: str, *, source: str = "data_path") -> BinAssetPaths:
    """Map a record's nuScenes ``data_path`` to its Omni-Scene files under ``root``.

    ``source`` names the record in errors (e.g. the .pkl file and sensor)."""
    parts = Path(str(data_path).replace("\\", "/")).parts
    splits = [i for i, p in enumerate(parts) if p in ("samples", "sweeps")]
    if not splits or splits[-1] == len(parts) - 1:
        raise ValueError(f"{source}: data_path {data_path!r} has no samples/ or sweeps/ component")
    split, rel = parts[splits[-1]], Path(*parts[splits[-1] + 1:])
    root = Path(root)
    depth_base = root / f"{split}_dptm_small" / rel
    return BinAssetPaths(
        image=root / f"{split}_small" / rel,
        intrinsics=(root / f"{split}_param_small" / rel).with_suffix(".json"),
        metric_depth=depth_base.with_name(depth_base.stem + "_dpt.npy"),
        metric_conf=depth_base.with_name(depth_base.stem + "_conf.npy"),
        rel_disparity=(root / f"{split}_dpt_small" / rel).with_suffix(".npy"),
    )


def read_bin_tokens(root, split: BinSplit | str) -> list[str]:
    """The bin tokens of an Omni-Scene split, in file order (see :class:`BinSplit`)."""
    split = BinSplit(split)
    which = "train" if split is BinSplit.TRAIN else "val"
    path = Path(root) / BIN_VERSION / f"bins_{which}_3.2m.json"
    data = _read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("bins"), list) \
            or not all(isinstance(b, str) for b in data["bins"]):
        raise ValueError(f"{path}: expected {{\"bins\": [str, ...]}}")
    bins = data["bins"]
    if split is BinSplit.VAL:
        return bins[:30000:3000][:10]
    if split is BinSplit.MINI_TEST:
        return bins[0::14][:2048]
    return bins


def read_bin_info(root, bin_token: str) -> dict:
    """The ``sensor_info`` dict of one bin: camera name -> list of >= 3 records [centre, first, last].

    The file is a Python pickle (Omni-Scene's format): only read bins from a source you trust."""
    path = Path(root) / BIN_VERSION / "bin_infos_3.2m" / f"{bin_token}.pkl"
    if not path.is_file():
        raise FileNotFoundError(f"missing bin info: {path}")
    try:
        with open(path, "rb") as f:
            info = pickle.load(f)
    except Exception as exc:  # noqa: BLE001 - garbage bytes raise arbitrary errors inside pickle
        raise ValueError(f"{path}: not a readable bin-info pickle ({type(exc).__name__}: {exc})") from exc
    sensors = info.get("sensor_info") if isinstance(info, dict) else None
    if not isinstance(sensors, dict):
        raise ValueError(f"{path}: expected a dict with key 'sensor_info'")
    for cam in CAMERAS:
        frames = sensors.get(cam)
        if not isinstance(frames, (list, tuple)) or len(frames) < 3:
            raise ValueError(f"{path}: sensor_info[{cam!r}] must list >= 3 frames [centre, first, last]")
    return {"path": path, "sensor_info": sensors}


def _record_c2w(rec, where: str) -> np.ndarray:
    """Camera-to-LiDAR 4x4 (OpenCV camera) of a sensor_info record, validated."""
    if not isinstance(rec, dict) or "data_path" not in rec:
        raise ValueError(f"{where}: expected a dict with 'data_path'")
    has_rt = "sensor2lidar_rotation" in rec and "sensor2lidar_translation" in rec
    if "sensor2lidar_transform" not in rec and not has_rt:
        raise ValueError(f"{where}: needs 'sensor2lidar_transform' or 'sensor2lidar_rotation/translation'")
    try:
        if has_rt:
            rt = np.eye(4)
            rt[:3, :3] = np.asarray(rec["sensor2lidar_rotation"], dtype=np.float64).reshape(3, 3)
            rt[:3, 3] = np.asarray(rec["sensor2lidar_translation"], dtype=np.float64).reshape(3)
        c2w = np.asarray(rec["sensor2lidar_transform"], dtype=np.float64).reshape(4, 4) \
            if "sensor2lidar_transform" in rec else rt
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: malformed sensor2lidar pose ({exc})") from exc
    if not np.isfinite(c2w).all() or not np.allclose(c2w[3], [0, 0, 0, 1], atol=1e-6):
        raise ValueError(f"{where}: sensor2lidar_transform must be finite with last row [0, 0, 0, 1]")
    _check_rotation(c2w[:3, :3], where)
    if has_rt and not np.allclose(c2w, rt, atol=1e-4):
        raise ValueError(f"{where}: sensor2lidar_transform disagrees with sensor2lidar_rotation/translation")
    return c2w


def _load_bin_view(root, rec, where: str, resolution, *, depth: bool, disparity: bool) -> dict:
    c2w = _record_c2w(rec, where)
    paths = bin_asset_paths(root, rec["data_path"], source=where)
    param = _read_json(paths.intrinsics)
    try:
        K = np.asarray(param["camera_intrinsic"], dtype=np.float64).reshape(3, 3)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{paths.intrinsics}: expected key 'camera_intrinsic' with a 3x3 matrix") from exc
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{paths.intrinsics}: camera_intrinsic must be finite with fx, fy > 0")
    image = read_image(paths.image)
    hw = image.shape[:2]
    image, K = resize_view(image, K, resolution)
    view = {"image": image, "K": K, "viewmat": _rigid_inverse(c2w), "path": paths.image}
    if depth:
        view["depth"] = _resize_array(_read_npy(paths.metric_depth, hw), resolution)
        view["conf"] = _resize_array(_read_npy(paths.metric_conf, hw), resolution)
    if disparity:
        disp = _resize_array(_read_npy(paths.rel_disparity, hw), resolution)
        view["rel_depth"] = relative_depth_from_disparity(disp, name=str(paths.rel_disparity))
    return view


def bin_view_order() -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """(inputs, targets) as (camera index, frame index) pairs, Omni-Scene's order."""
    inputs = [(c, 0) for c in range(len(CAMERAS))]
    targets = [(c, f) for c in range(len(CAMERAS)) for f in (1, 2)] + inputs
    return inputs, targets


def load_bin(root, bin_token: str, *, resolution: tuple[int, int] | None = None,
             pseudo_depth: bool = True, rel_depth: bool = True) -> Sample:
    """One Omni-Scene bin as a Sample (6 inputs, 18 targets: 12 novel then the inputs).

    Args:
        root: Omni-Scene's data root (holds interp_12Hz_trainval/, samples_small/, ...).
        bin_token: e.g. ``scene<token>_bin010``.
        resolution: (H, W) to resize to (e.g. (112, 200)); None keeps the stored size (224x400).
        pseudo_depth: load the inputs' pseudo metric depth [m] and confidence (samples_dptm_small).
        rel_depth: load the targets' relative depth in [0, 1] (samples_dpt_small, PCC reference).
    """
    resolution = _check_resolution(resolution)
    info = read_bin_info(root, bin_token)
    inputs, targets = bin_view_order()
    views: dict[tuple[int, int], dict] = {}
    for c, f in targets:
        where = f"{info['path']}: sensor_info[{CAMERAS[c]!r}][{f}]"
        views[(c, f)] = _load_bin_view(root, info["sensor_info"][CAMERAS[c]][f], where, resolution,
                                       depth=pseudo_depth and f == 0, disparity=rel_depth)
    shapes = {v["image"].shape for v in views.values()}
    if len(shapes) > 1:
        listing = ", ".join(f"{v['path']}: {list(v['image'].shape)}" for v in views.values())
        raise ValueError(f"bin {bin_token}: images differ in size (pass resolution=): {listing}")
    names = lambda pairs: [f"{CAMERAS[c]}@{f}" for c, f in pairs]  # noqa: E731
    stack = lambda key, pairs: torch.from_numpy(np.stack([views[p][key] for p in pairs])).float()  # noqa: E731
    return Sample(
        key=bin_token,
        inputs=_stack_views([views[p] for p in inputs], names(inputs)),
        targets=_stack_views([views[p] for p in targets], names(targets)),
        pseudo_depth=stack("depth", inputs) if pseudo_depth else None,
        pseudo_conf=stack("conf", inputs) if pseudo_depth else None,
        target_rel_depth=stack("rel_depth", targets) if rel_depth else None,
        novel=[f != 0 for _, f in targets],
    )


class OmniSceneBins(Dataset):
    """Omni-Scene's nuScenes bins as a torch Dataset of :class:`Sample` (see :func:`load_bin`)."""

    def __init__(self, root, split: BinSplit | str = BinSplit.TEST, *,
                 resolution: tuple[int, int] | None = None, pseudo_depth: bool = True,
                 rel_depth: bool = True) -> None:
        self.root = Path(root)
        self.split = BinSplit(split)
        self.resolution = _check_resolution(resolution)
        self.pseudo_depth, self.rel_depth = pseudo_depth, rel_depth
        self.bin_tokens = read_bin_tokens(self.root, self.split)

    def __len__(self) -> int:
        return len(self.bin_tokens)

    def __getitem__(self, index: int) -> Sample:
        return load_bin(self.root, self.bin_tokens[index], resolution=self.resolution,
                        pseudo_depth=self.pseudo_depth, rel_depth=self.rel_depth)


__all__ = [
    "BIN_VERSION", "BinSplit", "BinAssetPaths", "bin_asset_paths", "read_bin_tokens", "read_bin_info",
    "bin_view_order", "relative_depth_from_disparity", "load_bin", "OmniSceneBins",
]
