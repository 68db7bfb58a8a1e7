"""OpenUSD export and import of Gaussians as ``UsdVol.ParticleField3DGaussianSplat`` (usd-core >= 26.3).

Stage layout (Z up, metersPerUnit 1, defaultPrim ``/World``)::

    /World                      Xform (defaultPrim)
    /World/Reconstruction       Xform: one ParticleField3DGaussianSplat per part (e.g. Base, Completion),
                                so a viewer can toggle the targeted completion
    /World/Preview              Xform: optional UsdGeom.Points per part (drawn by stock tools)
    /World/Cameras/<name>       UsdGeom.Camera per input view
    /World/Sky                  optional UsdLux.DomeLight: the predicted sky as a lat-long PNG beside the file

Conversions at this boundary (docs/conventions.md, shared/reference/usd_and_ply.md):
quaternions wxyz -> Gf.Quatf memory (i, j, k, real); scales and opacities are stored linear; colours
become SH degree 0 coefficients ``(rgb - 0.5) / C0`` (the degree is always written: its fallback is 3);
``extent`` is padded by 3 sigma; OpenCV cameras (look down +z, y down) become USD cameras (look down -z,
y up) by ``c2w_usd = c2w_cv @ diag(1, -1, -1, 1)``. ``pxr`` is imported inside functions only.
Cameras live in ``focusgs_warp.io.usd_cameras``, validation in ``focusgs_warp.io.usd_checks``.
"""

from __future__ import annotations

import os
import uuid
import warnings
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from focusgs_warp.checks import check_finite_float
from focusgs_warp.io.usd_cameras import (Cameras, camera_parameters, prim_names, sequence_cameras, usd_camera_to_world,
                                         write_cameras)
from focusgs_warp.io.usd_checks import validate_stage as _validate
from focusgs_warp.io.usd_open import UsdReadError
from focusgs_warp.io.usd_open import open_stage as open_checked
from focusgs_warp.io.usd_open import pxr_message
from focusgs_warp.io.usd_sky import DEFAULT_WIDTH as DEFAULT_SKY_WIDTH
from focusgs_warp.io.usd_sky import LatLongSky, write_sky
from focusgs_warp.model.gaussians import Gaussians
from focusgs_warp.model.sky import Sky

SH_C0 = 0.28209479177387814
"""Degree-0 real spherical-harmonic basis value: colour = 0.5 + SH_C0 * dc."""
USD_EXTENSIONS = (".usd", ".usda", ".usdc")
WORLD, RECONSTRUCTION, PREVIEW = "/World", "/World/Reconstruction", "/World/Preview"


# ----------------------------------------------------------------------------------------- conversion
def gaussians_to_arrays(name: str, g: Gaussians) -> dict[str, np.ndarray]:
    """Validated float32 numpy arrays in USD form (quats as (i, j, k, real), normalised; SH DC)."""
    if not isinstance(g, Gaussians):
        raise TypeError(f"{name}: expected a Gaussians, got {type(g).__name__}")
    if g.means.dim() != 2:
        raise ValueError(f"{name}: expected unbatched Gaussians (means [N, 3]), got means {list(g.means.shape)}")
    arr = {f: getattr(g, f).detach().cpu().to(torch.float64).numpy()
           for f in ("means", "quats", "scales", "opacities", "colors")}
    for f, a in arr.items():
        if not np.isfinite(a).all():
            raise ValueError(f"{name}.{f}: contains NaN or inf values")
    if (arr["scales"] <= 0).any():
        raise ValueError(f"{name}.scales: expected linear std-devs > 0 (not log scales)")
    if ((arr["opacities"] < 0) | (arr["opacities"] > 1)).any():
        raise ValueError(f"{name}.opacities: expected post-sigmoid values in [0, 1]")
    if ((arr["colors"] < 0) | (arr["colors"] > 1)).any():
        raise ValueError(f"{name}.colors: expected post-activation RGB in [0, 1]")
    norm = np.linalg.norm(arr["quats"], axis=1, keepdims=True)
    if (norm < 1e-12).any():
        raise ValueError(f"{name}.quats: zero-norm quaternion at rows {np.flatnonzero(norm[:, 0] < 1e-12)[:5]}")
    q = arr["quats"] / norm
    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    pad = 3.0 * arr["scales"].max(axis=1, keepdims=True)
    n = arr["means"].shape[0]
    extent = (np.stack([(arr["means"] - pad).min(0), (arr["means"] + pad).max(0)]) if n else np.zeros((2, 3)))
    return {
        "positions": f32(arr["means"]), "orientations": f32(q[:, [1, 2, 3, 0]]), "scales": f32(arr["scales"]),
        "opacities": f32(arr["opacities"]), "sh": f32((arr["colors"] - 0.5) / SH_C0),
        "colors": f32(arr["colors"]), "extent": f32(extent),
    }


def _parts(name: str, gaussians) -> dict[str, Gaussians]:
    from pxr import Tf

    if isinstance(gaussians, Gaussians):
        gaussians = {"Gaussians": gaussians}
    if not isinstance(gaussians, Mapping) or not gaussians:
        raise TypeError(f"{name}: expected a Gaussians or a non-empty dict[str, Gaussians]")
    for key in gaussians:
        if not isinstance(key, str) or not Tf.IsValidIdentifier(key):
            raise ValueError(f"{name}: part name {key!r} is not a valid USD prim name (letters, digits, _)")
    return dict(gaussians)


# ------------------------------------------------------------------------------------------ authoring
def _new_stage(*, time_codes_per_second: float | None = None):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.LinearUnits.meters)
    world = UsdGeom.Xform.Define(stage, WORLD)
    stage.SetDefaultPrim(world.GetPrim())
    if time_codes_per_second is not None:
        stage.SetTimeCodesPerSecond(time_codes_per_second)
    return stage


def _write_field(stage, path: str, a: dict[str, np.ndarray], time) -> None:
    """Author one ParticleField3DGaussianSplat at ``time`` (schema order: positions first)."""
    from pxr import Gf, UsdVol, Vt

    f = UsdVol.ParticleField3DGaussianSplat.Define(stage, path)
    f.CreatePositionsAttr().Set(Vt.Vec3fArray.FromNumpy(a["positions"]), time)
    f.CreateOrientationsAttr().Set(Vt.QuatfArray.FromNumpy(a["orientations"]), time)
    f.CreateScalesAttr().Set(Vt.Vec3fArray.FromNumpy(a["scales"]), time)
    f.CreateOpacitiesAttr().Set(Vt.FloatArray.FromNumpy(a["opacities"]), time)
    f.CreateRadianceSphericalHarmonicsDegreeAttr().Set(0)
    f.CreateRadianceSphericalHarmonicsCoefficientsAttr().Set(Vt.Vec3fArray.FromNumpy(a["sh"]), time)
    lo, hi = a["extent"].astype(float)
    f.CreateExtentAttr().Set(Vt.Vec3fArray([Gf.Vec3f(*lo), Gf.Vec3f(*hi)]), time)


def _write_points(stage, path: str, a: dict[str, np.ndarray], time) -> None:
    """A UsdGeom.Points preview: widths 2 sigma (largest axis), per-vertex colour and opacity."""
    from pxr import Gf, UsdGeom, Vt

    p = UsdGeom.Points.Define(stage, path)
    points = Vt.Vec3fArray.FromNumpy(a["positions"])
    widths = Vt.FloatArray.FromNumpy(np.ascontiguousarray(2.0 * a["scales"].max(axis=1, initial=0.0)))
    p.CreatePointsAttr().Set(points, time)
    p.CreateWidthsAttr().Set(widths, time)
    p.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
    p.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(Vt.Vec3fArray.FromNumpy(a["colors"]), time)
    p.CreateDisplayOpacityPrimvar(UsdGeom.Tokens.vertex).Set(Vt.FloatArray.FromNumpy(a["opacities"]), time)
    extent = UsdGeom.Points.ComputeExtent(points, widths) if len(points) else None
    p.CreateExtentAttr().Set(extent if extent is not None else Vt.Vec3fArray([Gf.Vec3f(0.0)] * 2), time)


def _write_frame(stage, parts: dict[str, Gaussians], *, preview_points: bool, time) -> None:
    from pxr import UsdGeom

    UsdGeom.Xform.Define(stage, RECONSTRUCTION)
    if preview_points:
        UsdGeom.Xform.Define(stage, PREVIEW)
    for key, g in parts.items():
        a = gaussians_to_arrays(f"gaussians[{key!r}]", g)
        _write_field(stage, f"{RECONSTRUCTION}/{key}", a, time)
        if preview_points:
            _write_points(stage, f"{PREVIEW}/{key}", a, time)


def _usd_path(name: str, path) -> str:
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in USD_EXTENSIONS:
        raise ValueError(f"{name}: expected a {'/'.join(USD_EXTENSIONS)} path, got {path!r}")
    return path


def _export_layer(layer, tmp_path: str) -> None:
    """Write ``layer`` to ``tmp_path`` (format from the extension). A seam for failure tests."""
    if not layer.Export(tmp_path):
        raise OSError(f"USD could not write {tmp_path!r}")


def save_stage_atomic(stage, path) -> str:
    """Write ``stage``'s root layer to ``path`` via a temp file in the same folder and ``os.replace``."""
    path = _usd_path("path", path)
    folder, base = os.path.split(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    stem, ext = os.path.splitext(base)
    tmp = os.path.join(folder, f".{stem}.{uuid.uuid4().hex[:8]}.tmp{ext}")
    try:
        _export_layer(stage.GetRootLayer(), tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


# --------------------------------------------------------------------------------------------- export
def _check_sky(sky) -> None:
    if sky is not None and not isinstance(sky, (Sky, LatLongSky)):
        raise TypeError(f"sky: expected a focusgs_warp.model.sky.Sky, an io.usd_sky.LatLongSky or None, "
                        f"got {type(sky).__name__}")


def export_gaussians(gaussians: Gaussians | Mapping[str, Gaussians], path, *, cameras: Cameras | None = None,
                     preview_points: bool = False, sky=None, sky_width: int = DEFAULT_SKY_WIDTH) -> str:
    """Write Gaussians (one set, or named parts such as ``{"Base": g_base, "Completion": g_comp}``).

    Args:
        gaussians: a Gaussians [N, ...] (prim ``Gaussians``) or dict part name -> Gaussians; each part is
            a ``/World/Reconstruction/<name>`` ParticleField3DGaussianSplat (toggle it by visibility).
        path: ``.usdc`` / ``.usd`` (crate, fast) or ``.usda`` (text, for debugging).
        cameras: optional input cameras, written as ``/World/Cameras/<name>``.
        preview_points: also write ``/World/Preview/<name>`` UsdGeom.Points for tools without splats.
        sky: optional predicted sky (a ``model.sky.Sky``, e.g. ``Reconstruction.sky``, or a ``LatLongSky`` read
            from another stage), written as the DomeLight
            ``/World/Sky`` with a ``sky_width`` x ``sky_width / 2`` lat-long PNG beside ``path``
            (``focusgs_warp.io.usd_sky``).
    Returns:
        the path written (atomically).
    """
    path = _usd_path("path", path)
    parts = _parts("gaussians", gaussians)
    if cameras is not None and not isinstance(cameras, Cameras):
        raise TypeError(f"cameras: expected a Cameras, got {type(cameras).__name__}")
    _check_sky(sky)
    from pxr import Usd

    stage = _new_stage()
    _write_frame(stage, parts, preview_points=preview_points, time=Usd.TimeCode.Default())
    if cameras is not None:
        write_cameras(stage, cameras, prim_names(cameras.names, cameras.count, "Camera"),
                       Usd.TimeCode.Default())
    if sky is not None:
        write_sky(stage, sky, path, width=sky_width)
    return save_stage_atomic(stage, path)


def export_gaussian_sequence(frames: Sequence[Gaussians | Mapping[str, Gaussians]], path, *,
                             cameras: Cameras | Sequence[Cameras] | None = None, preview_points: bool = False,
                             time_codes: Sequence[float] | None = None,
                             time_codes_per_second: float = 1.0, sky=None,
                             sky_width: int = DEFAULT_SKY_WIDTH) -> str:
    """Write several bins of one drive into one stage as time samples (one per frame).

    Every frame must have the same part names; the Gaussian count may vary per frame (USD holds
    samples of differing lengths rather than interpolating them). Samples of equal lengths are
    linearly interpolated between time codes by USD, which is meaningless across independent bins:
    query integer time codes (``import_gaussians(path, time_code=t)``).

    Args:
        frames: F Gaussians or dicts part name -> Gaussians.
        path: ``.usdc`` / ``.usd`` / ``.usda``.
        cameras: one static Cameras, or F Cameras with the same count and names (time-sampled poses).
        preview_points: also write time-sampled UsdGeom.Points previews.
        time_codes: F increasing time codes (default 0, 1, ..., F - 1).
        time_codes_per_second: the stage's timeCodesPerSecond (e.g. the bin rate in Hz).
        sky: optional sky for the whole drive, as in :func:`export_gaussians` (one static DomeLight, not time
            sampled: the model predicts a sky per bin, so pass the one to show, e.g. the first frame's).
        sky_width: width of its lat-long PNG.
    """
    path = _usd_path("path", path)
    if isinstance(frames, (Gaussians, Mapping)) or not isinstance(frames, Sequence) or not frames:
        raise TypeError("frames: expected a non-empty list of Gaussians or dict[str, Gaussians]")
    parts = [_parts(f"frames[{i}]", f) for i, f in enumerate(frames)]
    for i, p in enumerate(parts):
        if list(p) != list(parts[0]):
            raise ValueError(f"frames[{i}]: part names {list(p)} differ from frames[0]'s {list(parts[0])}")
    codes = [float(t) for t in (range(len(frames)) if time_codes is None else time_codes)]
    if len(codes) != len(frames) or any(b <= a for a, b in zip(codes, codes[1:])):
        raise ValueError(f"time_codes: expected {len(frames)} strictly increasing values, got {codes}")
    cams = sequence_cameras(cameras, len(frames))
    _check_sky(sky)
    stage = _new_stage(time_codes_per_second=check_finite_float(
        "time_codes_per_second", time_codes_per_second, minimum=0.0, strict=True))
    stage.SetStartTimeCode(codes[0])
    stage.SetEndTimeCode(codes[-1])
    for t, frame in zip(codes, parts):
        _write_frame(stage, frame, preview_points=preview_points, time=t)
    if cams:
        names = prim_names(cams[0].names, cams[0].count, "Camera")
        for t, c in zip(codes, cams):
            write_cameras(stage, c, names, t)
    if sky is not None:
        write_sky(stage, sky, path, width=sky_width)
    return save_stage_atomic(stage, path)


# --------------------------------------------------------------------------------------------- import
def open_stage(path):
    """Open a USD file, reloading a layer that this process already holds (files are replaced atomically)."""
    from pxr import Sdf, Tf

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"path: no such USD file {path!r}")
    layer = Sdf.Layer.Find(os.path.abspath(path))
    if layer is not None:
        try:
            layer.Reload(True)
        except Tf.ErrorException as exc:
            raise UsdReadError(f"path: {path!r} is not a readable USD file ({pxr_message(exc)})") from None
    return open_checked(path)


def _read(prim, name: str, time):
    """Value of attribute ``name`` (float) or its ``<name>h`` half twin, as numpy, or None."""
    for attr_name in (name, name + "h"):
        attr = prim.GetAttribute(attr_name)
        if attr and attr.HasAuthoredValue():
            value = attr.Get(time)
            if value is not None:
                return np.asarray(value, dtype=np.float64)
    return None


def _field_to_gaussians(prim, time, world: np.ndarray) -> Gaussians:
    """One ParticleField3DGaussianSplat as Gaussians in world space (schema fallbacks for missing arrays)."""
    path = prim.GetPath()
    pos = _read(prim, "positions", time)
    if pos is None:
        raise ValueError(f"{path}: no positions authored at time {time}")
    n = len(pos)
    quat = _read(prim, "orientations", time)
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)) if quat is None or len(quat) < n else quat[:n]
    scales = _read(prim, "scales", time)
    scales = np.ones((n, 3)) if scales is None or len(scales) < n else scales[:n]
    opac = _read(prim, "opacities", time)
    opac = np.ones(n) if opac is None or len(opac) < n else opac[:n]
    degree = prim.GetAttribute("radiance:sphericalHarmonicsDegree").Get()
    degree = 3 if degree is None else int(degree)
    sh = _read(prim, "radiance:sphericalHarmonicsCoefficients", time)
    k = (degree + 1) ** 2
    dc = np.zeros((n, 3)) if sh is None or len(sh) < n * k else sh[: n * k].reshape(n, k, 3)[:, 0]
    if degree > 0:
        warnings.warn(f"{path}: SH degree {degree}; only the degree-0 colour is imported", stacklevel=3)
    wxyz = quat[:, [3, 0, 1, 2]]
    norm = np.linalg.norm(wxyz, axis=1, keepdims=True)
    if (norm < 1e-12).any():
        raise ValueError(f"{path}: zero-norm orientation quaternion")
    pos, wxyz, scales = _apply_similarity(world, pos, wxyz / norm, scales, path)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    # Displayed colour is clamp(0.5 + C0 dc) (the renderer's rule); exact for colours written from [0, 1].
    return Gaussians(means=t(pos), quats=t(wxyz), scales=t(scales), opacities=t(opac),
                     colors=t(np.clip(0.5 + SH_C0 * dc, 0.0, 1.0)))


def _apply_similarity(m_row: np.ndarray, pos, wxyz, scales, path):
    """Apply a row-vector local-to-world matrix that is a rotation + uniform scale + translation."""
    if np.allclose(m_row, np.eye(4)):
        return pos, wxyz, scales
    a, t = m_row[:3, :3].T, m_row[3, :3]
    s = np.cbrt(np.linalg.det(a))
    if s <= 0 or not np.allclose(a.T @ a, s * s * np.eye(3), atol=1e-6 * s * s):
        raise ValueError(f"{path}: local-to-world transform is not rotation + uniform scale; cannot import")
    r = a / s
    from pxr import Gf

    q = Gf.Matrix4d(np.block([[r.T, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]).tolist())
    rq = q.ExtractRotationQuat()
    w0, (x0, y0, z0) = rq.GetReal(), rq.GetImaginary()
    w, x, y, z = wxyz.T
    out = np.stack([w0 * w - x0 * x - y0 * y - z0 * z, w0 * x + x0 * w + y0 * z - z0 * y,
                    w0 * y - x0 * z + y0 * w + z0 * x, w0 * z + x0 * y - y0 * x + z0 * w], axis=1)
    return pos @ a.T + t, out, scales * s


def import_gaussians(path, *, time_code: float | None = None) -> dict[str, Gaussians]:
    """Read every ParticleField3DGaussianSplat of a USD file as world-space Gaussians.

    Float attributes are preferred, half (``...h``) attributes are the fallback; missing or short
    arrays take the schema fallbacks. Only the SH degree-0 colour is read (higher bands warn).

    Args:
        path: a USD file.
        time_code: the time to read; None reads the default value, or the first sample.
    Returns:
        dict prim path (e.g. ``"/World/Reconstruction/Base"``) -> Gaussians (float32, CPU).
    """
    from pxr import Usd, UsdGeom, UsdVol

    stage = open_stage(path)
    time = Usd.TimeCode.EarliestTime() if time_code is None else Usd.TimeCode(float(time_code))
    cache = UsdGeom.XformCache(time)
    out: dict[str, Gaussians] = {}
    for prim in Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)):
        if prim.IsA(UsdVol.ParticleField3DGaussianSplat):
            world = np.asarray(cache.GetLocalToWorldTransform(prim), dtype=np.float64)
            out[str(prim.GetPath())] = _field_to_gaussians(prim, time, world)
    return out


def sequence_time_codes(path) -> list[float]:
    """The time codes at which a stage's Gaussian positions are sampled (empty for a static stage)."""
    from pxr import UsdVol

    stage = open_stage(path)
    times: set[float] = set()
    for prim in stage.Traverse():
        if prim.IsA(UsdVol.ParticleField3DGaussianSplat):
            for name in ("positions", "positionsh"):
                times.update(prim.GetAttribute(name).GetTimeSamples() if prim.GetAttribute(name) else [])
    return sorted(times)


# -------------------------------------------------------------------------------------------- compose
def compose_stage(scene_usd_path, reconstruction_usd_path, out_path, *,
                  reconstruction_offset: Sequence[float] = (0.0, 0.0, 0.0)) -> str:
    """A stage referencing a scene (``/World/Scene``) and a reconstruction (``/World/Reconstruction``).

    Both files are referenced by relative path (their defaultPrim) so the composed stage stays small;
    a scene with another up axis or unit gets a correcting transform. Our exports then appear as
    ``/World/Reconstruction/Reconstruction/<part>`` and ``/World/Reconstruction/Cameras/<name>``. ``reconstruction_offset`` [m]
    translates the reconstruction, e.g. to view it beside the scene instead of on top of it.
    """
    from pxr import Gf, UsdGeom

    out_path = _usd_path("out_path", out_path)
    offset = [check_finite_float(f"reconstruction_offset[{i}]", v) for i, v in enumerate(reconstruction_offset)]
    if len(offset) != 3:
        raise ValueError(f"reconstruction_offset: expected 3 numbers, got {len(offset)}")
    stage = _new_stage()
    out_dir = os.path.dirname(os.path.abspath(out_path))
    for name, src in (("scene_usd_path", scene_usd_path), ("reconstruction_usd_path", reconstruction_usd_path)):
        _usd_path(name, src)
        src_stage = open_stage(src)
        if not src_stage.GetDefaultPrim():
            raise ValueError(f"{name}: {os.fspath(src)!r} has no defaultPrim to reference")
        prim_path = f"{WORLD}/Scene" if name.startswith("scene") else RECONSTRUCTION
        xf = UsdGeom.Xform.Define(stage, prim_path)
        xf.GetPrim().GetReferences().AddReference(os.path.relpath(os.path.abspath(os.fspath(src)), out_dir))
        if name.startswith("recon") and any(offset):
            xf.AddTranslateOp(opSuffix="offset").Set(Gf.Vec3d(*offset))
        if UsdGeom.GetStageUpAxis(src_stage) == UsdGeom.Tokens.y:
            xf.AddRotateXOp(opSuffix="upAxis").Set(90.0)  # maps +y (up there) to +z (up here)
        mpu = UsdGeom.GetStageMetersPerUnit(src_stage)
        if abs(mpu - 1.0) > 1e-12:
            xf.AddScaleOp(opSuffix="units").Set(Gf.Vec3f(mpu))
    return save_stage_atomic(stage, out_path)


def validate_stage(path_or_stage, *, strict: bool = False, stock: bool = True) -> list[str]:
    """Problems found by UsdValidation's validators and our ParticleField checks (see usd_checks)."""
    return _validate(path_or_stage, strict=strict, stock=stock)


__all__ = [
    "Cameras", "SH_C0", "camera_parameters", "compose_stage", "export_gaussian_sequence", "export_gaussians",
    "gaussians_to_arrays", "import_gaussians", "open_stage", "save_stage_atomic", "sequence_time_codes",
    "usd_camera_to_world", "validate_stage",
]
