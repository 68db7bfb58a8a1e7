"""``focusgs scenes generate --seed S --out scenes/NAME.usda``: write one procedural driving scene."""

from __future__ import annotations

import argparse
import os

from focusgs_warp.cli_types import count
from focusgs_warp.data.scene_gen import generate_scene, read_ego_path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=count(0), required=True, help="scene seed (int >= 0); same seed -> same file")
    parser.add_argument("--out", required=True, help="output stage (.usda, .usdc or .usd)")


def main(args: argparse.Namespace) -> int:
    path = generate_scene(args.seed, args.out)
    ego = read_ego_path(path)
    print(f"wrote {path} ({os.path.getsize(path) / 1024:.0f} KiB, ego path {ego.length:.0f} m)")
    return 0
