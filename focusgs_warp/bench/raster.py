"""``focusgs bench raster``: forward and backward medians of the Warp rasterizer (and gsplat on CUDA).

Cases (random Gaussians in a 60 x 60 x 6 m box around a surround rig, as the GPU reference timings):
  a. 597,600 Gaussians x 18 views at 400x224 (FocusGS at nuScenes resolution: 537,600 + 60k)
  b. 2,307,072 Gaussians x 18 views at 400x224 (Omni-Scene's count)
  c. 1,000,000 Gaussians x 1 view at 1920x1080
On CPU the Gaussian counts are divided by ``--cpu-scale`` (default 100) and the table says so.
Forward = the full ``rasterize`` call (projection, binning, compositing), RGB + expected depth;
backward = ``(rgb.sum() + expected_depth.sum()).backward()`` after an untimed forward. The forward's stages
(project; bin = all of the binning: count, scan, emit, sort, tile ranges; composite) are timed in separate
runs with device synchronisation around each stage, so their sum need not equal fwd_ms (unsynchronised).
``--tile-test ellipse,box`` times each case once per tile test (``rasterize(tile_test=...)``) on the same
scene, one row each; gsplat is timed once per case, after ours, and repeated in each of its rows.
On CPU, ``--cpu-threads 1,2`` times each case once per thread count (``torch.set_num_threads``, which also sets
how many threads the compositing kernels are launched from), side by side in one run.
"""

from __future__ import annotations

import argparse
import itertools
import math
import statistics
import time

import torch

from focusgs_warp import cli_types, paper
from focusgs_warp.bench.timing import StageTimer, synchronize, time_median_ms
from focusgs_warp.geometry import look_at_viewmat
from focusgs_warp.ops import TileTest, rasterize
from focusgs_warp.report import device_name, environment, print_table, write_json
from focusgs_warp.runtime import torch_threads

_H, _W = paper.RESOLUTION
CASES = {
    "a": dict(n=paper.NUM_VIEWS * _H * _W + paper.N_QUERIES, views=18, width=_W, height=_H),  # 597,600
    "b": dict(n=2_307_072, views=18, width=_W, height=_H),
    "c": dict(n=1_000_000, views=1, width=1920, height=1080),
}
STAGES = ("project", "bin", "composite")  # the stage names rasterize(stage=...) reports, in order


def tile_tests(text: str) -> list[str]:
    """``--tile-test``: a comma-separated list of :class:`TileTest` values, e.g. 'ellipse,box'."""
    return list(dict.fromkeys(cli_types.names_in(text, [t.value for t in TileTest], "tile test")))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default=None, help="cpu or cuda[:i] (default: cuda if available)")
    parser.add_argument("--cases", default="abc", type=cli_types.letters("abc"), help="which cases to run, e.g. 'ab'")
    parser.add_argument("--cpu-scale", type=int, default=100, help="divide Gaussian counts by this on CPU")
    parser.add_argument("--repeats", type=int, default=None, help="timed runs per case (default 20 GPU, 3 CPU)")
    parser.add_argument("--tile-test", default=["ellipse"], type=tile_tests,
                        help="comma-separated tile tests to time side by side, e.g. 'ellipse,box' (default: ellipse)")
    parser.add_argument("--cpu-threads", default=None, type=cli_types.counts(1),
                        help="CPU only: comma-separated thread counts to time side by side, e.g. '1,2' (default: "
                             "torch's current count)")
    parser.add_argument("--no-gsplat", action="store_true", help="skip the gsplat comparison")
    parser.add_argument("--out", default="bench_results/raster.json", help="JSON output path")


def surround_viewmats(views: int, *, dtype, device):
    """World-to-camera matrices of a 6-camera surround rig at 3 positions along +y (z up)."""
    yaws = [0.0, -55.0, 55.0, 180.0, 110.0, -110.0]
    mats = []
    for i in range(views):
        frame, cam = divmod(i, 6)
        y0 = (frame - 1) * 1.6 if views > 6 else 0.0
        yaw = math.radians(yaws[cam])
        eye = (0.0, y0, 1.5)
        target = (math.sin(-yaw) * 10.0, y0 + math.cos(yaw) * 10.0, 1.5)
        mats.append(look_at_viewmat(eye, target, dtype=dtype))
    return torch.stack(mats).to(device)


def random_scene(n: int, views: int, width: int, height: int, *, device, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([60.0, 60.0, 6.0]) + torch.tensor([0, 0, 1.5])
    scene = dict(
        means=means,
        quats=torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1),
        scales=torch.exp(torch.randn(n, 3, generator=g) * 0.5 - 2.5),  # median ~8 cm
        opacities=torch.rand(n, generator=g) * 0.9 + 0.05,
        colors=torch.rand(n, 3, generator=g),
    )
    scene = {k: v.to(device) for k, v in scene.items()}
    f = 0.79 * width  # ~65 deg horizontal field of view, like nuScenes' side cameras
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]], device=device)
    scene["viewmats"] = surround_viewmats(views, dtype=torch.float32, device=device)
    scene["Ks"] = K.repeat(views, 1, 1)
    return scene


def _time_ours(scene, width, height, device, repeats, tile_test):
    """(forward, per-stage forward medians, backward, intersections) of ``rasterize`` with ``tile_test``."""
    options = dict(width=width, height=height, check_finite=False, tile_test=tile_test)

    def fwd(stage=None):
        return rasterize(**scene, **options, stage=stage)

    params = {k: scene[k].clone().requires_grad_(True) for k in ("means", "quats", "scales", "opacities", "colors")}

    def bwd_setup():
        out = rasterize(**{**scene, **params}, **options)
        return out.rgb.sum() + out.expected_depth.sum()

    forward = time_median_ms(fwd, device=device, repeats=repeats)
    stages = _time_stages(fwd, device, repeats)
    backward = _time_backward(bwd_setup, device, repeats)
    out = fwd()
    return forward, stages, backward, int(out.n_intersections.sum())


def _time_stages(fwd, device, repeats, warmup=2):
    """Median [ms] of each forward stage, from runs with a synchronising StageTimer around every stage."""
    timer = StageTimer(device)
    timer.run(lambda t: fwd(stage=t), warmup=warmup, repeats=repeats)
    return timer.medians()


def _time_backward(setup, device, repeats):
    """Median of backward() alone: each loss is built untimed, then its backward is timed."""
    samples = []
    for i in range(repeats + 2):
        loss = setup()
        synchronize(device)
        start = time.perf_counter()
        loss.backward()
        synchronize(device)
        if i >= 2:
            samples.append((time.perf_counter() - start) * 1e3)
    return {"median_ms": statistics.median(samples), "min_ms": min(samples), "max_ms": max(samples),
            "repeats": repeats}


def _time_gsplat(scene, width, height, device, repeats):
    import gsplat

    def fwd():
        return gsplat.rasterization(**scene, width=width, height=height, render_mode="RGB+ED", packed=False)

    params = {k: scene[k].clone().requires_grad_(True) for k in ("means", "quats", "scales", "opacities", "colors")}

    def bwd_setup():
        colors, _, _ = gsplat.rasterization(**{**scene, **params}, width=width, height=height,
                                            render_mode="RGB+ED", packed=False)
        return colors.sum()

    return time_median_ms(fwd, device=device, repeats=repeats), _time_backward(bwd_setup, device, repeats)


def main(args) -> int:
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    on_gpu = device.type == "cuda"
    repeats = args.repeats or (20 if on_gpu else 3)
    use_gsplat = on_gpu and not args.no_gsplat and _gsplat_available()
    if on_gpu and args.cpu_threads:
        raise SystemExit("--cpu-threads: only for --device cpu")
    thread_counts = [None] if on_gpu else (args.cpu_threads or [torch.get_num_threads()])
    rows = []
    for name in args.cases:
        case = dict(CASES[name])
        scale = 1 if on_gpu else args.cpu_scale
        n = case["n"] // scale
        scene = random_scene(n, case["views"], case["width"], case["height"], device=device)
        case_rows = []
        for tile_test, threads in itertools.product(args.tile_test, thread_counts):
            with torch_threads(threads):
                fwd, stages, bwd, n_isect = _time_ours(scene, case["width"], case["height"], device, repeats,
                                                       tile_test)
            case_rows.append(dict(case=name, tile_test=tile_test, cpu_threads=threads, gaussians=n,
                                  views=case["views"], size=f"{case['width']}x{case['height']}",
                                  scaled_down_by=scale, intersections=n_isect,
                                  **{f"{s}_ms": stages[s] for s in STAGES},
                                  fwd_ms=fwd["median_ms"], bwd_ms=bwd["median_ms"]))
        if use_gsplat:
            gf, gb = _time_gsplat(scene, case["width"], case["height"], device, repeats)
            for row in case_rows:
                row.update(gsplat_fwd_ms=gf["median_ms"], gsplat_bwd_ms=gb["median_ms"],
                           fwd_ratio=row["fwd_ms"] / gf["median_ms"], bwd_ratio=row["bwd_ms"] / gb["median_ms"])
        rows += case_rows
        del scene
        if on_gpu:
            torch.cuda.empty_cache()
    print(f"focusgs bench raster on {device_name(device)}; medians of {repeats} runs; forward stages "
          f"synchronised separately" + ("" if on_gpu else f"; CPU: Gaussian counts divided by {args.cpu_scale}"))
    cols = ["case", "tile_test", *([] if on_gpu else ["cpu_threads"]), "gaussians", "views", "size", "intersections",
            *[f"{s}_ms" for s in STAGES], "fwd_ms", "bwd_ms"]
    if use_gsplat:
        cols += ["gsplat_fwd_ms", "gsplat_bwd_ms", "fwd_ratio", "bwd_ratio"]
    print_table(rows, cols)
    write_json(args.out, {"benchmark": "raster", "device": device_name(device), "environment": environment(),
                          "tile_tests": args.tile_test, "rows": rows})
    return 0


def _gsplat_available() -> bool:
    try:
        import gsplat  # noqa: F401
    except Exception as exc:  # gsplat builds its CUDA extension on import; any failure means "absent"
        print(f"gsplat not available ({type(exc).__name__}: {exc}); timing ours only")
        return False
    return True
