"""Differentiable Gaussian rasterization with Warp kernels (gsplat conventions, docs/conventions.md).

Pipeline: EWA projection of every (view, Gaussian) pair -> 16x16 tile binning with one radix sort on
(image | tile | depth) keys -> front-to-back compositing of RGB, depth and alpha for all images in
one launch. Both differentiable stages have hand-written Warp backward kernels wrapped as
``torch.autograd.Function``s, so gradients flow from ``rgb``, ``depth`` and ``alpha`` (and from
``means2d``, whose ``.grad`` after ``retain_grad()`` is the screen-space gradient used by
densification tools, in pixels as gsplat's).

The tensor's device picks the Warp device: CPU tensors run Warp's CPU backend, CUDA tensors Warp's
CUDA backend on torch's current stream, with no host copies (one host read of the intersection count,
as gsplat and the Inria rasterizer do).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum

import torch

from focusgs_warp.checks import (check_device_values, check_finite_float, check_positive_int, check_same_device,
                                 check_tensor, finite_check)

__all__ = ["RasterOutput", "TileTest", "rasterize"]


class TileTest(str, Enum):
    """Which tiles of a Gaussian's extent box it is binned into (``rasterize(tile_test=...)``)."""

    ELLIPSE = "ellipse"  # only those its ellipse at the alpha cut-off reaches (AccuTile-style; fewer pairs)
    BOX = "box"  # every tile of the box, as gsplat 1.x (for A/B timing; same images)


@dataclass
class RasterOutput:
    """What :func:`rasterize` returns. ``[R]`` is present only when ``gaussian_ranges`` is given.

    Attributes:
        rgb: composited colour plus ``(1 - alpha) * background``, [R, V, H, W, 3].
        depth: accumulated camera-z depth ``sum_i w_i z_i`` [m] (not divided by alpha), [R, V, H, W].
        alpha: accumulated opacity ``1 - T_final``, [R, V, H, W].
        expected_depth: ``depth / max(alpha, 1e-10)`` [m] (gsplat's "ED"), [R, V, H, W].
        means2d: projected centres in pixels, [V, N, 2]; differentiable (``retain_grad()`` for densification).
        depths: camera-z depth of every (view, Gaussian) pair [m], [V, N].
        radii: per-axis screen extent in pixels (ceil), 0 where culled, int32 [V, N, 2].
        n_intersections: (Gaussian, tile) intersections per image, int64 [R, V].
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    alpha: torch.Tensor
    expected_depth: torch.Tensor
    means2d: torch.Tensor
    depths: torch.Tensor
    radii: torch.Tensor
    n_intersections: torch.Tensor


def rasterize(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    width: int,
    height: int,
    *,
    background: torch.Tensor | None = None,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    gaussian_ranges: Sequence[tuple[int, int]] | None = None,
    check_finite: bool = True,
    tile_test: TileTest | str = TileTest.ELLIPSE,
    stage: Callable[[str], contextlib.AbstractContextManager] | None = None,
) -> RasterOutput:
    """Render N Gaussians into V views.

    Args:
        means: world centres [m], [N, 3].
        quats: rotations (w, x, y, z), any norm > 0 (normalised inside), [N, 4].
        scales: linear per-axis std-devs >= 0 [m], [N, 3].
        opacities: post-sigmoid opacities in [0, 1], [N].
        colors: post-activation RGB, [N, 3].
        viewmats: world-to-camera (OpenCV), [V, 4, 4].
        Ks: pinhole intrinsics in pixels, [V, 3, 3].
        width, height: image size in pixels.
        background: RGB added with weight ``1 - alpha``: [3] or [V, 3]; default black.
        near_plane, far_plane: pairs with camera z outside [near, far] are culled [m].
        eps2d: low-pass filter added to the 2D covariance diagonal [px^2] (gsplat/Inria 0.3).
        gaussian_ranges: render R Gaussian subsets ``[start, end)`` of the same arrays in one call
            (e.g. ``[(0, N), (N_base, N)]`` for G_base U G_comp and G_comp alone); projection is shared
            and no concatenation copies are made. Outputs gain a leading R axis.
        check_finite: validate the values (one device sync on CUDA): reject NaN/inf anywhere, zero
            quaternions, opacities outside [0, 1], negative scales, fx or fy <= 0 and singular view
            rotations with a ValueError naming the argument. With ``check_finite=False`` (the model's
            fast path, no sync) such Gaussians / views are culled instead (no contribution, zero
            gradients); opacities above 1 are used as given (alpha stays capped at 0.99).
        tile_test: which 16x16 tiles of a Gaussian's extent box it is binned into: ``"ellipse"`` (default)
            only those its ellipse at the alpha cut-off (alpha >= 1/255) reaches, ``"box"`` all of them
            (gsplat 1.x), for timing the two against each other. Images, depth, alpha and gradients are
            the same; ``"box"`` makes more intersections (``n_intersections``), and its ``radii`` stay
            non-zero for pairs whose box meets the image though their ellipse reaches none of its tiles.
        stage: an optional ``stage(name) -> context manager`` wrapped around each step of the forward
            ("project", "bin", "composite"), e.g. the per-stage timer of ``focusgs bench raster``.

    Returns:
        RasterOutput.

    Limitations:
        Classic (not anti-aliased) 3DGS: no Mip-Splatting opacity compensation. Pinhole cameras only.
        Gradients with respect to ``viewmats`` and ``Ks`` are not computed.
    """
    dims = _validate(means, quats, scales, opacities, colors, viewmats, Ks, check_finite)
    width = check_positive_int("width", width)
    height = check_positive_int("height", height)
    near = check_finite_float("near_plane", near_plane, minimum=0.0, strict=True)
    far = _far_plane(far_plane, near)
    eps2d = check_finite_float("eps2d", eps2d, minimum=0.0)
    n, v = dims["N"], dims["V"]
    ranges = _validate_ranges(gaussian_ranges, n)
    backgrounds = _backgrounds(background, v, means)
    tile_test = _tile_test(tile_test)
    stage = stage or contextlib.nullcontext  # nullcontext(name): a no-op stage

    from focusgs_warp.ops import _raster_impl as impl

    with stage("project"):
        means2d_flat, conics, depths, extents = impl.Project.apply(
            means, quats, scales, opacities, viewmats, Ks, width, height, near, far, eps2d)
    # [V, N, 2] is the tensor compositing consumes, so its retained .grad is the full screen-space gradient
    means2d = means2d_flat.view(v, n, 2)
    image_view = torch.arange(v, device=means.device, dtype=torch.int32).repeat(len(ranges))
    image_range = torch.tensor(ranges, dtype=torch.int32, device=means.device).repeat_interleave(v, dim=0)
    with stage("bin"):
        binning = impl.bin_tiles(means2d_flat.detach(), conics.detach(), opacities.detach(), extents,
                                 depths.detach(), image_view, image_range, n, width, height,
                                 ellipse_test=tile_test is TileTest.ELLIPSE)
    with stage("composite"):
        rgb, depth, alpha = impl.Composite.apply(means2d.reshape(v * n, 2), conics, depths, opacities, colors,
                                                 backgrounds.repeat(len(ranges), 1), binning, width, height)

    lead = (len(ranges), v) if gaussian_ranges is not None else (v,)
    rgb = rgb.reshape(*lead, height, width, 3)
    depth = depth.reshape(*lead, height, width)
    alpha = alpha.reshape(*lead, height, width)
    return RasterOutput(
        rgb=rgb,
        depth=depth,
        alpha=alpha,
        expected_depth=depth / alpha.clamp_min(1e-10),
        means2d=means2d,
        depths=depths.reshape(v, n),
        radii=torch.ceil(extents.reshape(v, n, 2)).to(torch.int32) * (binning.visible.reshape(v, n, 1)),
        n_intersections=binning.counts_per_image.reshape(lead),
    )


def _tile_test(tile_test) -> TileTest:
    try:
        return TileTest(tile_test)
    except ValueError:
        raise ValueError(f"tile_test: expected one of {[t.value for t in TileTest]}, got {tile_test!r}") from None


def _validate(means, quats, scales, opacities, colors, viewmats, Ks, check_finite: bool) -> dict:
    dims: dict[str, int] = {}
    floats = (torch.float32, torch.float64)
    args = dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors,
                viewmats=viewmats, Ks=Ks)
    shapes = dict(means=("N", 3), quats=("N", 4), scales=("N", 3), opacities=("N",), colors=("N", 3),
                  viewmats=("V", 4, 4), Ks=("V", 3, 3))
    for name, t in args.items():
        check_tensor(name, t, shapes[name], dims=dims, dtype=floats)
    dtypes = {name: t.dtype for name, t in args.items()}
    if len(set(dtypes.values())) > 1:
        listing = ", ".join(f"{k}={str(d).replace('torch.', '')}" for k, d in dtypes.items())
        raise TypeError(f"all inputs must share one dtype (float32 or float64), got {listing}")
    device = check_same_device(**args)
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"means: expected a CPU or CUDA tensor, got device {device}")
    if dims["V"] == 0:
        raise ValueError("viewmats: expected at least one view, got V=0")
    if check_finite:
        _check_values(args)
    return dims


_DOMAIN = {
    "quats": "a zero quaternion (expected a non-zero norm)",
    "opacities": "values outside [0, 1] (expected post-sigmoid opacities)",
    "scales": "negative values (expected linear std-devs >= 0)",
    "Ks": "fx or fy <= 0 (expected pinhole intrinsics in pixels)",
    "viewmats": "a singular rotation block (expected an invertible world-to-camera transform)",
}


def _check_values(args: dict) -> None:
    """NaN/inf anywhere, then the domain of each input; one reduction and one host read (a single sync on CUDA)."""
    t = args
    rot = t["viewmats"][:, :3, :3]
    det = (rot[:, 0] * torch.linalg.cross(rot[:, 1], rot[:, 2])).sum(-1)
    domain = [
        (t["quats"].square().sum(-1) > 0).all(),
        ((t["opacities"] >= 0) & (t["opacities"] <= 1)).all(),
        (t["scales"] >= 0).all(),
        ((t["Ks"][:, 0, 0] > 0) & (t["Ks"][:, 1, 1] > 0)).all(),
        (det.abs() > 1e-6).all(),  # a rotation has |det| = 1
    ]
    check_device_values([finite_check(name, x) for name, x in t.items()]
                        + [(good, f"{name}: contains {_DOMAIN[name]}") for name, good in zip(_DOMAIN, domain)])


def _far_plane(far_plane, near: float) -> float:
    """``far_plane`` may be +inf (no far culling); it must exceed ``near_plane``."""
    if isinstance(far_plane, (int, float)) and not isinstance(far_plane, bool) and far_plane == float("inf"):
        return 3.0e38
    return check_finite_float("far_plane", far_plane, minimum=near, strict=True)


def _validate_ranges(ranges, n: int) -> list[tuple[int, int]]:
    if ranges is None:
        return [(0, n)]
    out = []
    for i, r in enumerate(ranges):
        if len(r) != 2 or not all(isinstance(x, int) and not isinstance(x, bool) for x in r):
            raise TypeError(f"gaussian_ranges[{i}]: expected a pair of ints (start, end), got {r!r}")
        start, end = r
        if not 0 <= start <= end <= n:
            raise ValueError(f"gaussian_ranges[{i}]: expected 0 <= start <= end <= N={n}, got {r!r}")
        out.append((start, end))
    if not out:
        raise ValueError("gaussian_ranges: expected at least one range")
    return out


def _backgrounds(background, v: int, like: torch.Tensor) -> torch.Tensor:
    if background is None:
        return torch.zeros(v, 3, dtype=like.dtype, device=like.device)
    check_tensor("background", background, dtype=like.dtype, device=like.device, finite=True)
    if background.shape == (3,):
        return background.expand(v, 3).contiguous()
    check_tensor("background", background, (v, 3))
    return background.contiguous()
