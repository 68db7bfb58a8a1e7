"""Cells of notebooks/03_budget.ipynb (Gaussian budget N_q versus render time, coverage and quality)."""

CELLS = [
    ("md", r"""
# 03 · The Gaussian budget N_q: render time, coverage and quality

FocusGS adds `N_q` completion Gaussians to the `V·H·W` pixel-aligned base Gaussians (paper: `N_q` = 60,000 at
224×400, i.e. 6.7 % of the 6·224·400 base; the CPU preset keeps the same queries per pixel: 15,000 at 112×200).
This notebook rebuilds the model for a few budgets and measures, on one sample at 112×200:

- **counts** of G_base / G_comp;
- **render time** of the three front novel views one frame ahead (`time.perf_counter`, median of 2 runs, after a
  warm-up that compiles the kernels) on this machine's device; on CPU, Warp runs kernels single-threaded, so
  absolute times are slow, and on a shared machine differences of a few percent are noise;
- **coverage**: the share of the input views' ambiguity-mask pixels that G_comp alone covers (alpha > 0.5), and
  G_comp's mean alpha on the mask ("mask alpha"), i.e. how much of the manifold the budget fills;
- **quality** (PSNR / SSIM on the same three novel views).

Honest caveat: the models are **untrained** (random weights; no checkpoint is loaded). Every row is built from the
same seed, so G_base is identical in all rows and only G_comp changes, but with random completion weights the
quality columns only show how the numbers are obtained, not the paper's trend. Counts, coverage and time are
meaningful. Outputs go to a temporary folder (or `$FOCUSGS_NOTEBOOK_OUT/03_budget`).
"""),
    ("code", r"""
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from focusgs_warp.report import device_name, print_table
from focusgs_warp.data.build import build_dataset
from focusgs_warp.data.dataset import BenchmarkDataset
from focusgs_warp.data.scene_gen import generate_scene

DEVICE = torch.device(os.environ.get("FOCUSGS_NOTEBOOK_DEVICE", "cpu"))
_root = os.environ.get("FOCUSGS_NOTEBOOK_OUT")
OUT = Path(_root) / "03_budget" if _root else Path(tempfile.mkdtemp(prefix="focusgs_03_"))
OUT.mkdir(parents=True, exist_ok=True)

BUDGETS = (0, 1000, 4000, 15000)  # N_q; 0 = no completion (row "depth_init"); 15000 = the CPU preset's default
REPEATS = 2
N_BLOCKS = 2  # completion blocks (the CPU preset has 4); fewer keeps the CPU run short

scene_path = generate_scene(3, OUT / "street_0003.usda")
build_dataset([scene_path], OUT / "data", split="test", resolution="112x200", samples_per_scene=1, spp=1,
              device=DEVICE, progress=False)
sample = BenchmarkDataset(OUT / "data", "test")[0].to(DEVICE)
FRONT = ("CAM_FRONT@2", "CAM_FRONT_LEFT@2", "CAM_FRONT_RIGHT@2")  # novel views one frame ahead
novel = sample.targets.select([sample.targets.names.index(name) for name in FRONT])
print(f"sample {sample.key} on {device_name(DEVICE)}: {sample.inputs.count} inputs, {novel.count} novel views, "
      f"{novel.height}x{novel.width}")
"""),
    ("md", r"""
## Reconstruct and render at each budget

`preset("focusgs", scale="cpu", n_queries=N_q, n_blocks=N_BLOCKS)` for `N_q > 0`,
`preset("depth_init", scale="cpu")` for the base-only row. `torch.manual_seed(0)` before building each model gives
every row the same backbone and pixel-branch weights (they are created before the completion module), which the loop
checks.
"""),
    ("code", r"""
from focusgs_warp.eval.metrics import psnr, ssim
from focusgs_warp.model.focusgs import FocusGS
from focusgs_warp.presets import preset
from focusgs_warp.ops.ambiguity import ambiguity_mask
from focusgs_warp.model.decoder import render


_warm = []


def timed_render(gaussians, views):
    if not _warm:  # the first render compiles the CPU kernels: keep it out of the timings
        with torch.no_grad():
            render(gaussians, views)
        _warm.append(True)
    times = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        with torch.no_grad():
            out = render(gaussians, views)
        if DEVICE.type == "cuda":
            torch.cuda.synchronize(DEVICE)
        times.append(time.perf_counter() - start)
    return out, statistics.median(times)


def coverage(recon, views, mask):
    # G_comp alone rendered at the input views: (share of mask pixels with alpha > 0.5, mean alpha on the mask)
    if recon.completion is None:
        return 0.0, 0.0
    with torch.no_grad():
        alpha = render(recon.completion.detach(), views).alpha[mask]
    return float((alpha > 0.5).float().mean()), float(alpha.mean())

rows, base_means = [], None
for n_q in BUDGETS:
    torch.manual_seed(0)
    if n_q:
        config = preset("focusgs", scale="cpu", n_queries=n_q, n_blocks=N_BLOCKS)
    else:
        config = preset("depth_init", scale="cpu")
    model = FocusGS(config).to(DEVICE).eval()
    start = time.perf_counter()
    with torch.no_grad():
        recon = model(sample)
    t_recon = time.perf_counter() - start
    if base_means is None:
        base_means = recon.base.means
    assert torch.equal(recon.base.means, base_means), "G_base should not depend on N_q"
    out, t_render = timed_render(recon.gaussians, novel)
    mask = ambiguity_mask(recon.depth.float(), tau_g=config.ambiguity.tau_g,
                          kernel_size=config.ambiguity.kernel_size, depth_range=config.ambiguity.depth_range).mask
    counts = recon.counts()
    covered, mean_alpha = coverage(recon, sample.inputs, mask)
    rows.append({"N_q": n_q, "G_base": counts["base"], "G_comp": counts["completion"],
                 "N_q / G_base": f"{counts['completion'] / counts['base']:.1%}",
                 "reconstruct s": t_recon, "render s": t_render,
                 "render ms/view": 1000 * t_render / novel.count,
                 "coverage": covered, "mask alpha": mean_alpha,
                 "PSNR dB": float(psnr(out.rgb, novel.images).mean()),
                 "SSIM": float(ssim(out.rgb, novel.images).mean())})
    print(f"N_q = {n_q}: done ({t_recon + REPEATS * t_render:.1f} s)")
"""),
    ("code", r"""
print(f"{device_name(DEVICE)}, {novel.count} novel views at {novel.height}x{novel.width}, "
      f"render time = median of {REPEATS}; UNTRAINED models (quality columns are not the paper's trend)")
_ = print_table(rows, ["N_q", "G_base", "G_comp", "N_q / G_base", "reconstruct s", "render s", "render ms/view",
                       "coverage", "mask alpha", "PSNR dB", "SSIM"])
"""),
    ("md", r"""
How to read it: G_comp is a small fraction of the Gaussians even at the CPU preset's default budget (11 % of G_base),
so the targeted completion adds little render time (on a loaded CPU the differences between rows can be within the
run-to-run noise; `focusgs bench raster` measures the rasterizer properly); coverage says how much of the ambiguity
manifold the budget reaches. For a quality trend, load trained weights into each model before the loop
(`focusgs_warp.train.checkpoint.load_checkpoint(path, model=model)`; `n_queries` does not change the weights, but
`n_blocks` must match the checkpoint). The paper fixes N_q = 60,000 and reports no sweep, so this is an exploration.
"""),
]
