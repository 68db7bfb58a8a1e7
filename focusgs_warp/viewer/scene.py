"""What the viewer shows, as pure functions: no server, no browser (unit-testable).

A :class:`ViewerScene` holds a reconstruction's parts (G_base, G_comp, G_vol, or one unsplit set), the
input cameras with their images, the lifted ray segments and the sampled queries. A :class:`ViewState`
says which of them are on and how the Gaussians are coloured; :func:`scene_layers` turns the two into
the list of scene nodes (:class:`Layer`) the server sends to viser.

Conventions (docs/conventions.md): our cameras are OpenCV world-to-camera ``viewmats``; viser poses a
node by its parent-from-local rotation ``wxyz`` and ``position``, and its frusta and client cameras use
the same OpenCV axes (+z forward, +y down), so a frustum's pose is simply camera-to-world.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np
import torch

from focusgs_warp.io.usd_cameras import Cameras
from focusgs_warp.model.gaussians import Gaussians


class Part(str, Enum):
    """The parts of a reconstruction the viewer toggles apart."""

    BASE = "base"  # G_base: pixel-aligned Gaussians
    COMPLETION = "completion"  # G_comp: targeted structure completion
    VOLUME = "volume"  # G_vol: the Omni-Scene-like volume branch
    OTHER = "gaussians"  # an unsplit set (a PLY, or a USD prim with another name)


PART_LABELS = {Part.BASE: "G_base", Part.COMPLETION: "G_comp", Part.VOLUME: "G_vol (volume)",
               Part.OTHER: "Gaussians"}
PART_COLORS = {Part.BASE: (70, 130, 220), Part.COMPLETION: (255, 80, 20), Part.VOLUME: (40, 190, 90),
               Part.OTHER: (150, 150, 150)}
"""RGB of each part when colouring by part."""
FRUSTUM_COLOR = (40, 40, 40)
SEGMENT_COLOR = (240, 200, 0)
QUERY_COLOR = (220, 0, 220)


class ColorBy(str, Enum):
    """How the splats are coloured."""

    RGB = "RGB"  # the model's colours
    PART = "part"  # one colour per part (PART_COLORS)
    OPACITY = "opacity"  # viridis of the opacity in [0, 1]


@dataclass
class ViewerScene:
    """Everything the viewer can show of one reconstruction (CPU tensors).

    Attributes:
        parts: Gaussians [N_p] per part, in the order shown.
        cameras: the V input cameras, or None.
        images: the input images, RGB in [0, 1], [V, H, W, 3], or None.
        segments: lifted ray segments as end points (p0, p1), world metres, [S, 2, 3], or None.
        queries: the sampled completion queries (anchors), world metres, [Q, 3], or None.
        title: shown at the top of the panel (e.g. the file name).
        sky: the sky behind the rasterizer panel's RGB (a ``model.sky.Sky`` or an ``io.usd_sky.LatLongSky``:
            anything with ``colour(dirs)``), or None (black).
    """

    parts: dict[Part, Gaussians]
    cameras: Cameras | None = None
    images: torch.Tensor | None = None
    segments: torch.Tensor | None = None
    queries: torch.Tensor | None = None
    title: str = ""
    sky: object | None = None

    def __post_init__(self) -> None:
        if not self.parts:
            raise ValueError("parts: expected at least one part of Gaussians")
        for part, g in self.parts.items():
            if not isinstance(part, Part) or not isinstance(g, Gaussians) or g.means.dim() != 2:
                raise TypeError(f"parts[{part!r}]: expected Part -> unbatched Gaussians")
        if self.images is not None:
            if self.cameras is None or tuple(self.images.shape) != (self.cameras.count, self.cameras.height,
                                                                     self.cameras.width, 3):
                raise ValueError(f"images: expected [V, H, W, 3] matching the cameras, got {list(self.images.shape)}")
        if self.segments is not None and (self.segments.dim() != 3 or self.segments.shape[1:] != (2, 3)):
            raise ValueError(f"segments: expected [S, 2, 3], got {list(self.segments.shape)}")
        if self.queries is not None and (self.queries.dim() != 2 or self.queries.shape[1] != 3):
            raise ValueError(f"queries: expected [Q, 3], got {list(self.queries.shape)}")


@dataclass(frozen=True)
class ViewState:
    """The panel's toggles."""

    parts: frozenset[Part] = field(default_factory=lambda: frozenset(Part))
    color_by: ColorBy = ColorBy.RGB
    cameras: bool = True
    segments: bool = True
    queries: bool = True
    sky: bool = True  # the scene's sky behind the rasterizer panel (when it has one)


@dataclass(frozen=True)
class Layer:
    """One viser scene node: ``kind`` picks the ``server.scene.add_*`` call, ``data`` its arguments.

    ``variant`` distinguishes versions of the same node (e.g. the colouring), so the server re-sends a
    node only when its name or variant changed.
    """

    name: str
    kind: str  # "splats" | "frustum" | "segments" | "points"
    data: dict = field(compare=False, repr=False)
    variant: str = ""


# ---------------------------------------------------------------------------------------- geometry
def covariances(quats_wxyz: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """World covariances R diag(s^2) R^T [N, 3, 3] from quaternions (w, x, y, z) [N, 4], scales [N, 3]."""
    q = np.asarray(quats_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    rot = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)
    rs = rot * np.asarray(scales, dtype=np.float64)[:, None, :]
    return rs @ rs.transpose(0, 2, 1)


def matrix_to_wxyz(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 of a rotation matrix [3, 3] (Shepperd's method)."""
    m = np.asarray(rot, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0] * 4
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = np.asarray(q) / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def frustum_pose(viewmat_w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """viser ``(wxyz, position)`` of a camera from its OpenCV world-to-camera matrix [4, 4].

    Both use OpenCV camera axes, so this is the camera-to-world rotation and the camera centre.
    """
    c2w = np.linalg.inv(np.asarray(viewmat_w2c, dtype=np.float64))
    return matrix_to_wxyz(c2w[:3, :3]), c2w[:3, 3].copy()


def vertical_fov(K: np.ndarray, height: int) -> float:
    """Vertical field of view [rad] of pinhole intrinsics K [3, 3] for an image ``height`` px tall."""
    return float(2.0 * np.arctan(0.5 * height / float(K[1, 1])))


# ------------------------------------------------------------------------------------------ colours
def viridis(values: np.ndarray) -> np.ndarray:
    """uint8 RGB [N, 3] of values in [0, 1] (OpenCV's viridis)."""
    import cv2

    v = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)[:, 0, ::-1]
    return lut[np.round(v * 255).astype(np.int64)]


def splat_colors(part: Part, g: Gaussians, color_by: ColorBy) -> np.ndarray:
    """Float RGB in [0, 1], [N, 3], of one part's splats under ``color_by``."""
    if color_by is ColorBy.RGB:
        return g.colors.detach().cpu().float().clamp(0, 1).numpy()
    if color_by is ColorBy.PART:
        return np.tile(np.asarray(PART_COLORS[part], np.float32) / 255.0, (g.count, 1))
    return viridis(g.opacities.detach().cpu().numpy()).astype(np.float32) / 255.0


# ------------------------------------------------------------------------------------------- layers
def splat_layer(part: Part, g: Gaussians, color_by: ColorBy) -> Layer:
    """The ``add_gaussian_splats`` arguments of one part."""
    g = g.detach().to("cpu")
    data = {
        "centers": g.means.float().numpy(),
        "covariances": covariances(g.quats.numpy(), g.scales.numpy()).astype(np.float32),
        "rgbs": splat_colors(part, g, color_by),
        "opacities": g.opacities.float().numpy()[:, None],
    }
    return Layer(f"/gaussians/{part.value}", "splats", data, variant=color_by.value)


def frustum_layers(cameras: Cameras, images: torch.Tensor | None, *, scale: float = 0.6) -> list[Layer]:
    """One ``add_camera_frustum`` per input camera (pose, vertical fov, aspect, its image as uint8)."""
    Ks = cameras.Ks.detach().cpu().double().numpy()
    w2c = cameras.viewmats.detach().cpu().double().numpy()
    imgs = None if images is None else (images.detach().cpu().clamp(0, 1).numpy() * 255).round().astype(np.uint8)
    out = []
    for i in range(cameras.count):
        wxyz, position = frustum_pose(w2c[i])
        name = cameras.names[i] if cameras.names else f"camera_{i:02d}"
        data = {"wxyz": wxyz, "position": position, "fov": vertical_fov(Ks[i], cameras.height),
                "aspect": cameras.width / cameras.height, "scale": scale, "color": FRUSTUM_COLOR,
                "image": None if imgs is None else imgs[i]}
        out.append(Layer(f"/cameras/{_node_name(name, i)}", "frustum", data))
    return out


def _node_name(label: str, index: int) -> str:
    safe = "".join(c if c.isalnum() or c in "_-" else "_" for c in label)
    return f"{index:02d}_{safe}" if safe else f"camera_{index:02d}"


def subsample(n: int, limit: int) -> np.ndarray:
    """At most ``limit`` evenly spread indices of ``range(n)`` (deterministic)."""
    if n <= limit:
        return np.arange(n)
    return np.round(np.linspace(0, n - 1, limit)).astype(np.int64)


def scene_layers(scene: ViewerScene, state: ViewState, *, max_segments: int = 1500) -> list[Layer]:
    """The scene nodes to show for ``state``, in drawing order (splats, frusta, segments, queries).

    Parts absent from the scene are ignored; segments are thinned to ``max_segments`` for the browser.
    """
    layers = [splat_layer(p, g, state.color_by) for p, g in scene.parts.items() if p in state.parts]
    if state.cameras and scene.cameras is not None:
        layers += frustum_layers(scene.cameras, scene.images)
    if state.segments and scene.segments is not None and len(scene.segments):
        seg = scene.segments.detach().cpu().float().numpy()
        seg = seg[subsample(len(seg), max_segments)]
        layers.append(Layer("/segments", "segments", {"points": seg, "colors": SEGMENT_COLOR}))
    if state.queries and scene.queries is not None and len(scene.queries):
        pts = scene.queries.detach().cpu().float().numpy()
        layers.append(Layer("/queries", "points", {"points": pts, "colors": QUERY_COLOR}))
    return layers


def visible_gaussians(scene: ViewerScene, state: ViewState) -> Gaussians | None:
    """The union of the parts switched on (what the rasterizer panel renders), or None."""
    parts = [g for p, g in scene.parts.items() if p in state.parts]
    return Gaussians.cat(parts) if parts else None


def initial_view(scene: ViewerScene) -> tuple[np.ndarray, np.ndarray]:
    """A starting ``(position, look_at)`` [m]: above and behind the camera rig, looking ahead of it.

    Without cameras: from a corner of the Gaussians' 5-95 percentile box towards its centre.
    """
    if scene.cameras is not None:
        c2w = np.linalg.inv(scene.cameras.viewmats.detach().cpu().double().numpy())
        centre = c2w[:, :3, 3].mean(0)
        forward = c2w[0, :3, 2].copy()
        forward[2] = 0.0
        norm = np.linalg.norm(forward)
        forward = forward / norm if norm > 1e-6 else np.array([0.0, 1.0, 0.0])  # a camera looking straight down
        return centre - 16.0 * forward + np.array([0.0, 0.0, 20.0]), centre + 12.0 * forward
    means = torch.cat([g.means.detach().cpu().double() for g in scene.parts.values()]).numpy()
    if len(means) == 0:
        return np.array([10.0, 10.0, 10.0]), np.zeros(3)
    lo, hi = np.percentile(means, 5, axis=0), np.percentile(means, 95, axis=0)
    centre = 0.5 * (lo + hi)
    return centre + np.maximum(hi - lo, 1.0) * np.array([0.8, -0.8, 0.8]), centre


__all__ = ["ColorBy", "Layer", "PART_COLORS", "PART_LABELS", "Part", "ViewState", "ViewerScene", "covariances",
           "frustum_layers", "frustum_pose", "initial_view", "matrix_to_wxyz", "scene_layers", "splat_layer",
           "vertical_fov", "visible_gaussians"]
