"""RealEstate10K in the pixelSplat / MVSplat chunk format, as :class:`focusgs_warp.data.sample.Sample`.

Layout (``root`` = e.g. ``datasets/re10k``)::

    root/<stage>/NNNNNN.torch   torch.save'd list of scenes, each a dict with
                                key (str), url (str), timestamps (int64 [V]),
                                cameras (float32 [V, 18]), images (list of V uint8 1-D tensors: JPEG bytes)
    root/<stage>/index.json     {scene key: chunk file name}
    evaluation index JSON       {scene key: {"context": [i, j], "target": [a, b, c]} | null}

A ``cameras`` row is ``fx, fy, cx, cy`` normalised by the image width / height, two zeros, then the 3x4
world-to-camera matrix (OpenCV, row-major). Pixel intrinsics of a W x H frame are
``fx W, fy H, cx W, cy H`` (pixel centres at +0.5, docs/conventions.md).

Frames are resized so that they cover the output (scale ``s = max(H_out / H, W_out / W)``, size
``round(H s) x round(W s)``, as pixelSplat's crop shim) and centre-cropped at ``((H' - H_out) // 2,
(W' - W_out) // 2)``. The intrinsics follow exactly: ``fx, cx`` scale by ``W' / W``, ``fy, cy`` by
``H' / H``, then ``cx, cy`` shift by the crop offset (pixelSplat keeps the normalised principal point,
off by the sub-pixel crop asymmetry). Images use area interpolation when shrinking (pixelSplat uses
PIL's LANCZOS) and linear when enlarging.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from focusgs_warp.data._camera_io import _read_json
from focusgs_warp.data.sample import Sample, Views

IMAGE_SHAPE = (256, 256)


@dataclass
class Re10kScene:
    """One scene of a chunk.

    Attributes:
        key: scene id (16 hex characters in RealEstate10K).
        url: source video URL ("" when absent).
        timestamps: int64 [V] (microseconds in RealEstate10K).
        cameras: float32 [V, 18] rows (see the module docstring).
        images: V uint8 1-D tensors of JPEG bytes.
        source: the chunk file, for error messages.
    """

    key: str
    url: str
    timestamps: torch.Tensor
    cameras: torch.Tensor
    images: list
    source: Path

    @property
    def count(self) -> int:
        return int(self.cameras.shape[0])


def _check_scene(item, where: str, path: Path) -> Re10kScene:
    if not isinstance(item, dict):
        raise ValueError(f"{where}: expected a dict, got {type(item).__name__}")
    missing = [k for k in ("key", "timestamps", "cameras", "images") if k not in item]
    if missing:
        raise ValueError(f"{where}: missing keys {missing}")
    cams, ts, images = item["cameras"], item["timestamps"], item["images"]
    if not isinstance(cams, torch.Tensor) or cams.dim() != 2 or cams.shape[1] != 18:
        raise ValueError(f"{where}: 'cameras' must be a float tensor [V, 18]")
    v = cams.shape[0]
    if not isinstance(ts, torch.Tensor) or ts.shape != (v,):
        raise ValueError(f"{where}: 'timestamps' must be a tensor [{v}] (one per camera)")
    if not isinstance(images, (list, tuple)) or len(images) != v or not all(
            isinstance(im, torch.Tensor) and im.dtype == torch.uint8 and im.dim() == 1 for im in images):
        raise ValueError(f"{where}: 'images' must be a list of {v} uint8 1-D tensors (JPEG bytes)")
    if not torch.isfinite(cams).all():
        raise ValueError(f"{where}: 'cameras' contains NaN or inf")
    return Re10kScene(key=str(item["key"]), url=str(item.get("url", "")), timestamps=ts,
                      cameras=cams.float(), images=list(images), source=path)


def read_chunk(path) -> list[Re10kScene]:
    """The scenes of one ``.torch`` chunk, validated (errors name the file and the scene)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing chunk: {path}")
    try:
        items = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - a corrupt file raises whatever the unpickler hits
        raise ValueError(f"{path}: not a readable torch chunk ({type(exc).__name__}: {exc})") from exc
    if not isinstance(items, list):
        raise ValueError(f"{path}: expected a list of scene dicts, got {type(items).__name__}")
    return [_check_scene(item, f"{path}: scene {i}", path) for i, item in enumerate(items)]


def read_chunk_index(stage_dir) -> dict[str, str]:
    """``<stage>/index.json``: scene key -> chunk file name."""
    path = Path(stage_dir) / "index.json"
    index = _read_json(path)
    if not isinstance(index, dict) or not all(isinstance(v, str) for v in index.values()):
        raise ValueError(f"{path}: expected {{scene key: chunk file name}}")
    return index


def read_evaluation_index(source) -> dict[str, tuple[list[int], list[int]]]:
    """An evaluation index (path or already-parsed dict): key -> (context, target) frame indices,
    null entries dropped, file order kept."""
    path = None
    if not isinstance(source, dict):
        path = Path(source)
        source = _read_json(path)
        if not isinstance(source, dict):
            raise ValueError(f"{path}: expected {{scene key: {{'context': [...], 'target': [...]}} | null}}")
    where = str(path) if path else "evaluation_index"
    out = {}
    for key, entry in source.items():
        if entry is None:
            continue
        ok = isinstance(entry, dict) and all(
            isinstance(entry.get(k), list) and entry[k]
            and all(isinstance(i, int) and not isinstance(i, bool) for i in entry[k]) for k in ("context", "target"))
        if not ok:
            raise ValueError(f"{where}: entry {key!r} must be {{'context': [int, ...], 'target': [int, ...]}} or null")
        out[key] = (list(entry["context"]), list(entry["target"]))
    return out


def decode_jpeg(data: torch.Tensor, *, where: str) -> np.ndarray:
    """RGB uint8 [H, W, 3] from a uint8 1-D tensor of JPEG bytes (OpenCV)."""
    buf = np.frombuffer(data.contiguous().numpy().tobytes(), dtype=np.uint8)
    image = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if image is None:
        raise ValueError(f"{where}: image bytes are not a decodable JPEG")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def camera_matrices(row: torch.Tensor, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(K in pixels [3, 3], world-to-camera [4, 4]) of one ``cameras`` row for a ``height x width`` frame."""
    r = row.double().numpy()
    K = np.array([[r[0] * width, 0.0, r[2] * width], [0.0, r[1] * height, r[3] * height], [0.0, 0.0, 1.0]])
    w2c = np.eye(4)
    w2c[:3, :] = r[6:].reshape(3, 4)
    return K, w2c


def cover_crop(image: np.ndarray, K: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Resize ``image`` [H, W, 3] to cover ``shape`` (H_out, W_out), centre-crop, and adjust K [3, 3]
    (pixels) exactly; see the module docstring."""
    h, w = image.shape[:2]
    h_out, w_out = shape
    s = max(h_out / h, w_out / w)
    h_s, w_s = round(h * s), round(w * s)  # >= (h_out, w_out) as s >= both ratios
    if (h_s, w_s) != (h, w):
        interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
        image = cv2.resize(image, (w_s, h_s), interpolation=interp)
    row, col = (h_s - h_out) // 2, (w_s - w_out) // 2
    K = np.diag([w_s / w, h_s / h, 1.0]) @ K
    K[0, 2] -= col
    K[1, 2] -= row
    return np.ascontiguousarray(image[row:row + h_out, col:col + w_out]), K


def _check_shape(image_shape) -> tuple[int, int]:
    if (not isinstance(image_shape, (tuple, list)) or len(image_shape) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in image_shape)):
        raise ValueError(f"image_shape: expected (height, width) positive ints, got {image_shape!r}")
    return int(image_shape[0]), int(image_shape[1])


def load_views(scene: Re10kScene, indices: list[int], *, image_shape=IMAGE_SHAPE) -> Views:
    """The frames ``indices`` of ``scene`` decoded, cover-cropped to ``image_shape``, with cameras."""
    image_shape = _check_shape(image_shape)
    images, Ks, viewmats = [], [], []
    for i in indices:
        where = f"{scene.source}: scene {scene.key!r} frame {i}"
        if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < scene.count:
            raise ValueError(f"{where}: frame index out of range [0, {scene.count})")
        image = decode_jpeg(scene.images[i], where=where)
        K, w2c = camera_matrices(scene.cameras[i], *image.shape[:2])
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"{where}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
        image, K = cover_crop(image, K, image_shape)
        images.append(image)
        Ks.append(K)
        viewmats.append(w2c)
    return Views(
        images=torch.from_numpy(np.stack(images)).float() / 255.0,
        Ks=torch.from_numpy(np.stack(Ks)).float(),
        viewmats=torch.from_numpy(np.stack(viewmats)).float(),
        names=[f"{scene.key}@{i}" for i in indices],
    )


def sample_from_scene(scene: Re10kScene, context: list[int], target: list[int], *,
                      image_shape=IMAGE_SHAPE) -> Sample:
    """A Sample: inputs = the ``context`` frames, targets = the ``target`` frames (novel unless also
    a context frame)."""
    return Sample(
        key=scene.key,
        inputs=load_views(scene, context, image_shape=image_shape),
        targets=load_views(scene, target, image_shape=image_shape),
        novel=[t not in context for t in target],
    )


class Re10kDataset(Dataset):
    """RealEstate10K scenes of one split (pixelSplat's "stage") as a torch Dataset of :class:`Sample`.

    Args:
        root: the dataset folder (holds ``<split>/index.json`` and the chunks).
        split: "train" or "test" (any sub-folder name).
        evaluation_index: path or dict ``{key: {"context": [...], "target": [...]} | null}``; the
            non-null keys, in its order, are the samples.
        image_shape: (H, W) of every view, (256, 256) by default.
        allow_missing: skip index keys absent from ``index.json`` (else ValueError listing them).
    """

    def __init__(self, root, split: str = "test", *, evaluation_index, image_shape=IMAGE_SHAPE,
                 allow_missing: bool = False) -> None:
        self.stage_dir = Path(root) / split
        self.image_shape = _check_shape(image_shape)
        self.chunk_of = read_chunk_index(self.stage_dir)
        views = read_evaluation_index(evaluation_index)
        missing = [k for k in views if k not in self.chunk_of]
        if missing and not allow_missing:
            raise ValueError(f"{self.stage_dir / 'index.json'}: {len(missing)} evaluation keys are not indexed, "
                             f"e.g. {missing[:3]} (pass allow_missing=True to skip them)")
        self.entries = [(k, *views[k]) for k in views if k in self.chunk_of]
        self._cache: tuple[Path, dict[str, Re10kScene]] | None = None  # the last chunk read

    def __len__(self) -> int:
        return len(self.entries)

    def scene(self, key: str) -> Re10kScene:
        """The scene ``key``, reading (and caching) its chunk."""
        if key not in self.chunk_of:
            raise KeyError(f"{self.stage_dir / 'index.json'}: no scene {key!r}")
        path = self.stage_dir / self.chunk_of[key]
        if self._cache is None or self._cache[0] != path:
            self._cache = (path, {s.key: s for s in read_chunk(path)})
        scenes = self._cache[1]
        if key not in scenes:
            raise ValueError(f"{path}: scene {key!r} is indexed in index.json but not in the chunk")
        return scenes[key]

    def __getitem__(self, index: int) -> Sample:
        key, context, target = self.entries[index]
        return sample_from_scene(self.scene(key), context, target, image_shape=self.image_shape)


__all__ = [
    "IMAGE_SHAPE", "Re10kScene", "read_chunk", "read_chunk_index", "read_evaluation_index", "decode_jpeg",
    "camera_matrices", "cover_crop", "load_views", "sample_from_scene", "Re10kDataset",
]
