"""Building a :class:`~focusgs_warp.viewer.scene.ViewerScene` from a file, a checkpoint or a Reconstruction.

- USD (``focusgs demo`` / ``focusgs export``): every ``ParticleField3DGaussianSplat`` prim; prims named
  ``Base`` / ``Completion`` / ``Volume`` become G_base / G_comp / G_vol, any other name joins an unsplit
  "Gaussians" part. ``/World/Cameras/*`` become frusta (without images: USD stores none). A lat-long DomeLight
  (the exported sky, ``io.usd_sky``) is drawn behind the rasterizer panel's RGB image.
- INRIA PLY: one unsplit part (``focusgs demo`` writes G_final there).
- A checkpoint and a dataset sample: the model is run, and the scene also gets the input images, the
  lifted ray segments (from the reconstruction's query mask and depth) and the sampled queries.

Bad input raises ValueError / FileNotFoundError with one line that names the path.
"""

from __future__ import annotations

import dataclasses
import os
import warnings

import numpy as np
import torch

from focusgs_warp.data.registry import at_root, open_dataset
from focusgs_warp.io import import_gaussians, import_ply
from focusgs_warp.io.usd import open_stage
from focusgs_warp.io.usd_cameras import OPENCV_TO_USD_CAMERA, Cameras
from focusgs_warp.io.usd_sky import read_sky
from focusgs_warp.model.gaussians import Gaussians
from focusgs_warp.ops.lifting import lift_segments
from focusgs_warp.restore import model_from_checkpoint
from focusgs_warp.viewer.scene import Part, ViewerScene

USD_EXTENSIONS = (".usd", ".usda", ".usdc")
PRIM_PARTS = {"base": Part.BASE, "completion": Part.COMPLETION, "volume": Part.VOLUME}


def load_path(path) -> ViewerScene:
    """A ViewerScene of a ``.usd/.usda/.usdc`` reconstruction or an INRIA ``.ply``."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such file")
    ext = os.path.splitext(path)[1].lower()
    if ext == ".ply":
        return ViewerScene(parts={Part.OTHER: import_ply(path)}, title=os.path.basename(path))
    if ext not in USD_EXTENSIONS:
        raise ValueError(f"{path}: expected a .usd/.usda/.usdc reconstruction or an INRIA .ply, "
                         f"got {ext or 'no extension'!r}")
    from pxr import Tf

    try:
        prims = import_gaussians(path)
    except Tf.ErrorException as e:  # a multi-line report from USD's C++ side
        raise ValueError(f"{path}: USD could not open it (not a valid {ext} layer)") from e
    if not prims:
        raise ValueError(f"{path}: no Gaussian prims (UsdVol.ParticleField3DGaussianSplat) in this stage")
    grouped: dict[Part, list[Gaussians]] = {}
    for prim_path, g in prims.items():
        part = PRIM_PARTS.get(prim_path.rsplit("/", 1)[-1].lower(), Part.OTHER)
        grouped.setdefault(part, []).append(g)
    parts = {p: (gs[0] if len(gs) == 1 else Gaussians.cat(gs)) for p in Part for gs in [grouped.get(p)] if gs}
    return ViewerScene(parts=parts, cameras=read_usd_cameras(path), title=os.path.basename(path),
                       sky=_read_usd_sky(path))


def _read_usd_sky(path):
    """The stage's lat-long DomeLight (``io.usd_sky.read_sky``), or None; a texture that cannot be read is
    reported as a warning and the scene shows black behind the Gaussians."""
    try:
        return read_sky(open_stage(path))
    except ValueError as e:
        warnings.warn(f"{path}: the sky is left out: {e}", stacklevel=3)
        return None


def read_usd_cameras(path) -> Cameras | None:
    """The ``UsdGeom.Camera`` prims of a stage as OpenCV Cameras (inverse of ``io.usd_cameras.write_cameras``).

    The image size comes from our ``focusgs:imageSize`` custom data; cameras from other tools get a
    640 px wide image with the filmback's aspect. Cameras of differing sizes keep the first's size.
    Returns None when the stage has no cameras.
    """
    from pxr import Usd, UsdGeom

    stage = open_stage(path)
    time = Usd.TimeCode.EarliestTime()
    cache = UsdGeom.XformCache(time)
    Ks, w2cs, names, size = [], [], [], None
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Camera):
            continue
        get = lambda name: float(prim.GetAttribute(name).Get(time))  # noqa: E731
        h_ap, v_ap = get("horizontalAperture"), get("verticalAperture")
        if size is None:
            custom = prim.GetCustomDataByKey("focusgs:imageSize")
            size = (int(custom[0]), int(custom[1])) if custom is not None else (640, max(1, round(640 * v_ap / h_ap)))
        width, height = size
        fx = get("focalLength") * width / h_ap
        fy = fx * h_ap * height / (width * v_ap)
        cx = width / 2.0 - get("horizontalApertureOffset") * width / h_ap
        cy = height / 2.0 + get("verticalApertureOffset") * height / v_ap
        Ks.append([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        c2w_usd = np.asarray(cache.GetLocalToWorldTransform(prim), dtype=np.float64).T  # row- to column-vector
        w2cs.append(np.linalg.inv(c2w_usd @ OPENCV_TO_USD_CAMERA))  # the diag(1, -1, -1, 1) is its own inverse
        names.append(str(prim.GetCustomDataByKey("focusgs:name") or prim.GetName()))
    if not Ks:
        return None
    t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    return Cameras(Ks=t(Ks), viewmats=t(w2cs), width=size[0], height=size[1], names=names)



def scene_from_reconstruction(recon, sample, config, *, title: str = "", max_segments: int = 20000) -> ViewerScene:
    """A ViewerScene of a model's output: parts, input cameras and images, segments and queries.

    Args:
        recon: a ``focusgs_warp.model.focusgs.Reconstruction`` of ``sample``.
        sample: the Sample it was reconstructed from (its input views give cameras and images).
        config: the model's FocusGSConfig (the segment half-lengths ``ambiguity.kappa_*``).
        max_segments: segments are lifted from at most this many masked pixels (evenly spread).
    """
    views = sample.inputs
    cpu = lambda t: None if t is None else t.detach().cpu()  # noqa: E731
    parts = {Part.BASE: recon.base.detach().to("cpu")}
    if recon.completion is not None:
        parts[Part.COMPLETION] = recon.completion.detach().to("cpu")
    if recon.volume is not None:
        parts[Part.VOLUME] = recon.volume.detach().to("cpu")
    segments = None
    if recon.mask is not None and recon.depth is not None:
        mask = recon.mask.detach().cpu().bool().clone()
        flat = mask.flatten()
        on = torch.nonzero(flat)[:, 0]
        if len(on) > max_segments:  # thin the mask, not the segments, so lifting stays cheap
            keep = on[torch.linspace(0, len(on) - 1, max_segments).round().long()]
            flat.zero_()
            flat[keep] = True
            mask = flat.view_as(mask)
        amb = config.ambiguity
        seg = lift_segments(recon.depth.detach().cpu().float(), mask, views.Ks.detach().cpu().float(),
                            views.viewmats.detach().cpu().float(), kappa_rel=amb.kappa_rel, kappa_abs=amb.kappa_abs)
        segments = torch.stack([seg.p0, seg.p1], dim=1)
    sky = None if recon.sky is None else dataclasses.replace(recon.sky, coeffs=recon.sky.coeffs.detach().cpu())
    return ViewerScene(parts=parts, cameras=Cameras.from_views(views.to("cpu")), images=cpu(views.images),
                       segments=segments, queries=cpu(recon.anchors), title=title, sky=sky)


def scene_from_checkpoint(checkpoint: str, *, data: str | None = None, split: str | None = None, index: int = 0,
                          device: torch.device | str = "cpu") -> ViewerScene:
    """Reconstruct sample ``index`` of ``split`` with a ``focusgs train`` checkpoint (like ``focusgs render``)."""
    if not os.path.isfile(checkpoint):
        raise FileNotFoundError(f"--checkpoint: no such file {checkpoint!r}")
    model, cfg, _ = model_from_checkpoint(checkpoint, device=device)
    data_cfg = at_root(cfg.data, data) if data else cfg.data
    dataset = open_dataset(data_cfg, split or data_cfg.eval_split)
    if not 0 <= index < len(dataset):
        raise ValueError(f"--index: expected 0 <= index < {len(dataset)} (samples in {data_cfg.root!r}), got {index}")
    sample = dataset[index].to(device)
    with torch.no_grad():
        recon = model(sample)
    title = f"{os.path.basename(checkpoint)} / {sample.key}"
    return scene_from_reconstruction(recon, sample, cfg.model, title=title)


__all__ = ["load_path", "read_usd_cameras", "scene_from_checkpoint", "scene_from_reconstruction"]
