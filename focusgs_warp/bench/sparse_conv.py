"""``focusgs bench sparse-conv``: Warp submanifold sparse conv (map build, forward, backward) vs dense conv3d.

Queries lie on thin spherical shells (radius 0.5-3 m, 5 cm thick) scattered in a 40 x 40 x 4 m box, like
lifted object segments. Timed per kernel size K: the voxel-geometry build (voxelize, sort, hash, nbr
table), the forward (pool -> conv -> gather, geometry prebuilt) and the backward (features, weight, bias)
at C_in = C_out = C. The dense twin (scatter to a dense grid, torch conv3d in fp32 with TF32 off, gather) runs
on a smaller shell set whose occupied box fits ``--dense-cells``, with the Warp op timed on that same set. spconv is timed
only if it is importable (never installed here). On CPU the default sizes are scaled down (Warp runs CPU
kernels on one thread), and the output says so.
"""

from __future__ import annotations

import argparse
import math

import torch

from focusgs_warp import paper
from focusgs_warp.bench.timing import time_median_ms
from focusgs_warp.ops.sparse_conv import build_voxel_geometry, sparse_conv3d, voxel_pool
from focusgs_warp.reference.sparse_conv import sparse_conv3d_dense
from focusgs_warp.report import device_name, environment, print_table, write_json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default="cuda", choices=["cpu", "cuda"], help="torch/Warp device")
    parser.add_argument("--queries", type=int, default=None, help=f"queries (default {paper.N_QUERIES} CUDA, 6000 CPU)")
    parser.add_argument("--channels", type=int, default=None, help="C_in = C_out (default 128 CUDA, 32 CPU)")
    parser.add_argument("--kernel-sizes", type=int, nargs="+", default=[3, 5])
    parser.add_argument("--algos", nargs="+", default=["auto"], choices=["auto", "simt", "tile"],
                        help="conv algorithms to time on the big case (the dense-fit case uses the first)")
    parser.add_argument("--voxel-size", type=float, default=0.2, help="metres")
    parser.add_argument("--dense-queries", type=int, default=None, help="queries of the dense-twin case")
    parser.add_argument("--dense-cells", type=int, default=None, help="max dense grid cells for the twin")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="bench_results/sparse_conv.json")


def shell_points(n: int, *, extent: float, shells: int, seed: int, device, dtype=None):
    """[n, 3] points on ``shells`` thin spheres with centres in an ``extent`` x ``extent`` x 4 m box."""
    g = torch.Generator().manual_seed(seed)
    centres = torch.rand(shells, 3, generator=g) * torch.tensor([extent, extent, 4.0])
    radii = 0.5 + 2.5 * torch.rand(shells, generator=g)
    which = torch.randint(0, shells, (n,), generator=g)
    dirs = torch.randn(n, 3, generator=g)
    dirs = dirs / dirs.norm(dim=1, keepdim=True).clamp_min(1e-9)
    r = radii[which] + 0.05 * (torch.rand(n, generator=g) - 0.5)
    return (centres[which] + dirs * r[:, None]).to(device=device, dtype=dtype or torch.float32)


def _time_case(pos, k: int, c: int, args, *, dense: bool, algo: str) -> dict:
    dev = pos.device
    feats = torch.randn(pos.shape[0], c, device=dev, requires_grad=True)
    w = (torch.randn(k ** 3, c, c, device=dev) / math.sqrt(c * k ** 3)).requires_grad_()
    b = torch.zeros(c, device=dev, requires_grad=True)
    tk = {"device": dev, "warmup": args.warmup, "repeats": args.repeats}
    build = time_median_ms(lambda: build_voxel_geometry(pos, voxel_size=args.voxel_size, kernel_sizes=(k,)), **tk)
    geom = build_voxel_geometry(pos, voxel_size=args.voxel_size, kernel_sizes=(k,))
    nbr = geom.nbr(k)
    row = {"algo": algo, "Q": pos.shape[0], "M": geom.num_voxels, "C": c, "K": k,
           "avg_nbrs": float((nbr >= 0).sum()) / max(geom.num_voxels, 1), "build_ms": build["median_ms"]}
    with torch.no_grad():
        row["fwd_ms"] = time_median_ms(lambda: sparse_conv3d(geom, feats, w, b, algo=algo), **tk)["median_ms"]
    out = sparse_conv3d(geom, feats, w, b, algo=algo)
    cot = torch.randn_like(out)
    row["bwd_ms"] = time_median_ms(lambda: torch.autograd.grad(out, (feats, w, b), cot, retain_graph=True),
                                   **tk)["median_ms"]
    if dense:
        ext = (geom.coords.max(0).values - geom.coords.min(0).values + 1).tolist() if geom.num_voxels else [0, 0, 0]
        row["dense_cells"] = ext[0] * ext[1] * ext[2]
        kw = {"voxel_size": args.voxel_size, "max_cells": args.dense_cells}
        with torch.no_grad():
            row["dense_fwd_ms"] = time_median_ms(lambda: sparse_conv3d_dense(pos, feats, w, b, **kw), **tk)["median_ms"]
        ref = sparse_conv3d_dense(pos, feats, w, b, **kw)
        row["max_abs_err"] = float((ref - out).detach().abs().max()) if out.numel() else 0.0
        row["dense_bwd_ms"] = time_median_ms(lambda: torch.autograd.grad(ref, (feats, w, b), cot, retain_graph=True),
                                             **tk)["median_ms"]
    row["spconv_fwd_ms"] = _time_spconv(geom, feats, k, c, tk)
    return row


def _time_spconv(geom, feats, k: int, c: int, tk: dict):
    """spconv SubMConv3d forward median (ms), or None when spconv is not importable."""
    try:
        import spconv.pytorch as spconv  # noqa: PLC0415
    except Exception:  # noqa: BLE001 - any import failure means "not available"
        return None

    coords = geom.coords - geom.coords.min(0).values
    shape = (coords.max(0).values + 1).tolist()
    idx = torch.cat([torch.zeros_like(coords[:, :1]), coords], 1).int()
    layer = spconv.SubMConv3d(c, c, k, bias=True).to(feats.device)
    vox = voxel_pool(geom, feats.detach())
    with torch.no_grad():
        return time_median_ms(lambda: layer(spconv.SparseConvTensor(vox, idx, shape, 1)), **tk)["median_ms"]


def main(args) -> int:
    if args.device == "cuda" and not torch.cuda.is_available():
        print("sparse-conv bench: CUDA requested but not available")
        return 1
    cpu = args.device == "cpu"
    dev = torch.device("cuda:0" if not cpu else "cpu")
    q = args.queries or (6000 if cpu else paper.N_QUERIES)
    c = args.channels or (32 if cpu else 128)
    dq = args.dense_queries or (3000 if cpu else 20000)
    args.dense_cells = args.dense_cells or (64 ** 3 if cpu else 192 ** 3)
    # Like-for-like fp32: the Warp kernels are exact fp32, so keep cuDNN/cuBLAS off TF32 for the dense twin.
    torch.backends.cudnn.allow_tf32 = False
    torch.backends.cuda.matmul.allow_tf32 = False
    note = ""
    if cpu and (q < paper.N_QUERIES or c < 128):
        note = (f"CPU: scaled down to Q={q}, C={c} (Warp CPU kernels run on one thread); the issue's size is "
                f"Q={paper.N_QUERIES}, C=128")
        print(note)
    torch.manual_seed(args.seed)
    rows = []
    big = shell_points(q, extent=40.0, shells=max(4, q // 2000), seed=args.seed, device=dev)
    side = args.dense_cells ** (1 / 3) * args.voxel_size * 0.8  # x/y span (m) keeping the grid under the cap
    small = shell_points(dq, extent=max(side - 6.0, 1.0), shells=max(2, dq // 2000), seed=args.seed + 1, device=dev)
    for k in args.kernel_sizes:
        for algo in args.algos:
            rows.append({"case": "shells", **_time_case(big, k, c, args, dense=False, algo=algo)})
        rows.append({"case": "dense-fit", **_time_case(small, k, c, args, dense=True, algo=args.algos[0])})
    cols = ["case", "algo", "Q", "M", "C", "K", "avg_nbrs", "build_ms", "fwd_ms", "bwd_ms", "dense_cells", "dense_fwd_ms",
            "dense_bwd_ms", "max_abs_err", "spconv_fwd_ms"]
    print(f"device: {device_name(dev)}")
    print_table(rows, cols)
    if all(r["spconv_fwd_ms"] is None for r in rows):
        print("spconv: not importable, not timed")
    write_json(args.out, {"bench": "sparse-conv", "device": device_name(dev), "note": note, "rows": rows,
                          "voxel_size": args.voxel_size, "environment": environment()})
    return 0
