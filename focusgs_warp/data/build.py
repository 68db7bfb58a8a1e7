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

A build renders into a temporary folder beside the split and moves the samples in at the end, the
manifest last (temp file + ``os.replace``): a failed or crashed build never leaves a readable, partial
sample, and the manifest lists exactly the samples of the split (a second build merges into it:
:func:`build_dataset`).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass

import numpy as np

from focusgs_warp.atomic import umask_mode
from focusgs_warp.checks import check_positive_int
from focusgs_warp.data import pseudo_depth as pdepth
from focusgs_warp.data import rig as rigmod
from focusgs_warp.data.render_gt import prepare_mesh, render_views
from focusgs_warp.data.scene_gen import GENERATOR_VERSION, TIME_CODES_PER_SECOND, read_ego_path
from focusgs_warp.data.usd_mesh import load_usd_mesh
from focusgs_warp.errors import DataError
from focusgs_warp.io.usd_open import open_stage
from focusgs_warp.report import write_json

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



def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        h.update(f.read())
    return h.hexdigest()


def _render_sample(stage, ego_path, rig, place: _Placement, *, spp: int, device) -> dict:
    """RGB [18, H, W, 3] float, depth [18, H, W], Ks, viewmats (world) for one bin, target order."""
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
        os.chmod(tmp, umask_mode(0o777))
        if os.path.exists(folder):
            shutil.rmtree(folder)
        os.replace(tmp, folder)
    finally:
        if os.path.exists(tmp):
            shutil.rmtree(tmp)


_COMPATIBLE = ("format", "builder", "scene_generator", "resolution", "spp", "seed")
"""Manifest fields that must agree for new samples to be merged into an existing split."""


def build_dataset(scenes, out_dir, *, split: str, resolution: str = "224x400", samples_per_scene: int = 8,
                  seed: int = 0, spp: int = 4, device="cpu", progress: bool = True, overwrite: bool = False) -> dict:
    """Render ``samples_per_scene`` bins from each USD scene into ``out_dir/<split>/``; returns the manifest.

    The split's ``manifest.json`` is the truth about what the split holds. Into an existing split the new
    samples are merged (a sample of the same key, i.e. the same scene name and index, is replaced); that
    needs the same format, builder and scene-generator versions, resolution, spp and seed, else a
    :class:`~focusgs_warp.errors.DataError` names the fields (``overwrite=True`` replaces the split).
    Every argument and scene is checked before anything is written; samples are rendered into a
    temporary folder beside the split and moved in at the end, so a failed build leaves the previous
    split exactly as it was (and creates no split folder).

    Args:
        scenes: USD stage files written by ``focusgs scenes generate`` (they hold the ego path).
        out_dir: dataset root; the split goes in ``<out_dir>/<split>/``.
        split: "train", "val" or "test".
        resolution: "224x400", "112x200", ... or (H, W).
        samples_per_scene: bins per scene, spread along the ego path.
        seed: seeds sample placement and the pseudo depths.
        spp: RGB samples per pixel. device: torch device to ray-cast on.
        overwrite: replace an existing split instead of merging into it.
    """
    from tqdm import tqdm

    if split not in SPLITS:
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
    check_positive_int("samples_per_scene", samples_per_scene)
    check_positive_int("seed", seed, minimum=0)
    check_positive_int("spp", spp)
    rig = rigmod.nuscenes_rig(resolution)
    stages = _open_scenes(scenes)
    split_dir = os.path.join(os.fspath(out_dir), split)
    manifest = {
        "format": FORMAT_VERSION, "builder": BUILDER_VERSION, "scene_generator": GENERATOR_VERSION,
        "split": split, "resolution": [rig.height, rig.width], "seed": seed, "spp": spp,
        "camera_names": list(rig.names), "view_names": view_names(), "world_frame": "lidar_of_frame0",
        "depth_dtype": "float16", "samples": [],
    }
    old = None if overwrite else _existing_manifest(split_dir, manifest)
    for scene, stage in stages:  # read every ego path before rendering anything
        _placements(os.path.splitext(os.path.basename(scene))[0], read_ego_path(stage), 0, samples_per_scene, seed)
    created_root = not os.path.isdir(os.fspath(out_dir))
    os.makedirs(os.fspath(out_dir), exist_ok=True)
    for name in sorted(os.listdir(os.fspath(out_dir))):  # the staging folder of a killed build of this split
        if name.startswith(f".tmp-build-{split}-"):
            warnings.warn(f"removing {os.path.join(os.fspath(out_dir), name)} (left by an interrupted build)",
                          stacklevel=2)
            shutil.rmtree(os.path.join(os.fspath(out_dir), name), ignore_errors=True)
    staging = tempfile.mkdtemp(prefix=f".tmp-build-{split}-", dir=os.fspath(out_dir))
    try:
        bar = tqdm(total=len(stages) * samples_per_scene, desc=f"data build {split}", unit="sample",
                   disable=not progress)
        for index, (scene, stage) in enumerate(stages):
            stem = os.path.splitext(os.path.basename(scene))[0]
            ego_path = read_ego_path(stage)
            scene_info = stage.GetRootLayer().customLayerData.get("focusgs", {})
            sha = _sha256(scene)
            for place in _placements(stem, ego_path, index, samples_per_scene, seed):
                rendered = _render_sample(stage, ego_path, rig, place, spp=spp, device=device)
                _write_sample(os.path.join(staging, place.key), rendered, place)
                manifest["samples"].append({"key": place.key, "scene": os.path.basename(scene), "scene_sha256": sha,
                                            "scene_seed": scene_info.get("seed"), "ego_arc_m": list(place.arc),
                                            "seed": place.seed})
                bar.update(1)
        bar.close()
        _swap_in(staging, split_dir, manifest, old)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        if created_root and not os.listdir(os.fspath(out_dir)):
            os.rmdir(os.fspath(out_dir))
        raise
    return manifest


def _open_scenes(scenes) -> list:
    """(path, Usd.Stage) of every scene, checked before anything is written."""
    scenes = [os.fspath(s) for s in scenes]
    if not scenes:
        raise ValueError("scenes: expected at least one USD scene file")
    stems = [os.path.splitext(os.path.basename(s))[0] for s in scenes]
    if len(set(stems)) != len(stems):
        raise DataError(f"--scenes: file names must be unique (they name the samples), got {stems}")
    out = []
    for scene in scenes:
        out.append((scene, open_stage(scene, what="--scenes")))
    return out


def _existing_manifest(split_dir: str, new: dict) -> dict | None:
    """The manifest of an existing split that ``new`` may be merged into; None when there is no split."""
    if not os.path.exists(split_dir):
        return None
    path = os.path.join(split_dir, "manifest.json")
    if not os.path.isfile(path):
        if os.path.isdir(split_dir) and not os.listdir(split_dir):
            return None
        raise DataError(f"{split_dir}: exists but holds no manifest.json (not a split of `focusgs data build`); "
                        "pass --overwrite to replace it")
    try:
        with open(path) as f:
            old = json.load(f)
        old["samples"] = list(old["samples"])
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{path}: unreadable manifest ({exc}); pass --overwrite to replace the split") from exc
    differ = [k for k in _COMPATIBLE if old.get(k) != new[k]]
    if differ:
        listing = ", ".join(f"{k} {old.get(k)!r} (new {new[k]!r})" for k in differ)
        raise DataError(f"{split_dir}: cannot add samples to this split, it was built with other settings: "
                        f"{listing}; use the same settings, another --out, or --overwrite to replace the split")
    return old


def _swap_in(staging: str, split_dir: str, manifest: dict, old: dict | None) -> None:
    """Move the staged samples into the split and write the merged manifest (last, atomically)."""
    if old is None or not os.path.isdir(split_dir):
        write_json(os.path.join(staging, "manifest.json"), manifest, indent=1)
        os.chmod(staging, umask_mode(0o777))
        if os.path.exists(split_dir):  # overwrite: the old split goes only once the new one is complete
            trash = tempfile.mkdtemp(prefix=".tmp-old-", dir=os.path.dirname(split_dir))
            os.replace(split_dir, os.path.join(trash, "split"))
            os.replace(staging, split_dir)
            shutil.rmtree(trash)
        else:
            os.replace(staging, split_dir)
        return
    new_keys = {e["key"] for e in manifest["samples"]}
    kept = [e for e in old["samples"] if e["key"] not in new_keys]
    for entry in manifest["samples"]:
        target = os.path.join(split_dir, entry["key"])
        if os.path.exists(target):
            shutil.rmtree(target)
        os.replace(os.path.join(staging, entry["key"]), target)
    manifest["samples"] = kept + manifest["samples"]
    write_json(os.path.join(split_dir, "manifest.json"), manifest, indent=1)
    shutil.rmtree(staging)


__all__ = ["BUILDER_VERSION", "FORMAT_VERSION", "SPLITS", "build_dataset", "view_names"]
