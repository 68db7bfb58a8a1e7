"""Cells of notebooks/02_ambiguity.ipynb (depth -> gradient -> mask -> segments -> queries; mask vs error)."""

CELLS = [
    ("md", r"""
# 02 · Geometric ambiguity localization, step by step

FocusGS spends its completion budget where sparse views are most ambiguous: at **depth discontinuities**. For each
input view, with the depth `Z` clipped to [0, 100] m:

- `D_x = Z(x+1, y) − Z(x−1, y)`, `D_y = Z(x, y+1) − Z(x, y−1)`, `E = sqrt(D_x² + D_y²)`
  (metres per pixel step);
- boundary `O_b = E ≥ τ_g` (paper: τ_g = 3), dilated by a k×k square (paper: k = 3) into the manifold `O_d`;
- every pixel of `O_d` is lifted to a world **ray segment** around its depth `d`, half-length `Δ = κ_rel·d + κ_abs`;
- `N_q` query points are drawn uniformly over the union of the segments (an empty mask falls back to all pixels).

Then we ask whether the mask points at the pixels a reconstruction gets wrong: masks (ours, random, RGB edges) are
scored against an **oracle** mask of the highest-error pixels of a base render. All on CPU at 112×200; outputs go to a
temporary folder (or `$FOCUSGS_NOTEBOOK_OUT/02_ambiguity`).
"""),
    ("code", r"""
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np
import torch

DEVICE = torch.device(os.environ.get("FOCUSGS_NOTEBOOK_DEVICE", "cpu"))
_root = os.environ.get("FOCUSGS_NOTEBOOK_OUT")
OUT = Path(_root) / "02_ambiguity" if _root else Path(tempfile.mkdtemp(prefix="focusgs_02_"))
OUT.mkdir(parents=True, exist_ok=True)
torch.manual_seed(0)


def to_uint8(rgb):
    # float RGB [H, W, 3] in [0, 1] -> uint8 BGR for cv2
    rgb = rgb.detach().cpu().numpy() if torch.is_tensor(rgb) else np.asarray(rgb)
    return cv2.cvtColor((np.clip(rgb, 0, 1) * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR)


def mask_bgr(mask):
    # bool [H, W] -> white-on-black BGR
    return np.repeat((mask.detach().cpu().numpy()[..., None] * 255).astype(np.uint8), 3, axis=2)


def show_png(path, image_bgr):
    cv2.imwrite(str(path), image_bgr)
    try:
        from IPython.display import Image, display
        display(Image(filename=str(path)))
    except ImportError:
        print("wrote", path)


from focusgs_warp.report import print_table
from focusgs_warp.data.build import build_dataset
from focusgs_warp.data.dataset import BenchmarkDataset
from focusgs_warp.data.scene_gen import generate_scene

scene_path = generate_scene(2, OUT / "street_0002.usda")
build_dataset([scene_path], OUT / "data", split="test", resolution="112x200", samples_per_scene=1, spp=1,
              device=DEVICE, progress=False)
sample = BenchmarkDataset(OUT / "data", "test")[0].to(DEVICE)
inputs = sample.inputs
print(f"sample {sample.key}: {inputs.count} input views of {inputs.height}x{inputs.width}")
"""),
    ("md", r"""
## 1. Depth: ground truth, pseudo depth, and the model's depth

The benchmark stores GT camera-z depth (0 = sky), a Metric3D-like **pseudo depth** per input view, and the model
predicts its own per-pixel depth (initialised from the pseudo depth). FocusGS computes the manifold on the
**predicted** depth, because that is all it has at test time. With the presets' depth initialisation
(`pixel.use_depth_init=True`, `depth_residual=False`, as in Omni-Scene) the predicted depth *is* the pseudo depth, so
the two rows agree; a model with `depth_residual=True` would correct it by up to ±22 %. The model here is untrained.
"""),
    ("code", r"""
from focusgs_warp.model.focusgs import FocusGS
from focusgs_warp.presets import preset

config = preset("focusgs", scale="cpu", n_queries=4000)
model = FocusGS(config).to(DEVICE).eval()
with torch.no_grad():
    recon = model(sample)

depths = {"GT": inputs.depths, "pseudo": sample.pseudo_depth, "predicted": recon.depth.detach().float()}
rows = []
for name, d in depths.items():
    valid = d > 0
    rows.append({"depth": name, "valid px": f"{valid.float().mean().item():.1%}",
                 "median m": float(d[valid].median()), "max m": float(d.max()),
                 "|d - GT| median m": float((d - depths["GT"]).abs()[valid & (depths["GT"] > 0)].median())})
_ = print_table(rows, ["depth", "valid px", "median m", "max m", "|d - GT| median m"])
"""),
    ("md", r"""
## 2. Gradient magnitude, boundary and dilated mask

`ambiguity_mask(depth, tau_g=..., kernel_size=...)` returns the three stages: `grad_mag` (E), `boundary` (O_b) and
`mask` (O_d). The table sweeps τ_g and the kernel size k ∈ {1, 3, 7} on the predicted depth (k = 1 is the raw
boundary). The picture shows the front camera: image, log E, O_b, and O_d for k = 1, 3, 7.
"""),
    ("code", r"""
from focusgs_warp.ops.ambiguity import ambiguity_mask

amb = config.ambiguity
print(f"paper setting: tau_g = {amb.tau_g} m, k = {amb.kernel_size}, depth clipped to {amb.depth_range} m")
rows = []
for name, d in depths.items():
    r = ambiguity_mask(d, tau_g=amb.tau_g, kernel_size=amb.kernel_size, depth_range=amb.depth_range)
    rows.append({"depth": name, "boundary": f"{r.boundary.float().mean().item():.1%}",
                 "mask k=3": f"{r.mask.float().mean().item():.1%}", "max E m": float(r.grad_mag.max())})
print_table(rows, ["depth", "boundary", "mask k=3", "max E m"])

sweep = []
for tau in (1.0, 3.0, 10.0):
    row = {"tau_g m": tau}
    for k in (1, 3, 7):
        m = ambiguity_mask(depths["predicted"], tau_g=tau, kernel_size=k, depth_range=amb.depth_range).mask
        row[f"k={k}"] = f"{m.float().mean().item():.1%}"
    sweep.append(row)
print("\nmask fraction of the input pixels (predicted depth):")
_ = print_table(sweep, ["tau_g m", "k=1", "k=3", "k=7"])
"""),
    ("code", r"""
view = 0  # CAM_FRONT
res = {k: ambiguity_mask(depths["predicted"], tau_g=amb.tau_g, kernel_size=k, depth_range=amb.depth_range)
       for k in (1, 3, 7)}
log_e = np.log1p(res[3].grad_mag[view].cpu().numpy())
e8 = (255 * log_e / max(float(log_e.max()), 1e-6)).astype(np.uint8)
top = np.concatenate([to_uint8(inputs.images[view]), cv2.applyColorMap(e8, cv2.COLORMAP_TURBO),
                      mask_bgr(res[3].boundary[view])], 1)
bottom = np.concatenate([mask_bgr(res[k].mask[view]) for k in (1, 3, 7)], 1)
print(f"{inputs.names[view]}: top = image, log(1 + E), boundary O_b; bottom = O_d for k = 1, 3, 7")
show_png(OUT / "mask_stages.png", np.concatenate([top, bottom], 0))
"""),
    ("md", r"""
## 3. Lifting to ray segments and sampling the queries

`lift_segments` turns each masked pixel into a segment of its camera ray, `sample_queries` draws exactly `N_q` points
uniformly over their union (longer segments get more points); masked pixels without depth are skipped. Each query
lies on its pixel's ray between the segment's near and far camera-z depths; we check that by re-projecting the
queries into their source views. With an empty mask (τ_g huge), the `fallback` (segments of every valid pixel) is
sampled and `used_fallback` says so.
"""),
    ("code", r"""
from focusgs_warp.ops.lifting import lift_segments
from focusgs_warp.ops.sampling import sample_queries

depth = depths["predicted"]
mask = res[amb.kernel_size].mask
kw = dict(kappa_rel=amb.kappa_rel, kappa_abs=amb.kappa_abs)
segments = lift_segments(depth, mask, inputs.Ks, inputs.viewmats, **kw)
everywhere = lambda: lift_segments(depth, torch.ones_like(mask), inputs.Ks, inputs.viewmats, **kw)
n_q = config.completion.n_queries
queries = sample_queries(segments, n_q, generator=torch.Generator().manual_seed(0), fallback=everywhere)
lengths = segments.lengths()
print(f"{int(mask.sum())} mask pixels -> {segments.count} segments, length median {lengths.median():.2f} m "
      f"(max {lengths.max():.2f} m); {queries.positions.shape[0]} queries, fallback used: {queries.used_fallback}")
per_view = torch.bincount(queries.view_index.cpu(), minlength=inputs.count).tolist()
print("queries per view:", dict(zip(inputs.names, per_view)))

# re-project: camera-z of each query in its source view must lie in [t_near, t_far] of its segment
seg = queries.segment_index
w2c = inputs.viewmats[queries.view_index]
z = (w2c[:, 2, :3] * queries.positions).sum(-1) + w2c[:, 2, 3]
inside = (z >= segments.t_near[seg] - 1e-3) & (z <= segments.t_far[seg] + 1e-3)
print(f"queries inside their segment's depth range: {inside.float().mean().item():.1%}")
assert bool(inside.all())

empty = ambiguity_mask(depth, tau_g=1e6, kernel_size=3).mask
fallback = sample_queries(lift_segments(depth, empty, inputs.Ks, inputs.viewmats, **kw), n_q, fallback=everywhere)
print(f"empty mask ({int(empty.sum())} px): fallback used = {fallback.used_fallback}, "
      f"{fallback.segments.count} fallback segments")
"""),
    ("md", r"""
## 4. Does the mask point at the errors?

The oracle mask is the top 10 % highest-error pixels (`oracle_error_mask`) of G_base rendered at the input views,
against the input images. With an untrained model the base colours are random, so the error would measure colour, not
geometry. To isolate geometric error we **paint each pixel-aligned base Gaussian with its own input pixel's colour**
(G_base is ordered view, row, column), so what remains wrong comes from placement, size and overlap of the
Gaussians. This is a diagnostic of this notebook, not the paper's protocol (which uses trained models).

Masks scored with `mask_scores` (recall = share of the oracle pixels covered; precision = share of the mask that is
oracle; IoU): ours (predicted and GT depth), a random mask with the same pixel count per view, and dilated Canny RGB
edges. The random mask is the chance level.
"""),
    ("code", r"""
from focusgs_warp.eval.masks import mask_scores
from focusgs_warp.model.query_sources import oracle_error_mask, random_mask, rgb_edge_mask
from focusgs_warp.model.gaussians import Gaussians
from focusgs_warp.model.decoder import render

b = recon.base.detach()
painted = Gaussians(means=b.means, quats=b.quats, scales=b.scales, opacities=b.opacities,
                    colors=inputs.images.reshape(-1, 3))
with torch.no_grad():
    base_render = render(painted, inputs)
oracle = oracle_error_mask(base_render.rgb, inputs.images, top_fraction=amb.oracle_top_fraction)

ours_pred = res[amb.kernel_size].mask
ours_gt = ambiguity_mask(depths["GT"], tau_g=amb.tau_g, kernel_size=amb.kernel_size, depth_range=amb.depth_range).mask
candidates = {
    "ours (predicted depth)": ours_pred,
    "ours (GT depth)": ours_gt,
    "random (same density)": random_mask(ours_pred, generator=torch.Generator().manual_seed(0)),
    "RGB edges (Canny, k=3)": rgb_edge_mask(inputs.images, kernel_size=amb.kernel_size),
}
for k in (1, 7):
    candidates[f"ours (predicted), k={k}"] = res[k].mask
rows = []
for name, m in candidates.items():
    s = mask_scores(m, oracle)
    rows.append({"mask": name, "pixels": f"{m.float().mean().item():.1%}", "recall": s.overall_recall,
                 "precision": s.overall_precision, "IoU": s.overall_iou})
print(f"oracle: top {amb.oracle_top_fraction:.0%} error pixels of the painted G_base render per input view")
_ = print_table(rows, ["mask", "pixels", "recall", "precision", "IoU"])
"""),
    ("code", r"""
err = (base_render.rgb - inputs.images).abs().mean(-1)[view].cpu().numpy()
err8 = (255 * np.clip(err / max(float(err.max()), 1e-6), 0, 1)).astype(np.uint8)
print(f"{inputs.names[view]}: painted base render, |error|, oracle mask, our mask (k = 3)")
show_png(OUT / "mask_vs_error.png", np.concatenate([
    np.concatenate([to_uint8(base_render.rgb[view]), cv2.applyColorMap(err8, cv2.COLORMAP_INFERNO)], 1),
    np.concatenate([mask_bgr(oracle[view]), mask_bgr(ours_pred[view])], 1)], 0))
"""),
    ("md", r"""
Read the table against the random row: a mask that beats chance on recall *and* precision at the same pixel budget
locates the error better than luck. Numbers here come from one synthetic sample and an untrained base, so they show
how the tools are used rather than the paper's result.
"""),
]
