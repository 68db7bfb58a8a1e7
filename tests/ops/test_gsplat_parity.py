"""Output and gradient parity of ``ops.rasterize`` with gsplat on the GPU (skipped where gsplat or CUDA is absent).

gsplat (1.5.x, ``rasterize_mode="classic"``, ``packed=False``) is an independent implementation of the same
conventions (docs/conventions.md): EWA projection with eps2d 0.3, opacity-aware extents
``min(3.33, sqrt(2 ln(255 o)))`` sigma per axis, alpha = min(0.99, o exp(-q/2)) skipped below 1/255, stop at
T < 1e-4. The one known difference in what is drawn is the tile test: gsplat bins a Gaussian to every tile
of its extent box after rounding the extent up to whole pixels (``ceil``); we test the float box and then
drop the box's tiles that the ellipse at the cut-off does not reach (kernels/raster_binning.py), which only
removes tiles where no pixel is composited. So a Gaussian whose box ends within a pixel of a tile border
may reach one more tile row/column in gsplat; such a tile sees it only where its alpha is near 1/255, so a
pixel moves by at most ~1/255 of a colour: the tolerances below are that bound (max) and float-order noise
(mean). Gradients are compared as relative norms: gsplat accumulates them with float atomics and fast-math exp.
"""

import pytest
import torch

from focusgs_warp.ops import rasterize
from test_rasterize import ARGS, make_scene

gsplat = pytest.importorskip("gsplat")
pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="gsplat parity needs CUDA")

PIXEL_MAX = 1.0 / 255 + 1e-4  # one Gaussian at the alpha floor, in a tile only gsplat's ceil'd box reaches
PIXEL_MEAN = 2e-5
GRAD_REL = 5e-3


def _gsplat(scene, width, height, background):
    colors, alphas, _ = gsplat.rasterization(
        **scene, width=width, height=height, render_mode="RGB+D", packed=False, rasterize_mode="classic",
        backgrounds=background.expand(scene["viewmats"].shape[0], 3), near_plane=0.01, far_plane=1e10, eps2d=0.3)
    return colors[..., :3], colors[..., 3], alphas[..., 0]


def _ours(scene, width, height, background):
    out = rasterize(**scene, width=width, height=height, background=background)
    return out.rgb, out.depth, out.alpha


def _with_grads(fn, scene, width, height, background, cot):
    params = {k: scene[k].clone().requires_grad_(True) for k in ARGS}
    rgb, depth, alpha = fn({**scene, **params}, width, height, background)
    loss = (rgb * cot[0]).sum() + (depth * cot[1]).sum() + (alpha * cot[2]).sum()
    loss.backward()
    return (rgb.detach(), depth.detach(), alpha.detach()), {k: params[k].grad for k in ARGS}


@pytest.mark.parametrize("n, width, height, seed", [(3000, 160, 96, 0), (20000, 400, 224, 1)])
def test_matches_gsplat(n, width, height, seed):
    device = torch.device("cuda")
    scene, w, h = make_scene(n, views=3, width=width, height=height, device=device, seed=seed, spread=4.0)
    scene["Ks"] = scene["Ks"] * torch.tensor([[width / 40, 1, 1], [1, height / 33, 1], [1, 1, 1]], device=device)
    scene["scales"] = scene["scales"] * 0.3
    background = torch.tensor([0.2, 0.5, 0.9], device=device)
    g = torch.Generator().manual_seed(seed + 7)
    cot = [torch.randn(3, h, w, 3, generator=g), torch.randn(3, h, w, generator=g) * 0.05,
           torch.randn(3, h, w, generator=g)]
    cot = [c.to(device) for c in cot]

    (rgb, depth, alpha), grads = _with_grads(_ours, scene, w, h, background, cot)
    (g_rgb, g_depth, g_alpha), g_grads = _with_grads(_gsplat, scene, w, h, background, cot)

    assert alpha.mean() > 0.3, "the scene should cover the views"
    errors = {"rgb": (rgb - g_rgb).abs(), "alpha": (alpha - g_alpha).abs(),
              "depth/scale": (depth - g_depth).abs() / depth.abs().max()}
    report = {k: (f"{e.max().item():.2e}", f"{e.mean().item():.2e}") for k, e in errors.items()}
    rel = {k: ((grads[k] - g_grads[k]).norm() / g_grads[k].norm()).item() for k in ARGS}
    print(f"\ngsplat parity n={n} {w}x{h}: max/mean {report}; grad rel {({k: f'{v:.1e}' for k, v in rel.items()})}")
    for k, e in errors.items():
        assert e.max() < PIXEL_MAX and e.mean() < PIXEL_MEAN, f"{k}: max {e.max():.2e}, mean {e.mean():.2e}"
    for k, r in rel.items():
        assert r < GRAD_REL, f"d/d{k}: relative error {r:.2e} (all: {rel})"
