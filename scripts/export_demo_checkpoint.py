"""Strip a `focusgs train` checkpoint to model weights + run config for shipping (focusgs_warp/assets/demo.pt).

Usage: python scripts/export_demo_checkpoint.py runs/tiny/focusgs/checkpoints/step_XXXXXXXX.pt
The optimizer, scheduler and RNG states are dropped (they are only needed to resume training).
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from focusgs_warp.train.checkpoint import export_weights  # noqa: E402

src = sys.argv[1]
dst = sys.argv[2] if len(sys.argv) > 2 else os.path.join(os.path.dirname(__file__), "..", "focusgs_warp", "assets",
                                                        "demo.pt")
slim = export_weights(src, dst)
print(f"wrote {dst} ({os.path.getsize(dst) / 2**20:.1f} MiB, step {slim['step']})")
