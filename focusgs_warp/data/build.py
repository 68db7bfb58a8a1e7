"""Build the synthetic ego-centric benchmark from USD scenes (Omni-Scene's bin protocol, reference 1.6).

One sample = one "bin" on a scene's ego path: the ego at arc length ``s`` (frame 0, the input frame), at
``s - d1`` (frame 1, behind) and at ``s + d2`` (frame 2, ahead), ``d1, d2 ~ U(1.6, 2.0)`` m (so a bin spans
>= 3.2 m). Moving cars are at the frame's time ``s_f / speed``. The 18 target views are in Omni-Scene order
``cam0@1, cam0@2, cam1@1, ..., cam5@2, cam0@0, ..., cam5@0``; the 6 inputs are the last 6 targets (the
cameras at frame 0). World frame: the LiDAR frame of frame 0 (``focusgs_warp.data.rig``).

On-disk format (``FORMAT_VERSION``), under ``out_dir/<split>/``:

- ``manifest.json``: format, scene-generator and builder versions, split, resolution ``[H, W]``, seed,
  spp, camera names, view names and the list of samples (key, scene file and its sha256, scene seed,
  ego arc lengths of the three frames, per-sample seed).
- ``<key>/target_00.png ... target_17.png``: RGB uint8 (rendered values, no transfer function).
- ``<key>/cameras.json``: ``Ks [18][3][3]`` (pixels), ``viewmats [18][4][4]`` (world-to-camera, OpenCV),
  ``names [18]``, ``novel [18]``, ``input_index [6]`` (= 12..17).
- ``<key>/arrays.npz`` (float16): ``depth [18, H, W]`` GT camera-z depth in m (0 = sky);
  ``pseudo_depth [6, H, W]`` and ``pseudo_conf [6, H, W]`` (Metric3D-like, per input view);
  ``disparity [18, H, W]`` (DA-v2-like relative disparity per target view; the dataset turns it into the
  PCC reference with Omni-Scene's post-processing). See ``focusgs_warp.data.pseudo_depth``.

Every sample folder is written under a temporary name and renamed when complete; the manifest is written
last (temp file + ``os.replace``), so a crashed build never leaves a readable, partial sample.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass

import numpy as np

from focusgs_warp.checks import check_positive_int
from focusgs_warp.data import pseudo_depth as pdepth
from focusgs_warp.data import rig as rigmod

FORMAT_VERSION = "focusgs-synthetic/1"
BUILDER_VERSION = "focusgs-build/1"
SPLITS = ("train", "val", "test")
FRAME_GAP_M = (1.6, 2.0)  # range of the ego offset between frame 0 and frames 1 / 2, m
PATH_MARGIN_M = 2.5  # keep frames this far from the path ends


def view_names() -> list[str]:
    """The 18 target view names in Omni-Scene order, e.g. ``CAM_FRONT@1``."""
    names = [f"{cam}@{f}" for cam in rigmod.CAMERA_NAMES for f in (1, 2)]
    return names + [f"{cam}@0" for cam in rigmod.CAMERA_NAMES]


@dataclass(frozen=True)
class _Placement:
    key: str
    arc: tuple[float, float, float]  # ego arc length of frames 0, 1, 2, m
    seed: int


def _placements(stem: str, path, scene_index: int, count: int, seed: int) -> list[_Placement]:
    usable = path.length - 2 * (PATH_MARGIN_M + FRAME_GAP_M[1])
    if usable <= 0:
        raise ValueError(f"scene {stem!r}: ego path of {path.length:.1f} m is too short for a bin")
    out = []
    for k in range(count):
        sample_seed = int(np.random.SeedSequence([seed, scene_index, k]).generate_state(1)[0])
        rng = np.random.default_rng(sample_seed)
        s0 = PATH_MARGIN_M + FRAME_GAP_M[1] + (k + rng.uniform(0.1, 0.9)) * usable / count
        d1, d2 = rng.uniform(*FRAME_GAP_M, size=2)
        out.append(_Placement(key=f"{stem}_s{k:03d}", arc=(float(s0), float(s0 - d1), float(s0 + d2)),
                              seed=sample_seed))
    return out


def _umask_mode(mode: int) -> int:
    """``mode`` under the process umask (temp files and folders are created 0600 / 0700)."""
    mask = os.umask(0)
    os.umask(mask)
    return mode & ~mask


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        h.update(f.read())
    return h.hexdigest()


def _render_sample(stage, ego_path, rig, place: _Placement, *, spp: int, device) -> dict:
    """RGB [18, H, W, 3] float, depth [18, H, W], Ks, viewmats (world) for one bin, target order."""
    from focusgs_warp.data.render_gt import prepare_mesh, render_views
    from focusgs_warp.data.scene_gen import TIME_CODES_PER_SECOND
    from focusgs_warp.data.usd_mesh import load_usd_mesh

    poses = [rigmod.ego_to_scene(*ego_path.pose(s)) for s in place.arc]
    s2w = rigmod.scene_to_world(poses[0])
    rgb, depth, viewmats = [], [], []
    for s, e2s in zip(place.arc, poses):
        mesh = load_usd_mesh(stage, time=s / ego_path.speed * TIME_CODES_PER_SECOND)
        out = render_views(prepare_mesh(mesh, device=device), rig.Ks, rigmod.camera_viewmats(rig, e2s),
                           rig.width, rig.height, spp=spp)
        rgb.append(out.rgb.cpu().numpy())
        depth.append(out.depth.cpu().numpy())
        viewmats.append(rigmod.camera_viewmats(rig, s2w @ e2s))
    # frame-major [3, 6] -> Omni-Scene target order: (cam, frame 1), (cam, frame 2) ..., then frame 0.
    order = [(f, c) for c in range(6) for f in (1, 2)] + [(0, c) for c in range(6)]
    return {
        "rgb": np.stack([rgb[f][c] for f, c in order]),
        "depth": np.stack([depth[f][c] for f, c in order]),
        "viewmats": np.stack([viewmats[f][c] for f, c in order]),
        "Ks": np.stack([rig.Ks[c] for _, c in order]),
    }


def _write_sample(folder: str, rendered: dict, place: _Placement) -> None:
    """Write one sample folder atomically (temp folder + rename)."""
    from PIL import Image

    parent = os.path.dirname(folder)
    tmp = tempfile.mkdtemp(prefix=".tmp-", dir=parent)
    try:
        rng = np.random.default_rng(place.seed + 1)
        for i, img in enumerate(rendered["rgb"]):
            Image.fromarray(np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)).save(
                os.path.join(tmp, f"target_{i:02d}.png"))
        depth = rendered["depth"]
        metric = [pdepth.pseudo_metric_depth(d, rng) for d in depth[12:]]
        disparity = [pdepth.pseudo_relative_disparity(d, rng) for d in depth]
        np.savez_compressed(
            os.path.join(tmp, "arrays.npz"),
            depth=depth.astype(np.float16),
            pseudo_depth=np.stack([m[0] for m in metric]).astype(np.float16),
            pseudo_conf=np.stack([m[1] for m in metric]).astype(np.float16),
            disparity=np.stack(disparity).astype(np.float16),
        )
        cameras = {"Ks": rendered["Ks"].tolist(), "viewmats": rendered["viewmats"].tolist(),
                   "names": view_names(), "novel": [True] * 12 + [False] * 6, "input_index": list(range(12, 18))}
        with open(os.path.join(tmp, "cameras.json"), "w") as f:
            json.dump(cameras, f)
        os.chmod(tmp, _umask_mode(0o777))
        if os.path.exists(folder):
            shutil.rmtree(folder)
        os.replace(tmp, folder)
    finally:
        if os.path.exists(tmp):
            shutil.rmtree(tmp)


def _write_json_atomic(path: str, data: dict) -> None:
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".json", dir=os.path.dirname(path))
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1)
        os.chmod(tmp, _umask_mode(0o666))
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def build_dataset(scenes, out_dir, *, split: str, resolution: str = "224x400", samples_per_scene: int = 8,
                  seed: int = 0, spp: int = 4, device="cpu", progress: bool = True) -> dict:
    """Render ``samples_per_scene`` bins from each USD scene into ``out_dir/<split>/``; returns the manifest.

    Args:
        scenes: USD stage files written by ``focusgs scenes generate`` (they hold the ego path).
        out_dir: dataset root; ``<split>/`` is created (existing samples of the same keys are replaced).
        split: "train", "val" or "test".
        resolution: "224x400" or "112x200".
        samples_per_scene: bins per scene, spread along the ego path.
        seed: seeds sample placement and the pseudo depths.
        spp: RGB samples per pixel. device: torch device to ray-cast on.
    """
    from pxr import Usd
    from tqdm import tqdm

    from focusgs_warp.data.scene_gen import GENERATOR_VERSION, read_ego_path

    if split not in SPLITS:
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
    check_positive_int("samples_per_scene", samples_per_scene)
    check_positive_int("seed", seed, minimum=0)
    rig = rigmod.nuscenes_rig(resolution)
    scenes = [os.fspath(s) for s in scenes]
    if not scenes:
        raise ValueError("scenes: expected at least one USD scene file")
    stems = [os.path.splitext(os.path.basename(s))[0] for s in scenes]
    if len(set(stems)) != len(stems):
        raise ValueError(f"scenes: file names must be unique (they name the samples), got {stems}")
    split_dir = os.path.join(os.fspath(out_dir), split)
    os.makedirs(split_dir, exist_ok=True)
    entries = []
    bar = tqdm(total=len(scenes) * samples_per_scene, desc=f"data build {split}", unit="sample",
               disable=not progress)
    for index, (scene, stem) in enumerate(zip(scenes, stems)):
        if not os.path.isfile(scene):
            raise FileNotFoundError(f"scene file not found: {scene!r}")
        stage = Usd.Stage.Open(scene)
        if stage is None:
            raise ValueError(f"{scene!r}: could not open USD stage")
        ego_path = read_ego_path(stage)
        scene_info = stage.GetRootLayer().customLayerData.get("focusgs", {})
        for place in _placements(stem, ego_path, index, samples_per_scene, seed):
            rendered = _render_sample(stage, ego_path, rig, place, spp=spp, device=device)
            _write_sample(os.path.join(split_dir, place.key), rendered, place)
            entries.append({"key": place.key, "scene": os.path.basename(scene), "scene_sha256": _sha256(scene),
                            "scene_seed": scene_info.get("seed"), "ego_arc_m": list(place.arc), "seed": place.seed})
            bar.update(1)
    bar.close()
    manifest = {
        "format": FORMAT_VERSION, "builder": BUILDER_VERSION, "scene_generator": GENERATOR_VERSION,
        "split": split, "resolution": [rig.height, rig.width], "seed": seed, "spp": spp,
        "camera_names": list(rig.names), "view_names": view_names(), "world_frame": "lidar_of_frame0",
        "depth_dtype": "float16", "samples": entries,
    }
    _write_json_atomic(os.path.join(split_dir, "manifest.json"), manifest)
    return manifest


__all__ = ["BUILDER_VERSION", "FORMAT_VERSION", "SPLITS", "build_dataset", "view_names"]
