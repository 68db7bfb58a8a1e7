"""scripts/gpu/unet_probe.py is the GPU session's torch-only call: it must import without Warp (on 2026-12-21 it
did not: bench.roofline imported Warp at the top, and the probe died on the H100 before timing anything)."""

import os
import subprocess
import sys

ROOT = os.path.join(os.path.dirname(__file__), "..", "..")


def test_unet_probe_starts_without_warp():
    code = ("import sys, runpy; sys.modules['warp'] = None; sys.argv = ['unet_probe.py', '--help']; "
            "runpy.run_path('scripts/gpu/unet_probe.py', run_name='__main__')")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "usage: unet_probe.py" in out.stdout
