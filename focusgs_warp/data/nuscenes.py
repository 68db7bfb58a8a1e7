"""nuScenes loaders: the devkit's table layout here, Omni-Scene's bin layout in
:mod:`focusgs_warp.data.omniscene`.

Both produce :class:`focusgs_warp.data.sample.Sample` with the conventions of ``docs/conventions.md``:
world frame = the LiDAR_TOP frame of the input (centre / key) frame (x right, y forward, z up),
``viewmats`` world-to-camera OpenCV, ``Ks`` in pixels, images float32 [V, H, W, 3] in [0, 1].
Shared camera I/O (:data:`CAMERAS`, :func:`read_image`, :func:`resize_view`) lives in
:mod:`focusgs_warp.data._camera_io`.

**Devkit layout** (``root/<version>/`` with the 13 JSON tables, ``root/samples``, ``root/sweeps``): see
:class:`NuScenesTables` and :func:`sample_from_nuscenes`. nuscenes-devkit is optional: a devkit
``NuScenes`` object can be passed wherever a :class:`NuScenesTables` is taken.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path

import numpy as np
from torch.utils.data import Dataset

from focusgs_warp.data._camera_io import (
    CAMERAS, _check_resolution, _read_json, _rigid_inverse, _stack_views, read_image, resize_view,
)
from focusgs_warp.data.sample import Sample

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
          "log", "scene", "sample", "sample_data", "sample_annotation", "map")
REQUIRED_TABLES = ("sensor", "calibrated_sensor", "ego_pose", "scene", "sample", "sample_data")


class NeighbourStep(str, Enum):
    """How target offsets are counted: key frames (``sample`` prev/next, 2 Hz) or the camera's own
    ``sample_data`` chain (``sweep``, about 12 Hz, needs the sweeps/ images)."""

    SAMPLE = "sample"
    SWEEP = "sweep"


class WorldFrame(str, Enum):
    """World frame of a devkit sample: the key frame's LIDAR_TOP frame (x right, y forward, z up, as
    Omni-Scene and docs/conventions.md) or its ego frame (x forward, y left, z up)."""

    LIDAR = "lidar"
    EGO = "ego"


# ----------------------------------------------------------------------------------------------
# devkit layout


def quat_wxyz_to_matrix(q) -> np.ndarray:
    """Rotation matrix [3, 3] of a quaternion (w, x, y, z) (normalised here; nuScenes' order)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _pose(record: dict, where: str) -> np.ndarray:
    """4x4 of a calibrated_sensor (sensor->ego) or ego_pose (ego->global) record."""
    try:
        q = np.asarray(record["rotation"], dtype=np.float64).reshape(4)
        t = np.asarray(record["translation"], dtype=np.float64).reshape(3)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{where}: expected 'rotation' (w, x, y, z) and 'translation' (3)") from exc
    if not np.isfinite(q).all() or not np.isfinite(t).all() or np.linalg.norm(q) < 1e-8:
        raise ValueError(f"{where}: rotation/translation must be finite with a non-zero quaternion")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = quat_wxyz_to_matrix(q), t
    return T


class NuScenesTables:
    """The devkit layout's JSON tables, with the devkit's ``get(table, token)`` interface.

    Like the devkit, key-frame sample_data are indexed per sample in ``sample["data"]`` (channel ->
    sample_data token). The tables of :data:`REQUIRED_TABLES` must exist; the others of the 13 are
    read when present (none of them is needed for cameras).
    """

    def __init__(self, root, *, version: str = "v1.0-trainval") -> None:
        self.dataroot = str(root)
        self.version = version
        folder = Path(root) / version
        if not folder.is_dir():
            raise FileNotFoundError(f"missing nuScenes table folder: {folder}")
        self._index: dict[str, dict[str, dict]] = {}
        for name in TABLES:
            path = folder / f"{name}.json"
            if name not in REQUIRED_TABLES and not path.is_file():
                continue
            records = _read_json(path)
            if not isinstance(records, list) or not all(isinstance(r, dict) and "token" in r for r in records):
                raise ValueError(f"{path}: expected a list of records, each with a 'token'")
            setattr(self, name, records)
            self._index[name] = {r["token"]: r for r in records}
        self._index_key_frames(folder)

    def _index_key_frames(self, folder: Path) -> None:
        for rec in self.sample:
            rec["data"] = {}
        for sd in self.sample_data:
            where = f"{folder / 'sample_data.json'}: record {sd['token']}"
            cs = self.get("calibrated_sensor", sd.get("calibrated_sensor_token", ""), where=where)
            channel = self.get("sensor", cs.get("sensor_token", ""), where=where)["channel"]
            sd["channel"] = channel
            if sd.get("is_key_frame"):
                sample = self.get("sample", sd.get("sample_token", ""), where=where)
                if channel in sample["data"]:
                    raise ValueError(f"{where}: second key frame of {channel} in sample {sample['token']}")
                sample["data"][channel] = sd["token"]

    def get(self, table: str, token: str, *, where: str | None = None) -> dict:
        """The record of ``table`` with ``token``; KeyError naming both when absent."""
        if table not in self._index:
            raise KeyError(f"table {table!r} was not loaded from {self.dataroot}/{self.version}")
        try:
            return self._index[table][token]
        except KeyError:
            raise KeyError(f"{where + ': ' if where else ''}no {table} record with token {token!r}") from None


def open_nuscenes(root, *, version: str = "v1.0-trainval", devkit: bool = False):
    """The devkit layout at ``root``: :class:`NuScenesTables`, or nuscenes-devkit's ``NuScenes`` when
    ``devkit`` (an optional extra: ``pip install focusgs-warp[nuscenes]``)."""
    if not devkit:
        return NuScenesTables(root, version=version)
    try:
        from nuscenes.nuscenes import NuScenes
    except ImportError as exc:
        raise ImportError(f"devkit=True needs nuscenes-devkit (pip install nuscenes-devkit): {exc}") from exc
    return NuScenes(version=version, dataroot=str(root), verbose=False)


def _global_from_sensor(nusc, sd: dict) -> np.ndarray:
    where = f"sample_data {sd['token']}"
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    ego = nusc.get("ego_pose", sd["ego_pose_token"])
    return _pose(ego, f"{where}: ego_pose") @ _pose(cs, f"{where}: calibrated_sensor")


def _neighbour(nusc, sample: dict, cam: str, offset: int, step: NeighbourStep) -> dict:
    """The sample_data of ``cam`` ``offset`` steps from ``sample``'s key frame."""
    direction = "next" if offset > 0 else "prev"
    if cam not in sample["data"]:
        raise ValueError(f"sample {sample['token']}: no key-frame sample_data for {cam}")
    if step is NeighbourStep.SAMPLE:
        rec = sample
        for _ in range(abs(offset)):
            if not rec[direction]:
                raise ValueError(f"sample {sample['token']}: no key frame at offset {offset} (scene boundary)")
            rec = nusc.get("sample", rec[direction])
        if cam not in rec["data"]:
            raise ValueError(f"sample {rec['token']}: no key-frame sample_data for {cam}")
        return nusc.get("sample_data", rec["data"][cam])
    rec = nusc.get("sample_data", sample["data"][cam])
    for _ in range(abs(offset)):
        if not rec[direction]:
            raise ValueError(f"sample {sample['token']}: {cam} has no sample_data at offset {offset}")
        rec = nusc.get("sample_data", rec[direction])
    return rec


def _load_devkit_view(nusc, sd: dict, world_from_global: np.ndarray, resolution) -> dict:
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    K = np.asarray(cs.get("camera_intrinsic") or [], dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"calibrated_sensor {cs['token']}: camera_intrinsic must be 3x3 (is it a camera?)")
    image = read_image(Path(nusc.dataroot) / sd["filename"])
    image, K = resize_view(image, K, resolution)
    c2w = world_from_global @ _global_from_sensor(nusc, sd)
    return {"image": image, "K": K, "viewmat": _rigid_inverse(c2w), "path": sd["filename"]}


def sample_from_nuscenes(nusc, sample_token: str, *, offsets: tuple[int, ...] = (-1, 1),
                         step: NeighbourStep | str = NeighbourStep.SAMPLE,
                         world: WorldFrame | str = WorldFrame.LIDAR,
                         resolution: tuple[int, int] | None = (224, 400)) -> Sample:
    """A Sample from a devkit-layout key frame: its 6 cameras are the inputs; the targets are, per
    camera in :data:`CAMERAS` order, the frames at ``offsets`` (non-zero), then the 6 inputs.

    Args:
        nusc: a :class:`NuScenesTables` or a devkit ``NuScenes``.
        sample_token: the key frame (``sample`` token).
        offsets: target frame offsets, counted as ``step`` says; (-1, 1) = previous and next.
        step: "sample" (key frames, samples/ only) or "sweep" (the camera's 12 Hz chain).
        world: "lidar" (the key frame's LIDAR_TOP frame, default, as Omni-Scene) or "ego".
        resolution: (H, W) to resize to; None keeps 1600x900.
    Poses: ``world <- global = inverse(ego_pose(anchor) [@ calibrated_sensor(LIDAR_TOP)])`` with the
    anchor = the key frame's LIDAR_TOP sample_data; camera ``c2w = world <- global @ ego_pose(sd) @
    calibrated_sensor(sd)``, the nuScenes camera frame being OpenCV already.
    """
    step, world, resolution = NeighbourStep(step), WorldFrame(world), _check_resolution(resolution)
    if not offsets or any(isinstance(o, bool) or not isinstance(o, int) or o == 0 for o in offsets):
        raise ValueError(f"offsets: expected non-zero ints, got {offsets!r}")
    sample = nusc.get("sample", sample_token)
    missing = [c for c in (*CAMERAS, "LIDAR_TOP") if c not in sample["data"]]
    if missing:
        raise ValueError(f"sample {sample_token}: no key-frame sample_data for {', '.join(missing)}")
    anchor = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    if world is WorldFrame.LIDAR:
        global_from_world = _global_from_sensor(nusc, anchor)
    else:
        global_from_world = _pose(nusc.get("ego_pose", anchor["ego_pose_token"]), f"sample_data {anchor['token']}")
    world_from_global = _rigid_inverse(global_from_world)
    pairs_in = [(c, 0) for c in range(len(CAMERAS))]
    pairs_t = [(c, o) for c in range(len(CAMERAS)) for o in offsets] + pairs_in
    views = {}
    for c, o in pairs_t:
        sd = nusc.get("sample_data", sample["data"][CAMERAS[c]]) if o == 0 \
            else _neighbour(nusc, sample, CAMERAS[c], o, step)
        views[(c, o)] = _load_devkit_view(nusc, sd, world_from_global, resolution)
    if len({v["image"].shape for v in views.values()}) > 1:
        raise ValueError(f"sample {sample_token}: images differ in size, pass resolution=(H, W)")
    names = lambda pairs: [f"{CAMERAS[c]}@{o:+d}" if o else f"{CAMERAS[c]}@0" for c, o in pairs]  # noqa: E731
    return Sample(key=sample_token, inputs=_stack_views([views[p] for p in pairs_in], names(pairs_in)),
                  targets=_stack_views([views[p] for p in pairs_t], names(pairs_t)),
                  novel=[o != 0 for _, o in pairs_t])


def key_frame_tokens(nusc, *, offsets: tuple[int, ...] = (-1, 1),
                     step: NeighbourStep | str = NeighbourStep.SAMPLE) -> list[str]:
    """Sample tokens (scene by scene, in time order) whose 6 cameras have every target offset."""
    step = NeighbourStep(step)
    tokens = []
    for scene in nusc.scene:
        token = scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            try:
                for cam in CAMERAS:
                    for o in offsets:
                        _neighbour(nusc, sample, cam, o, step)
                tokens.append(token)
            except ValueError:
                pass  # a frame near a scene boundary (or without some camera): not a sample
            token = sample["next"]
    return tokens


class NuScenesKeyFrames(Dataset):
    """Devkit-layout key frames as a torch Dataset of :class:`Sample` (see :func:`sample_from_nuscenes`)."""

    def __init__(self, nusc, *, offsets: tuple[int, ...] = (-1, 1),
                 step: NeighbourStep | str = NeighbourStep.SAMPLE, world: WorldFrame | str = WorldFrame.LIDAR,
                 resolution: tuple[int, int] | None = (224, 400)) -> None:
        self.nusc, self.offsets, self.step = nusc, tuple(offsets), NeighbourStep(step)
        self.world, self.resolution = WorldFrame(world), _check_resolution(resolution)
        self.tokens = key_frame_tokens(nusc, offsets=self.offsets, step=self.step)

    def __len__(self) -> int:
        return len(self.tokens)

    def __getitem__(self, index: int) -> Sample:
        return sample_from_nuscenes(self.nusc, self.tokens[index], offsets=self.offsets, step=self.step,
                                    world=self.world, resolution=self.resolution)


__all__ = [
    "CAMERAS", "NeighbourStep", "WorldFrame", "read_image", "resize_view", "quat_wxyz_to_matrix",
    "NuScenesTables", "open_nuscenes", "sample_from_nuscenes", "key_frame_tokens", "NuScenesKeyFrames",
]
