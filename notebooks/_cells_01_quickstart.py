"""Cells of notebooks/01_quickstart.ipynb (scene -> sample -> reconstruct -> render -> metrics -> export)."""

CELLS = [
    ("md", r"""
# 01 · Quickstart: scene → sample → FocusGS → novel views → USD / PLY

This notebook runs the whole FocusGS pipeline once, on CPU, at the demo checkpoint's resolution (112×200):

1. generate a procedural street scene (a USD stage) and build **one benchmark sample** from it
   (6 input cameras at frame 0, 18 target views: 12 novel + the 6 inputs);
2. reconstruct it with `FocusGS` and the checkpoint shipped in the package (`focusgs_warp/assets/demo.pt`,
   trained by `focusgs train` on a GPU, see `docs/demo_checkpoint.md`): pixel-aligned base Gaussians `G_base` plus `N_q`
   targeted completion Gaussians `G_comp` placed on the depth-discontinuity manifold;
3. render the 18 target views, score them (PSNR, SSIM, depth PCC);
4. export the reconstruction as OpenUSD (`UsdVol.ParticleField3DGaussianSplat`, base and completion as separate
   prims, the six input cameras) and as an INRIA 3DGS PLY, and validate the stage.

Everything is written to a temporary folder (or `$FOCUSGS_NOTEBOOK_OUT/01_quickstart`); nothing in the repository
is touched. Set `FOCUSGS_NOTEBOOK_DEVICE=cuda` to run on a GPU.
"""),
    ("code", r"""
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

import focusgs_warp

DEVICE = torch.device(os.environ.get("FOCUSGS_NOTEBOOK_DEVICE", "cpu"))
_root = os.environ.get("FOCUSGS_NOTEBOOK_OUT")
OUT = Path(_root) / "01_quickstart" if _root else Path(tempfile.mkdtemp(prefix="focusgs_01_"))
OUT.mkdir(parents=True, exist_ok=True)
torch.manual_seed(0)
print("device:", DEVICE, "| outputs in", OUT)


def to_uint8(rgb):
    # float RGB [H, W, 3] in [0, 1] (tensor or array) -> uint8 BGR for cv2
    rgb = rgb.detach().cpu().numpy() if torch.is_tensor(rgb) else np.asarray(rgb)
    return cv2.cvtColor((np.clip(rgb, 0, 1) * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR)


def show_png(path, image_bgr):
    # save with cv2; show inline when running under IPython (no matplotlib needed)
    cv2.imwrite(str(path), image_bgr)
    try:
        from IPython.display import Image, display
        display(Image(filename=str(path)))
    except ImportError:
        print("wrote", path)
"""),
    ("md", r"""
## 1. A scene and one benchmark sample

`generate_scene(seed, path)` writes a procedural street (Z-up, metres; the ego path and moving cars are stored in the
stage). Seed 1 reproduces `scenes/street_0001.usda` byte for byte. `build_dataset` then ray-casts one "bin" of the ego
path at the checkpoint's resolution (1 sample per pixel here to keep it fast; the benchmark uses 4) and writes the sample folder
(PNG targets, cameras, GT depth, pseudo depth); `BenchmarkDataset` reads it back as a `Sample`.
"""),
    ("code", r"""
from focusgs_warp.data.build import build_dataset
from focusgs_warp.data.dataset import BenchmarkDataset
from focusgs_warp.data.scene_gen import generate_scene, read_ego_path
from focusgs_warp.data.usd_mesh import load_usd_mesh

t0 = time.perf_counter()
scene_path = generate_scene(1, OUT / "street_0001.usda")
mesh = load_usd_mesh(scene_path)
ego = read_ego_path(scene_path)
print(f"scene {Path(scene_path).name}: {mesh.triangles.shape[0]} triangles, "
      f"ego path {ego.length:.1f} m at {ego.speed:.1f} m/s")

from focusgs_warp.demo import ASSET
from focusgs_warp.restore import model_from_checkpoint

model, run_config, ckpt = model_from_checkpoint(ASSET, device=DEVICE)  # the shipped demo checkpoint
RESOLUTION = tuple(run_config.data.resolution)  # the resolution it was trained at (112x200)
build_dataset([scene_path], OUT / "data", split="test", resolution=RESOLUTION, samples_per_scene=1, spp=1,
              device=DEVICE, progress=False)
dataset = BenchmarkDataset(OUT / "data", "test")
sample = dataset[0].to(DEVICE)
print(f"sample {sample.key}: inputs {tuple(sample.inputs.images.shape)}, targets {tuple(sample.targets.images.shape)}, "
      f"{sum(sample.novel)} novel target views  ({time.perf_counter() - t0:.1f} s)")
print("inputs:", ", ".join(sample.inputs.names))
show_png(OUT / "inputs.png", np.concatenate([np.concatenate([to_uint8(im) for im in sample.inputs.images[r:r + 3]], 1)
                                            for r in (0, 3)], 0))
"""),
    ("md", r"""
## 2. Reconstruct with FocusGS

The model was rebuilt from the run config stored in the checkpoint and its weights loaded. It is the `gpu`
scale: ResNet-18 + FPN 64, a (64, 128, 192) cross-view U-Net with pixelSplat's RGB skip conv, 15,000 completion
queries in 4 blocks and a predicted sky, 19.3 M parameters. It was trained for 7 minutes on one H200 (1,429 steps)
on 32 other procedural streets (docs/demo_checkpoint.md).

Expect recognisable novel views: facades with windows, lane lines, cars, trees, a blue sky. Edges are soft, and a
car right beside a side camera smears. This is not the paper's quality; the point of this notebook is the pipeline.
"""),
    ("code", r"""
print(f"checkpoint {Path(ASSET).name}: row {run_config.row}, step {ckpt['step']}, trained at {RESOLUTION}")
t0 = time.perf_counter()
with torch.no_grad():
    recon = model(sample)
print(f"reconstructed in {time.perf_counter() - t0:.1f} s")
print("Gaussians:", recon.counts())
print(f"ambiguity mask: {recon.mask.float().mean().item():.1%} of input pixels, {recon.n_segments} lifted segments, "
      f"fallback used: {recon.used_fallback}")
"""),
    ("md", r"""
## 3. Render the target views and score them

`render(gaussians, views)` rasterizes all 18 target views in one call (G_final = G_base ∪ G_comp). PSNR and SSIM are
per view; PCC correlates the rendered depth with the relative-depth reference of all target views (Omni-Scene's
protocol). Novel views (frames 1 and 2) and input views (frame 0) are reported separately.
"""),
    ("code", r"""
from focusgs_warp.report import print_table
from focusgs_warp.eval.metrics import pcc, psnr, ssim
from focusgs_warp.model.decoder import render

t0 = time.perf_counter()
with torch.no_grad():
    out = recon.render(sample.targets)
print(f"rendered {out.rgb.shape[0]} views of {recon.counts()['total']} Gaussians in {time.perf_counter() - t0:.1f} s")

gt = sample.targets.images
novel = torch.tensor(sample.novel, device=gt.device)
view_psnr, view_ssim = psnr(out.rgb, gt), ssim(out.rgb, gt)
rows = [{"views": name, "count": int(sel.sum()), "PSNR dB": float(view_psnr[sel].mean()),
         "SSIM": float(view_ssim[sel].mean())} for name, sel in (("novel", novel), ("input", ~novel))]
_ = print_table(rows, ["views", "count", "PSNR dB", "SSIM"])
print(f"depth PCC (all target views): {float(pcc(out.depth, sample.target_rel_depth)):.3f}")
"""),
    ("code", r"""
# top: ground truth, middle: render, bottom: rendered depth (turbo colour map, near = red) for three novel views
picks = [i for i, n in enumerate(sample.novel) if n][:6:2]
depth = out.depth[picks].detach().cpu().numpy()
depth8 = (255 * (1 - np.clip(depth / max(float(np.percentile(depth, 99)), 1e-6), 0, 1))).astype(np.uint8)
rows_img = [np.concatenate([to_uint8(gt[i]) for i in picks], 1),
            np.concatenate([to_uint8(out.rgb[i]) for i in picks], 1),
            np.concatenate([cv2.applyColorMap(d, cv2.COLORMAP_TURBO) for d in depth8], 1)]
print("views:", [sample.targets.names[i] for i in picks])
show_png(OUT / "novel_views.png", np.concatenate(rows_img, 0))
"""),
    ("md", r"""
## 4. Export to OpenUSD and PLY

`export_gaussians(recon.parts(), ...)` writes `/World/Reconstruction/Base` and `/World/Reconstruction/Completion`
(toggle the targeted completion by visibility), a `UsdGeom.Points` preview and the six input cameras.
`validate_stage` runs UsdValidation's validators plus our ParticleField checks and returns a list of problems (empty
= sound). `export_ply` writes G_final in the INRIA 3DGS layout that common splat viewers read. Both files are read back
to check the round trip.
"""),
    ("code", r"""
from focusgs_warp.io import Cameras, export_gaussians, export_ply, import_gaussians, import_ply, validate_stage

usd_path = export_gaussians(recon.parts(), OUT / "reconstruction.usdc", cameras=Cameras.from_views(sample.inputs),
                            preview_points=True)
problems = validate_stage(usd_path)
print(f"{usd_path}: {os.path.getsize(usd_path) / 1e6:.1f} MB, validation problems: {problems or 'none'}")
assert not problems, problems

ply_path = export_ply(recon.gaussians, OUT / "reconstruction.ply")
print(f"{ply_path}: {os.path.getsize(ply_path) / 1e6:.1f} MB")

parts = import_gaussians(usd_path)
back = import_ply(ply_path)
print("USD prims:", {path: g.count for path, g in parts.items()})
assert {p.rsplit("/", 1)[-1]: g.count for p, g in parts.items()} == {k: g.count for k, g in recon.parts().items()}
assert back.count == recon.gaussians.count
err = (back.means - recon.gaussians.means.detach().cpu()).abs().max().item()
print(f"PLY round trip: {back.count} Gaussians, max |Δ mean| = {err:.2e} m")
"""),
    ("md", r"""
Open `reconstruction.usdc` in any OpenUSD 26.3+ viewer (e.g. `usdview`) to see the splats with the cameras, or load
`reconstruction.ply` in a 3DGS viewer. Next: `02_ambiguity.ipynb` looks inside the ambiguity localization, and
`03_budget.ipynb` at the Gaussian budget `N_q`.
"""),
]
