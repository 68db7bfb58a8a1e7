"""The nuScenes six-camera rig and ego poses -> world-to-camera matrices.

Frames (docs/conventions.md):
- **ego** (nuScenes): x forward, y left, z up, origin at the rear axle on the ground. The calibration below
  (v1.0-mini log n015, reference table) gives each camera's sensor->ego rotation (w, x, y, z) and
  translation (m), and 1600x900 intrinsics.
- **LiDAR** (idealised LIDAR_TOP): origin at ego (0.944, 0, 1.84) m, axes x = right (ego -y), y = forward
  (ego +x), z = up. The real sensor is within 1 deg of this; we use the exact 90 deg yaw so that the sample
  world frame has exactly the documented axes.
- **world** of a sample = the LiDAR frame of the input (key) frame 0: x right, y forward, z up, metres,
  origin 1.84 m above the ground (Omni-Scene's convention). Ground-truth rendering happens in the scene
  frame; :func:`scene_to_world` maps it to the sample world.
- **camera**: OpenCV (x right, y down, z forward); ``viewmats`` are world-to-camera 4x4.

Camera order everywhere: FRONT, FRONT_RIGHT, FRONT_LEFT, BACK, BACK_LEFT, BACK_RIGHT (Omni-Scene's).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CAMERA_NAMES = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
NATIVE_SIZE = (900, 1600)  # (height, width) of the calibration
RESOLUTIONS = {"224x400": (224, 400), "112x200": (112, 200)}  # name -> (height, width)

# name: (fx = fy, cx, cy, translation sensor->ego [m], quaternion sensor->ego (w, x, y, z)) at 1600x900.
CALIBRATION = {
    "CAM_FRONT": (1266.42, 816.27, 491.51, (1.701, 0.016, 1.511), (0.49980, -0.50303, 0.49978, -0.49737)),
    "CAM_FRONT_RIGHT": (1260.85, 807.97, 495.33, (1.551, -0.493, 1.496), (0.20603, -0.20269, 0.68245, -0.67136)),
    "CAM_FRONT_LEFT": (1272.60, 826.62, 479.75, (1.524, 0.495, 1.509), (0.67573, -0.67363, 0.21214, -0.21123)),
    "CAM_BACK": (809.22, 829.22, 481.78, (0.028, 0.003, 1.579), (0.50379, -0.49740, -0.49419, 0.50455)),
    "CAM_BACK_LEFT": (1256.74, 792.11, 492.78, (1.036, 0.485, 1.591), (0.69242, -0.70316, -0.11648, 0.11203)),
    "CAM_BACK_RIGHT": (1259.51, 807.25, 501.20, (1.015, -0.481, 1.562), (0.12281, -0.13240, -0.70043, 0.69050)),
}
LIDAR_TRANSLATION = (0.944, 0.0, 1.84)  # LIDAR_TOP origin in the ego frame, m
# Cameras adjacent around the car, in azimuth order (for the overlap measure).
RING = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")


def quat_wxyz_to_matrix(q) -> np.ndarray:
    """Rotation matrix [3, 3] of a quaternion (w, x, y, z) (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _rigid(rot: np.ndarray, t) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, t
    return out


def lidar_to_ego() -> np.ndarray:
    """4x4 LiDAR -> ego transform (column-vector)."""
    rot = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # columns: lidar x, y, z in ego
    return _rigid(rot, LIDAR_TRANSLATION)


@dataclass(frozen=True)
class Rig:
    """The six cameras at one resolution.

    Attributes:
        names: camera names in Omni-Scene order, length 6.
        Ks: intrinsics in pixels [6, 3, 3] at (height, width).
        cam_to_ego: camera (OpenCV) -> ego 4x4 [6, 4, 4].
        height, width: image size in pixels.
    """

    names: tuple[str, ...]
    Ks: np.ndarray
    cam_to_ego: np.ndarray
    height: int
    width: int

    @property
    def cam_to_lidar(self) -> np.ndarray:
        """Camera -> LiDAR 4x4 [6, 4, 4] (Omni-Scene's ``sensor2lidar_transform``)."""
        return np.linalg.inv(lidar_to_ego()) @ self.cam_to_ego


def scale_intrinsics(K: np.ndarray, *, src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """K for an image resized from ``src_size`` to ``dst_size`` ((height, width)): rows scaled exactly by
    ``dst_w / src_w`` (fx, cx) and ``dst_h / src_h`` (fy, cy); exact with pixel centres at +0.5."""
    sy, sx = dst_size[0] / src_size[0], dst_size[1] / src_size[1]
    return np.diag([sx, sy, 1.0]) @ np.asarray(K, dtype=np.float64)


def nuscenes_rig(resolution: str | tuple[int, int] = "224x400") -> Rig:
    """The rig at ``resolution`` ("224x400", "112x200", or (height, width))."""
    if isinstance(resolution, str):
        if resolution not in RESOLUTIONS:
            raise ValueError(f"resolution: expected one of {sorted(RESOLUTIONS)} or (height, width), "
                             f"got {resolution!r}")
        size = RESOLUTIONS[resolution]
    else:
        size = tuple(int(s) for s in resolution)
        if len(size) != 2 or min(size) < 1:
            raise ValueError(f"resolution: expected (height, width) of positive ints, got {resolution!r}")
    Ks, c2e = [], []
    for name in CAMERA_NAMES:
        f, cx, cy, t, q = CALIBRATION[name]
        K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
        Ks.append(scale_intrinsics(K, src_size=NATIVE_SIZE, dst_size=size))
        c2e.append(_rigid(quat_wxyz_to_matrix(q), t))
    return Rig(names=CAMERA_NAMES, Ks=np.stack(Ks), cam_to_ego=np.stack(c2e), height=size[0], width=size[1])


def ego_to_scene(position, forward) -> np.ndarray:
    """Ego -> scene 4x4 for an ego on the ground at ``position`` [3] heading along ``forward`` [3] (scene
    frame z up; only the horizontal part of ``forward`` is used)."""
    f = np.array([forward[0], forward[1], 0.0], dtype=np.float64)
    if np.linalg.norm(f) == 0:
        raise ValueError(f"forward: expected a direction with a horizontal component, got {list(forward)}")
    f /= np.linalg.norm(f)
    up = np.array([0.0, 0.0, 1.0])
    left = np.cross(up, f)
    return _rigid(np.stack([f, left, up], axis=1), np.asarray(position, dtype=np.float64))


def scene_to_world(ego_to_scene_key: np.ndarray) -> np.ndarray:
    """Scene -> sample-world 4x4, the world being the LiDAR frame of the key frame's ego pose."""
    return np.linalg.inv(ego_to_scene_key @ lidar_to_ego())


def camera_viewmats(rig: Rig, ego_to_frame: np.ndarray) -> np.ndarray:
    """World-to-camera [6, 4, 4] of the rig for one ego pose ``ego_to_frame`` (ego -> any frame, 4x4):
    the viewmats are then in that frame."""
    return np.linalg.inv(ego_to_frame[None] @ rig.cam_to_ego)


def adjacent_overlap(rig: Rig, *, depth: float | None = None) -> dict[tuple[str, str], float]:
    """Horizontal overlap of each pair of azimuth-adjacent cameras.

    For a pair (A, B), the fraction of A's centre-row pixels whose ray (the point at camera-z ``depth`` m,
    or the direction at infinity when ``depth`` is None: an upper bound, as the baseline only shrinks it)
    lands inside B's image, averaged with the same fraction from B into A.

    Returns:
        {(A, B): fraction in [0, 1]} for the six adjacent pairs in ``RING`` order.
    """
    index = {n: i for i, n in enumerate(rig.names)}
    out = {}
    for a, b in zip(RING, RING[1:] + RING[:1]):
        ia, ib = index[a], index[b]
        out[(a, b)] = 0.5 * (_row_fraction(rig, ia, ib, depth) + _row_fraction(rig, ib, ia, depth))
    return out


def _row_fraction(rig: Rig, ia: int, ib: int, depth: float | None) -> float:
    u = np.arange(rig.width) + 0.5
    v = np.full_like(u, rig.height / 2)
    ray = np.linalg.inv(rig.Ks[ia]) @ np.stack([u, v, np.ones_like(u)])  # [3, W], unit camera z
    a2b = np.linalg.inv(rig.cam_to_ego[ib]) @ rig.cam_to_ego[ia]
    p = a2b[:3, :3] @ ray if depth is None else a2b[:3, :3] @ (ray * depth) + a2b[:3, 3:4]
    z = p[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (rig.Ks[ib] @ p)[:2] / z
    inside = (z > 0) & (uv[0] >= 0) & (uv[0] < rig.width) & (uv[1] >= 0) & (uv[1] < rig.height)
    return float(inside.mean())


__all__ = ["CALIBRATION", "CAMERA_NAMES", "RESOLUTIONS", "RING", "Rig", "adjacent_overlap", "camera_viewmats",
           "ego_to_scene", "lidar_to_ego", "nuscenes_rig", "quat_wxyz_to_matrix", "scale_intrinsics",
           "scene_to_world"]
