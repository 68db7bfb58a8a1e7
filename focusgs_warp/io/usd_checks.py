"""Validation of Gaussian USD stages: UsdValidation's validators plus our own ParticleField checks.

The stock validators check stage metadata, composition and nesting but nothing inside a
ParticleField (shared/reference/usd_and_ply.md section 3.3), so we check, per
ParticleField3DGaussianSplat and per time sample: one of each float/half pair authored, array lengths
agree with ``positions``, SH length = N (d + 1)^2 with 0 <= d <= 3, finite values, unit quaternions,
positive scales, opacities in [0, 1], an ``extent`` that holds every position; per Points preview:
per-vertex primvar lengths; per Camera: positive focal length and apertures.
"""

from __future__ import annotations

import os

import numpy as np

QUAT_TOL = 1e-3
"""Allowed | |q| - 1 | for a float orientation (float32 storage of a normalised quaternion)."""
QUAT_TOL_HALF = 1e-2
"""Allowed | |q| - 1 | for a half orientation (``orientationsh``: 11-bit mantissa)."""

_PAIRS = ("positions", "orientations", "scales", "opacities", "radiance:sphericalHarmonicsCoefficients")
_WIDTH = {"positions": 3, "orientations": 4, "scales": 3, "opacities": 1,
          "radiance:sphericalHarmonicsCoefficients": 3}


def validate_stage(path_or_stage, *, strict: bool = False, stock: bool = True) -> list[str]:
    """List the problems of a stage (or USD file); empty when it is sound.

    Args:
        path_or_stage: a ``Usd.Stage`` or a path to a USD file.
        strict: raise ``ValueError`` listing every problem instead of returning them.
        stock: also run every validator registered with ``pxr.UsdValidation``.
    Returns:
        one line per problem, ``"<prim path or validator>: <message>"``.
    """
    from pxr import Usd, UsdGeom, UsdVol

    if isinstance(path_or_stage, Usd.Stage):
        stage = path_or_stage
    elif isinstance(path_or_stage, (str, os.PathLike)):
        from focusgs_warp.io.usd import open_stage  # lazy: usd.py imports this module (validate_stage)

        stage = open_stage(path_or_stage)
    else:
        raise TypeError(f"path_or_stage: expected a Usd.Stage or a path, got {type(path_or_stage).__name__}")
    problems = _stock_problems(stage) if stock else []
    for prim in Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)):
        if prim.IsA(UsdVol.ParticleField3DGaussianSplat):
            problems += [f"{prim.GetPath()}: {m}" for m in _field_problems(prim)]
        elif prim.IsA(UsdGeom.Points):
            problems += [f"{prim.GetPath()}: {m}" for m in _points_problems(UsdGeom.Points(prim))]
        elif prim.IsA(UsdGeom.Camera):
            problems += [f"{prim.GetPath()}: {m}" for m in _camera_problems(UsdGeom.Camera(prim))]
    if strict and problems:
        raise ValueError("invalid USD stage:\n  " + "\n  ".join(problems))
    return problems


def _stock_problems(stage) -> list[str]:
    from pxr import UsdValidation

    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    out = []
    for e in errors:
        if e.HasNoError():
            continue
        validator = e.GetValidator()
        source = validator.GetMetadata().name if validator else e.GetName()
        out.append(f"{source}.{e.GetName()} ({e.GetType().displayName}): {e.GetMessage()}")
    return out


def _sample_times(attrs) -> list:
    """Every authored time sample of ``attrs``, or the default time when none is sampled."""
    from pxr import Usd

    times = sorted({t for a in attrs if a for t in a.GetTimeSamples()})
    return [Usd.TimeCode(t) for t in times] if times else [Usd.TimeCode.Default()]


def _authored(prim, name: str):
    """The authored attribute among ``name`` / ``name + 'h'`` (None if neither) and a problem, if any."""
    found = [prim.GetAttribute(n) for n in (name, name + "h")]
    found = [a for a in found if a and a.HasAuthoredValue()]
    if len(found) > 1:
        return found[0], f"both {name} and {name}h are authored (author only one of the pair)"
    return (found[0] if found else None), None


def _field_problems(prim) -> list[str]:
    problems: list[str] = []
    attrs = {}
    for name in _PAIRS:
        attrs[name], issue = _authored(prim, name)
        if issue:
            problems.append(issue)
    degree_attr = prim.GetAttribute("radiance:sphericalHarmonicsDegree")
    if not (degree_attr and degree_attr.HasAuthoredValue()):
        problems.append("radiance:sphericalHarmonicsDegree is not authored (its fallback is 3)")
    degree = degree_attr.Get() if degree_attr else None
    degree = 3 if degree is None else int(degree)
    if not 0 <= degree <= 3:
        problems.append(f"radiance:sphericalHarmonicsDegree must be in 0..3, got {degree}")
    extent = prim.GetAttribute("extent")
    for time in _sample_times(list(attrs.values()) + [extent]):
        problems += [f"{m} (time {time})" for m in _field_values_problems(attrs, extent, degree, time)]
    return problems


def _values(attr, name: str, time, problems: list[str]):
    """An attribute's value at ``time`` as a 2D float64 array, or None (recording type problems)."""
    if attr is None:
        return None
    value = attr.Get(time)
    if value is None:
        problems.append(f"{name} has no value")
        return None
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        problems.append(f"{name} has a non-numeric type {attr.GetTypeName()}")
        return None
    if arr.size == 0:
        return np.zeros((0, _WIDTH[name]))
    arr = arr.reshape(len(arr), -1) if arr.ndim else arr.reshape(1, 1)
    if arr.shape[1] != _WIDTH[name]:
        problems.append(f"{name} has {arr.shape[1]} components per element, expected {_WIDTH[name]}")
        return None
    return arr


def _field_values_problems(attrs, extent, degree: int, time) -> list[str]:
    problems: list[str] = []
    vals = {name: _values(attr, name, time, problems) for name, attr in attrs.items()}
    pos = vals["positions"]
    if pos is None:
        return problems + ["positions (or positionsh) is not authored: the field has no particles"]
    n = len(pos)
    sh_len = n * (degree + 1) ** 2
    for name, arr in vals.items():
        if arr is None:
            continue
        want = sh_len if name.startswith("radiance") else n
        if len(arr) != want:
            problems.append(f"{name} has {len(arr)} elements, expected {want}")
        if not np.isfinite(arr).all():
            problems.append(f"{name} contains NaN or inf values")
    q, s, o = vals["orientations"], vals["scales"], vals["opacities"]
    tol = QUAT_TOL_HALF if q is not None and attrs["orientations"].GetName().endswith("h") else QUAT_TOL
    if q is not None and np.isfinite(q).all() and (np.abs(np.linalg.norm(q, axis=1) - 1.0) > tol).any():
        problems.append(f"orientations are not unit quaternions (| |q| - 1 | > {tol})")
    if s is not None and (s <= 0).any():
        problems.append("scales must be > 0 (linear std-devs, not log scales)")
    if o is not None and ((o < 0) | (o > 1)).any():
        problems.append("opacities must lie in [0, 1] (linear, not logits)")
    problems += _extent_problems(extent, pos, time)
    return problems


def _extent_problems(extent, pos: np.ndarray, time) -> list[str]:
    value = extent.Get(time) if extent and extent.HasAuthoredValue() else None
    if value is None:
        return ["extent is not authored (no extent plugin computes it for ParticleFields)"]
    box = np.asarray(value, dtype=np.float64)
    if box.shape != (2, 3) or not np.isfinite(box).all() or (box[0] > box[1]).any():
        return [f"extent must be two finite points min <= max, got {box.tolist()}"]
    tol = 1e-5 * max(1.0, float(np.abs(box).max()))
    if len(pos) and np.isfinite(pos).all() and ((pos < box[0] - tol) | (pos > box[1] + tol)).any():
        return ["extent does not contain every position"]
    return []


def _points_problems(points) -> list[str]:
    problems: list[str] = []
    pts_attr = points.GetPointsAttr()
    prims = [points.GetWidthsAttr(), points.GetDisplayColorPrimvar().GetAttr(),
             points.GetDisplayOpacityPrimvar().GetAttr()]
    for time in _sample_times([pts_attr] + prims):
        pts = pts_attr.Get(time)
        n = 0 if pts is None else len(pts)
        for attr in prims:
            value = attr.Get(time) if attr and attr.HasAuthoredValue() else None
            if value is not None and len(value) not in (1, n):
                problems.append(f"{attr.GetName()} has {len(value)} elements, expected {n} (time {time})")
            if value is not None and not np.isfinite(np.asarray(value, dtype=np.float64)).all():
                problems.append(f"{attr.GetName()} contains NaN or inf values (time {time})")
    return problems


def _camera_problems(camera) -> list[str]:
    problems: list[str] = []
    attrs = [camera.GetFocalLengthAttr(), camera.GetHorizontalApertureAttr(), camera.GetVerticalApertureAttr()]
    for time in _sample_times(attrs):
        for attr in attrs:
            value = attr.Get(time)
            if value is None or not np.isfinite(value) or value <= 0:
                problems.append(f"{attr.GetName()} must be a finite number > 0, got {value} (time {time})")
    return problems


__all__ = ["QUAT_TOL", "QUAT_TOL_HALF", "validate_stage"]
