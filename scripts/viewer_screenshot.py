"""The README's viewer picture: ``focusgs view`` on the demo's reconstruction, shot in headless Chromium.

Uses the browser test's code (focusgs_warp.viewer.browser). By default it reconstructs the demo's sample
with the shipped checkpoint, so the input images, ray segments and queries are in the scene too::

    .venv/bin/focusgs demo                                   # writes runs/demo/{data, reconstruction.usdc}
    .venv/bin/python scripts/viewer_screenshot.py            # writes docs/viewer.png

``--usd runs/demo/reconstruction.usdc`` shoots the exported file instead (no images, segments or queries).
"""

from __future__ import annotations

import argparse
import os
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))


def shrink(png: bytes, max_kb: int) -> bytes:
    """The PNG with a 256- (then 128-, 64-) colour palette until it is under ``max_kb`` KB."""
    import io

    from PIL import Image

    img = Image.open(io.BytesIO(png)).convert("RGB")
    for colors in (256, 128, 64):
        buf = io.BytesIO()
        img.quantize(colors=colors, method=Image.Quantize.MEDIANCUT).save(buf, format="PNG", optimize=True)
        if buf.tell() <= max_kb * 1024:
            break
    return buf.getvalue()


def main(argv=None) -> int:
    from focusgs_warp.demo import ASSET
    from focusgs_warp.viewer.browser import Browser, open_viewer, settled_screenshot
    from focusgs_warp.viewer.load import load_path, scene_from_checkpoint
    from focusgs_warp.viewer.scene import ColorBy
    from focusgs_warp.viewer.server import ViewerServer

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--usd", default=None, help="a reconstruction file instead of reconstructing with --checkpoint")
    p.add_argument("--checkpoint", default=ASSET)
    p.add_argument("--data", default=os.path.join(ROOT, "runs", "demo", "data"))
    p.add_argument("--split", default="test")
    p.add_argument("--color-by", default=ColorBy.PART.value, choices=[c.value for c in ColorBy])
    p.add_argument("--segments", action="store_true", help="also draw the lifted ray segments")
    p.add_argument("--size", default="1280x720", help="browser window WxH")
    p.add_argument("--max-kb", type=int, default=300, help="palette-quantise the PNG to stay under this size")
    p.add_argument("--out", default=os.path.join(ROOT, "docs", "viewer.png"))
    args = p.parse_args(argv)
    scene = (load_path(args.usd) if args.usd else
             scene_from_checkpoint(args.checkpoint, data=args.data, split=args.split, index=0))
    width, height = (int(v) for v in args.size.split("x"))
    server = ViewerServer(scene, port=0)
    try:
        with Browser(width=width, height=height) as browser:
            _, first = open_viewer(browser, server)
            server.set_state(color_by=ColorBy(args.color_by), segments=args.segments)
            png, _ = settled_screenshot(browser, differs_from=first, min_change=0.1)
    finally:
        server.stop()
    small = shrink(png, args.max_kb)
    with open(args.out, "wb") as f:
        f.write(small)
    print(f"{args.out}: {len(small) / 1024:.0f} KB (screenshot {len(png) / 1024:.0f} KB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
