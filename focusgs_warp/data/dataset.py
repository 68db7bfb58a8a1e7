"""Torch ``Dataset`` over the synthetic benchmark written by :func:`focusgs_warp.data.build.build_dataset`.

The on-disk format is documented in ``focusgs_warp/data/build.py``. Each item is a
:class:`~focusgs_warp.data.sample.Sample`: 6 input views (frame 0, with GT depth), 18 targets (12 novel, then
the 6 inputs), the pseudo metric depth / confidence of the inputs, and the PCC reference relative depth of
every target (Omni-Scene's post-processing of the DA-v2-like disparity). Missing or corrupt files raise
``FileNotFoundError`` / ``ValueError`` naming the file.
"""

from __future__ import annotations

import json
import os
import zipfile

import numpy as np
import torch

from focusgs_warp import paper
from focusgs_warp.data.build import FORMAT_VERSION, SPLITS
from focusgs_warp.data.pseudo_depth import relative_depth_from_disparity
from focusgs_warp.data.sample import Sample, Views
from focusgs_warp.errors import DataError

NUM_TARGETS = 18
NUM_INPUTS = paper.NUM_VIEWS


def _read_json(path: str) -> dict:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"missing file: {path!r}")
    try:
        with open(path) as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path!r}: corrupt JSON ({exc})") from exc


def _read_png(path: str, shape: tuple[int, int]) -> np.ndarray:
    from PIL import Image

    if not os.path.isfile(path):
        raise FileNotFoundError(f"missing image: {path!r}")
    try:
        with Image.open(path) as img:
            arr = np.asarray(img.convert("RGB"))
    except Exception as exc:  # PIL raises several types for truncated / non-image files
        raise DataError(f"{path!r}: corrupt or unreadable PNG ({exc})") from exc
    if arr.shape[:2] != shape:
        raise DataError(f"{path!r}: expected a {shape[0]}x{shape[1]} image, got {arr.shape[0]}x{arr.shape[1]}")
    return arr


def _read_arrays(path: str, shape: tuple[int, int]) -> dict[str, np.ndarray]:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"missing file: {path!r}")
    want = {"depth": NUM_TARGETS, "pseudo_depth": NUM_INPUTS, "pseudo_conf": NUM_INPUTS, "disparity": NUM_TARGETS}
    try:
        with np.load(path) as data:
            out = {k: np.asarray(data[k], dtype=np.float32) for k in want if k in data.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise DataError(f"{path!r}: corrupt npz archive ({exc})") from exc
    for key, count in want.items():
        if key not in out:
            raise DataError(f"{path!r}: missing array {key!r}")
        if out[key].shape != (count, *shape):
            raise DataError(f"{path!r}: {key} expected shape {[count, *shape]}, got {list(out[key].shape)}")
        if not np.isfinite(out[key]).all():
            raise DataError(f"{path!r}: {key} contains NaN or inf")
    return out


def _read_cameras(path: str) -> dict:
    cams = _read_json(path)
    for key, shape in (("Ks", (NUM_TARGETS, 3, 3)), ("viewmats", (NUM_TARGETS, 4, 4))):
        value = np.asarray(cams.get(key, []), dtype=np.float64)
        if value.shape != shape:
            raise DataError(f"{path!r}: {key} expected shape {list(shape)}, got {list(value.shape)}")
        cams[key] = value
    for key in ("names", "novel", "input_index"):
        if key not in cams:
            raise DataError(f"{path!r}: missing key {key!r}")
    if len(cams["input_index"]) != NUM_INPUTS:
        raise DataError(f"{path!r}: input_index expected {NUM_INPUTS} entries, got {len(cams['input_index'])}")
    return cams


def load_sample(folder: str, *, size: tuple[int, int], key: str | None = None) -> Sample:
    """Read one sample folder at image ``size`` (H, W) into a Sample (float32 tensors on CPU)."""
    cams = _read_cameras(os.path.join(folder, "cameras.json"))
    arrays = _read_arrays(os.path.join(folder, "arrays.npz"), size)
    images = np.stack([_read_png(os.path.join(folder, f"target_{i:02d}.png"), size) for i in range(NUM_TARGETS)])
    images_t = torch.from_numpy(images.astype(np.float32) / 255.0)
    f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    depth = f32(arrays["depth"])
    targets = Views(images=images_t, Ks=f32(cams["Ks"]), viewmats=f32(cams["viewmats"]), depths=depth,
                    names=list(cams["names"]))
    inputs = targets.select(list(cams["input_index"]))
    try:
        rel = np.stack([relative_depth_from_disparity(d) for d in arrays["disparity"]])
    except ValueError as exc:
        raise DataError(f"{os.path.join(folder, 'arrays.npz')!r}: bad disparity ({exc})") from exc
    return Sample(key=key or os.path.basename(folder), inputs=inputs, targets=targets,
                  pseudo_depth=f32(arrays["pseudo_depth"]), pseudo_conf=f32(arrays["pseudo_conf"]),
                  target_rel_depth=f32(rel), novel=[bool(n) for n in cams["novel"]])


class BenchmarkDataset(torch.utils.data.Dataset):
    """The samples of ``root/<split>/`` (see ``build.py`` for the format), in manifest order."""

    def __init__(self, root, split: str) -> None:
        if split not in SPLITS:
            raise DataError(f"split: expected one of {SPLITS}, got {split!r}")
        self.split_dir = os.path.join(os.fspath(root), split)
        path = os.path.join(self.split_dir, "manifest.json")
        self.manifest = _read_json(path)
        if self.manifest.get("format") != FORMAT_VERSION:
            raise DataError(f"{path!r}: expected format {FORMAT_VERSION!r}, got {self.manifest.get('format')!r}")
        try:
            self.size = tuple(int(s) for s in self.manifest["resolution"])
            self.keys = [entry["key"] for entry in self.manifest["samples"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"{path!r}: malformed manifest ({exc!r})") from exc

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, index: int) -> Sample:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index: expected an int in [-{len(self)}, {len(self)}), got {index}")
        key = self.keys[index]
        return load_sample(os.path.join(self.split_dir, key), size=self.size, key=key)


__all__ = ["BenchmarkDataset", "load_sample"]
