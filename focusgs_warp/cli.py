"""The ``focusgs`` command line: ``focusgs <command> [<sub>] ...``.

Each command lives in its own module, imported only when that command is on the command line (for its
``add_arguments``, then its ``main``), so ``focusgs --help`` imports none of them and stays fast. A command
module defines ``add_arguments(parser)`` and ``main(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from focusgs_warp.errors import user_error_message

# group -> {subcommand: (module, one-line help)}; a group whose dict has the key "" takes no subcommand.
COMMANDS: dict[str, dict[str, tuple[str, str]]] = {
    "bench": {
        "raster": ("focusgs_warp.bench.raster", "rasterizer forward/backward medians (Warp vs gsplat)"),
        "ambiguity": ("focusgs_warp.bench.ambiguity", "ambiguity mask + ray lifting + query sampling medians"),
        "sparse-conv": ("focusgs_warp.bench.sparse_conv", "sparse conv map build/forward/backward medians (Warp vs dense conv3d)"),
        "model": ("focusgs_warp.bench.model", "latency and memory of each comparison row, batch 1"),
        "data": ("focusgs_warp.bench.data", "bins/s of the online data kind (ray cast, pseudo depth, total)"),
    },
    "demo": {"": ("focusgs_warp.demo", "scene -> reconstruct with the shipped checkpoint -> novel views, metrics, USD/PLY")},
    "train": {"": ("focusgs_warp.train.cli_train", "train a model from a run config (CPU, CUDA, torchrun)")},
    "eval": {"": ("focusgs_warp.eval.cli_eval", "PSNR/SSIM/LPIPS/PCC, Gaussian counts and latency of a checkpoint")},
    "render": {"": ("focusgs_warp.eval.cli_render", "render a sample's novel views as PNGs and a GIF")},
    "export": {"": ("focusgs_warp.io.cli_export", "convert Gaussians between INRIA PLY and OpenUSD")},
    "view": {"": ("focusgs_warp.viewer.cli_view", "a reconstruction in the browser (viser): G_base / G_comp apart, our rasterizer")},
    "scenes": {
        "generate": ("focusgs_warp.data.cli_scenes", "write a procedural driving scene (USD)"),
    },
    "data": {
        "build": ("focusgs_warp.data.cli_data", "render the synthetic benchmark from USD scenes"),
    },
}


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser of ``focusgs``; only the command named in ``argv`` (default ``sys.argv[1:]``) gets its options."""
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="focusgs", description="FocusGS with NVIDIA Warp kernels")
    groups = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group, subs in COMMANDS.items():
        if "" in subs:
            _add_command(groups, group, *subs[""], selected=argv[:1] == [group])
            continue
        gp = groups.add_parser(group, help=f"{group} commands")
        choices = gp.add_subparsers(dest="subcommand", required=True, metavar="NAME")
        for name, (module, help_text) in subs.items():
            _add_command(choices, name, module, help_text, selected=argv[:2] == [group, name])
    return parser


def _add_command(subparsers, name: str, module: str, help_text: str, *, selected: bool) -> None:
    sub = subparsers.add_parser(name, help=help_text)
    sub.set_defaults(_module=module)
    if selected:  # the only command module imported
        importlib.import_module(module).add_arguments(sub)


def main(argv: list[str] | None = None) -> int:
    """Run one command. A user error (:mod:`focusgs_warp.errors`) prints one line and returns 2; a bug
    keeps its traceback."""
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(argv).parse_args(argv)
    name = " ".join(p for p in (args.command, getattr(args, "subcommand", None)) if p)
    try:
        return int(importlib.import_module(args._module).main(args) or 0)
    except Exception as exc:
        message = user_error_message(exc)
        if message is None:
            raise
        print(f"focusgs {name}: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
