"""``focusgs view PATH`` or ``focusgs view --checkpoint CKPT --data DIR --index I``: a local web viewer.

Serves the page on ``--host`` (default 127.0.0.1) and ``--port``, prints the URL and runs until Ctrl-C.
Bad input (a file without Gaussian prims, a PLY of another layout, a taken port) ends with one line on
stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from focusgs_warp.config import ConfigError
from focusgs_warp.restore import default_device
from focusgs_warp.viewer.load import load_path, scene_from_checkpoint


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", nargs="?", default=None,
                        help="a reconstruction: .usdc/.usda/.usd (focusgs demo / export) or an INRIA .ply")
    parser.add_argument("--checkpoint", default=None, help="reconstruct a sample with this checkpoint instead")
    parser.add_argument("--data", default=None, help="with --checkpoint: dataset root (default: the run config's)")
    parser.add_argument("--split", default=None, help="with --checkpoint: split (default: data.eval_split)")
    parser.add_argument("--index", type=int, default=0, help="with --checkpoint: sample index in the split")
    parser.add_argument("--device", default=None, help="cpu or cuda for reconstruction and the rasterizer panel "
                        "(default: cuda if available)")
    parser.add_argument("--host", default="127.0.0.1", help="interface to serve on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8080, help="TCP port (default 8080; 0 picks a free one)")
    parser.add_argument("--render-size", type=int, default=320,
                        help="long side of the rasterizer panel's render in px (default 320)")


def _fail(message: str) -> int:
    print(f"focusgs view: error: {message}", file=sys.stderr)
    return 2


def load_scene(args):
    """The ViewerScene the arguments name (raises ValueError / FileNotFoundError on bad input)."""
    if (args.path is None) == (args.checkpoint is None):
        raise ValueError("give either PATH (a .usdc/.usda/.ply reconstruction) or --checkpoint CKPT, "
                         "not both or neither")
    if args.path is not None:
        return load_path(args.path)
    return scene_from_checkpoint(args.checkpoint, data=args.data, split=args.split, index=args.index,
                                 device=args.device_obj)


def main(args) -> int:
    if not 0 <= args.port <= 65535:
        return _fail(f"--port: expected 0..65535, got {args.port}")
    if args.render_size < 16:
        return _fail(f"--render-size: expected at least 16 px, got {args.render_size}")
    try:
        args.device_obj = torch.device(args.device) if args.device else default_device()
        scene = load_scene(args)
    except (ValueError, FileNotFoundError, ConfigError) as e:
        return _fail(str(e))
    try:
        from focusgs_warp.viewer.server import PortInUseError, ViewerServer
    except ImportError as e:
        return _fail(f"the viewer needs viser: pip install 'focusgs-warp[viewer]' ({e})")
    try:
        server = ViewerServer(scene, host=args.host, port=args.port, device=args.device_obj,
                              render_size=args.render_size)
    except PortInUseError as e:
        return _fail(str(e))
    print(f"focusgs view: serving {scene.title} at {server.url} (Ctrl-C to stop)", flush=True)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        print("focusgs view: stopping", flush=True)
    finally:
        server.stop()
    return 0
