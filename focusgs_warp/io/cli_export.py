"""``focusgs export``: convert Gaussians between INRIA PLY and OpenUSD (ParticleField3DGaussianSplat).

    focusgs export --input scene.ply --out scene.usdc [--preview-points]
    focusgs export --input scene.usdc --out scene.ply [--part Base] [--time-code 3]

A USD input may hold several fields (e.g. Base and Completion): a USD output keeps them as separate
prims, a PLY output holds their union (or the one chosen by ``--part``, a prim name or path). A USD input's
sky (the lat-long DomeLight ``focusgs demo`` writes, ``io.usd_sky``) goes on to a USD output with a fresh
texture beside it; a PLY output cannot hold it, and the command says so.
"""

from __future__ import annotations

import argparse
import os

from focusgs_warp.errors import UserError
from focusgs_warp.io.ply import export_ply, import_ply
from focusgs_warp.io.usd import export_gaussians, import_gaussians, open_stage
from focusgs_warp.io.usd_sky import read_sky
from focusgs_warp.model.gaussians import Gaussians

_USD = (".usd", ".usda", ".usdc")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--input", required=True, help="Gaussians to read: .ply (INRIA 3DGS) or .usd/.usdc/.usda")
    parser.add_argument("--out", required=True, help="file to write: .usdc/.usd (crate), .usda (text) or .ply")
    parser.add_argument("--preview-points", action="store_true",
                        help="USD output: also write UsdGeom.Points previews for tools without splat support")
    parser.add_argument("--part", default=None,
                        help="USD input: only the field with this prim name or path (default: all)")
    parser.add_argument("--time-code", type=float, default=None,
                        help="USD input: time code to read (default: the default value or first sample)")


def _read(args) -> dict:
    """Part name -> Gaussians from the input file."""
    ext = os.path.splitext(args.input)[1].lower()
    if ext == ".ply":
        if args.part is not None or args.time_code is not None:
            raise ValueError("--part and --time-code apply to USD inputs only")
        return {"Gaussians": import_ply(args.input)}
    if ext not in _USD:
        raise ValueError(f"--input: expected a .ply or {'/'.join(_USD)} file, got {args.input!r}")
    fields = import_gaussians(args.input, time_code=args.time_code)
    if args.part is not None:
        fields = {p: g for p, g in fields.items() if args.part in (p, p.rsplit("/", 1)[-1])}
        if not fields:
            raise ValueError(f"--part: no ParticleField3DGaussianSplat named {args.part!r} in {args.input!r}")
    if not fields:
        raise ValueError(f"--input: {args.input!r} holds no ParticleField3DGaussianSplat prims")
    leaves = [p.rsplit("/", 1)[-1] for p in fields]
    if len(set(leaves)) == len(leaves):
        return dict(zip(leaves, fields.values()))
    # The same prim name under different parents: name the parts after their full paths instead.
    return {p.strip("/").replace("/", "_"): g for p, g in fields.items()}


def _read_sky(args):
    """The USD input's sky (``io.usd_sky.read_sky``), or None (a PLY input, or a stage without one)."""
    if os.path.splitext(args.input)[1].lower() not in _USD:
        return None
    return read_sky(open_stage(args.input))


def main(args: argparse.Namespace) -> int:
    try:
        parts = _read(args)
        sky = _read_sky(args)
        ext = os.path.splitext(args.out)[1].lower()
        if ext == ".ply":
            if args.preview_points:
                raise ValueError("--preview-points applies to USD outputs only")
            export_ply(Gaussians.cat(list(parts.values())), args.out)
            if sky is not None:
                print(f"note: the sky of {args.input} (a DomeLight) is not written: PLY holds Gaussians only")
        elif ext in _USD:
            export_gaussians(parts, args.out, preview_points=args.preview_points, sky=sky)
        else:
            raise ValueError(f"--out: expected a .ply or {'/'.join(_USD)} path, got {args.out!r}")
    except (ValueError, TypeError) as e:  # bad arguments or file contents: a user error (exit 2, one line)
        raise e if isinstance(e, UserError) else UserError(str(e)) from e
    total = sum(g.count for g in parts.values())
    listing = ", ".join(f"{k} ({g.count})" for k, g in parts.items())
    with_sky = " and the sky" if sky is not None and ext in _USD else ""
    print(f"wrote {args.out}: {total} Gaussians [{listing}]{with_sky}")
    return 0
