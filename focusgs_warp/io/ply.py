"""PLY export and import in the INRIA 3DGS layout (read by SIBR, SuperSplat, gsplat, three.js, ...).

One ``vertex`` element, binary little-endian, every property float32, in the order
``x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 [f_rest_*] opacity scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3``
(shared/reference/rasterizer_anchors.md section 5). Conversions at this boundary:

- ``f_dc = (rgb - 0.5) / C0`` (SH degree 0; colour = 0.5 + C0 f_dc); we write no ``f_rest``.
- ``opacity`` is the logit of the post-sigmoid opacity; ``scale_*`` are log std-devs.
- ``rot_*`` is the quaternion (w, x, y, z), written normalised; normalised again on import (files
  from trainers hold raw quaternions).

Writing uses numpy only (no plyfile at run time) and is atomic (temp file + ``os.replace``).
"""

from __future__ import annotations

import os
import uuid
import warnings

import numpy as np
import torch

from focusgs_warp.io.usd import SH_C0
from focusgs_warp.model.gaussians import Gaussians

_REQUIRED = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
             "rot_0", "rot_1", "rot_2", "rot_3"]
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_SH_REST_COUNTS = {0: 0, 9: 1, 24: 2, 45: 3}


OPACITY_EPS = 1e-6
"""Imported opacities below OPACITY_EPS / 2 or above 1 - OPACITY_EPS / 2 (logits beyond about +-14.5) are
clamped to OPACITY_EPS / 1 - OPACITY_EPS with a warning: both stay strictly inside (0, 1) in float32, so a
PLY -> USD -> PLY round trip can store their logits again (and does not clamp a second time)."""
OPACITY_LOGIT_MAX = float(np.log((1.0 - 0.5 * OPACITY_EPS) / (0.5 * OPACITY_EPS)))


def inria_dtype(sh_rest: int = 0) -> np.dtype:
    """The structured little-endian float32 dtype of one INRIA vertex with ``sh_rest`` f_rest values."""
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(sh_rest)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    return np.dtype([(n, "<f4") for n in names])


def gaussians_to_inria(gaussians: Gaussians) -> np.ndarray:
    """Validated structured array [N] in the INRIA layout (logit opacities, log scales, unit wxyz)."""
    if not isinstance(gaussians, Gaussians):
        raise TypeError(f"gaussians: expected a Gaussians, got {type(gaussians).__name__}")
    if gaussians.means.dim() != 2:
        raise ValueError(f"gaussians: expected unbatched Gaussians (means [N, 3]), got {list(gaussians.means.shape)}")
    a = {f: getattr(gaussians, f).detach().cpu().to(torch.float64).numpy()
         for f in ("means", "quats", "scales", "opacities", "colors")}
    for name, arr in a.items():
        if not np.isfinite(arr).all():
            raise ValueError(f"gaussians.{name}: contains NaN or inf values")
    if (a["scales"] <= 0).any():
        raise ValueError("gaussians.scales: expected linear std-devs > 0 (PLY stores their log)")
    o = a["opacities"]
    if ((o <= 0) | (o >= 1)).any():
        bad = np.flatnonzero((o <= 0) | (o >= 1))
        raise ValueError(f"gaussians.opacities: PLY stores logit(opacity), which needs values strictly in "
                         f"(0, 1); {len(bad)} are not (first at rows {bad[:5].tolist()})")
    if ((a["colors"] < 0) | (a["colors"] > 1)).any():
        raise ValueError("gaussians.colors: expected post-activation RGB in [0, 1]")
    norm = np.linalg.norm(a["quats"], axis=1, keepdims=True)
    if (norm < 1e-12).any():
        raise ValueError("gaussians.quats: contains a zero-norm quaternion")
    q = a["quats"] / norm
    out = np.zeros(len(o), dtype=inria_dtype())
    for i, c in enumerate("xyz"):
        out[c] = a["means"][:, i]
    for i in range(3):
        out[f"f_dc_{i}"] = (a["colors"][:, i] - 0.5) / SH_C0
        out[f"scale_{i}"] = np.log(a["scales"][:, i])
    for i in range(4):
        out[f"rot_{i}"] = q[:, i]
    out["opacity"] = np.log(o) - np.log1p(-o)
    return out


def _ply_header(dtype: np.dtype, count: int) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", f"element vertex {count}"]
    lines += [f"property float {name}" for name in dtype.names]
    return ("\n".join(lines + ["end_header"]) + "\n").encode("ascii")


def export_ply(gaussians: Gaussians, path) -> str:
    """Write ``gaussians`` [N] as an INRIA 3DGS PLY file (atomically); returns the path."""
    path = os.fspath(path)
    if not path.lower().endswith(".ply"):
        raise ValueError(f"path: expected a .ply path, got {path!r}")
    rows = gaussians_to_inria(gaussians)
    folder, base = os.path.split(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".{base}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(_ply_header(rows.dtype, len(rows)))
            _write_rows(f, rows)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def _write_rows(f, rows: np.ndarray) -> None:
    """Write the binary body (a seam for failure tests)."""
    f.write(rows.tobytes())


def _parse_header(f, path: str) -> tuple[list[tuple[str, int, list]], str, int]:
    """(elements [(name, count, [(prop, numpy type)])], byte order '<' or '>', body offset)."""
    if f.readline().strip() != b"ply":
        raise ValueError(f"path: {path!r} is not a PLY file (no 'ply' magic line)")
    elements: list[tuple[str, int, list]] = []
    order = None
    while True:
        line = f.readline()
        if not line:
            raise ValueError(f"path: {path!r} has no end_header line")
        words = line.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format":
            fmt = {"binary_little_endian": "<", "binary_big_endian": ">"}
            if len(words) < 2 or words[1] not in fmt:
                raise ValueError(f"path: {path!r} is {' '.join(words[1:2]) or 'of unknown format'}; only binary "
                                 "PLY is supported")
            order = fmt[words[1]]
        elif words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements:
            if words[1] == "list":
                elements[-1][2].append((words[-1], None))
            elif words[1] in _PLY_TYPES:
                elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise ValueError(f"path: {path!r} has a property of unknown type {words[1]!r}")
    if order is None:
        raise ValueError(f"path: {path!r} has no format line")
    return elements, order, f.tell()


def read_inria(path) -> np.ndarray:
    """The ``vertex`` rows of a binary PLY as a structured array (fields as in the file)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"path: no such PLY file {path!r}")
    with open(path, "rb") as f:
        elements, order, offset = _parse_header(f, path)
    skip = 0
    for name, count, props in elements:
        if any(t is None for _, t in props):
            if name == "vertex":
                raise ValueError(f"path: {path!r} has list properties in its vertex element")
            raise ValueError(f"path: {path!r} has a list-property element {name!r} before 'vertex'")
        dtype = np.dtype([(p, order + t) for p, t in props])
        if name == "vertex":
            data = np.fromfile(path, dtype=dtype, count=count, offset=offset + skip)
            if len(data) != count:
                raise ValueError(f"path: {path!r} is truncated: header says {count} vertices, found {len(data)}")
            return data
        skip += count * dtype.itemsize
    raise ValueError(f"path: {path!r} has no 'vertex' element")


def import_ply(path) -> Gaussians:
    """Read an INRIA 3DGS PLY file as Gaussians (float32, CPU); quaternions are normalised.

    Opacity = sigmoid(logit) clamped into [OPACITY_EPS, 1 - OPACITY_EPS] (a warning counts the clamped
    rows), scales = exp(log scale), colour = clamp(0.5 + C0 f_dc, 0, 1) (the viewers' rule).
    ``f_rest_*`` bands (degree 1..3) are not kept: a warning says so.
    """
    rows = read_inria(path)
    missing = [n for n in _REQUIRED if n not in rows.dtype.names]
    if missing:
        raise ValueError(f"path: {os.fspath(path)!r} is not an INRIA 3DGS PLY: missing properties {missing}")
    rest = sum(1 for n in rows.dtype.names if n.startswith("f_rest_"))
    if rest not in _SH_REST_COUNTS:
        raise ValueError(f"path: {os.fspath(path)!r} has {rest} f_rest properties; expected 0, 9, 24 or 45")
    if rest:
        warnings.warn(f"{os.fspath(path)}: SH degree {_SH_REST_COUNTS[rest]}; only the degree-0 colour is "
                      "imported", stacklevel=2)
    col = lambda *names: np.stack([rows[n].astype(np.float64) for n in names], axis=1)  # noqa: E731
    means, quats = col("x", "y", "z"), col("rot_0", "rot_1", "rot_2", "rot_3")
    log_scales, dc = col("scale_0", "scale_1", "scale_2"), col("f_dc_0", "f_dc_1", "f_dc_2")
    logits = rows["opacity"].astype(np.float64)
    for name, arr in (("xyz", means), ("rot", quats), ("scale", log_scales), ("f_dc", dc), ("opacity", logits)):
        if not np.isfinite(arr).all():
            raise ValueError(f"path: {os.fspath(path)!r} has NaN or inf values in {name}")
    norm = np.linalg.norm(quats, axis=1, keepdims=True)
    if (norm < 1e-12).any():
        raise ValueError(f"path: {os.fspath(path)!r} has zero-norm quaternions at rows "
                         f"{np.flatnonzero(norm[:, 0] < 1e-12)[:5].tolist()}")
    opacities = 0.5 * (1.0 + np.tanh(0.5 * logits))
    # half the bound: values at the bound after a float32 round trip are not clamped (or warned about) again
    outside = (opacities < 0.5 * OPACITY_EPS) | (opacities > 1.0 - 0.5 * OPACITY_EPS)
    if outside.any():  # e.g. logits of +-100: sigmoid rounds to exactly 0 or 1, which no PLY can store again
        warnings.warn(f"{os.fspath(path)}: {int(outside.sum())} opacity logit(s) beyond +-{OPACITY_LOGIT_MAX:.1f} "
                      f"(first at rows {np.flatnonzero(outside)[:5].tolist()}) clamped to opacities in "
                      f"[{OPACITY_EPS:g}, 1 - {OPACITY_EPS:g}], so the Gaussians can be written to PLY again",
                      stacklevel=2)
        opacities = np.clip(opacities, OPACITY_EPS, 1.0 - OPACITY_EPS)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    return Gaussians(means=t(means), quats=t(quats / norm), scales=t(np.exp(log_scales)),
                     opacities=t(opacities), colors=t(np.clip(0.5 + SH_C0 * dc, 0.0, 1.0)))


__all__ = ["export_ply", "gaussians_to_inria", "import_ply", "inria_dtype", "read_inria"]
