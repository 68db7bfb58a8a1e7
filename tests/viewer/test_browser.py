"""The viewer in a real browser: headless Chromium (SwiftShader WebGL) loads the page and draws the splats.

The scene is synthetic (tests/viewer/synthetic.py): a grey plane of G_base splats and a bright red
cluster of G_comp splats, so "the splats arrived" and "G_comp is gone" can be read off the pixels of
the 3D canvas. The toggles are driven server-side (``ViewerServer.set_state``) and once by clicking the
page's own G_comp checkbox. Screenshots are saved under pytest's tmp_path and copied to
``test-artifacts/viewer/`` (git-ignored). Under ``CI=true`` a missing Chromium fails instead of skipping.
"""

import os
import shutil
import time

import numpy as np
import pytest
from synthetic import synthetic_scene

from focusgs_warp.viewer.browser import (Browser, canvas_region, crop, find_chromium, mean_abs_diff, open_viewer,
                                         settled_screenshot)
from focusgs_warp.viewer.scene import Part
from focusgs_warp.viewer.server import ViewerServer

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
ARTIFACTS = os.path.join(ROOT, "test-artifacts", "viewer")
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")

CLICK_CHECKBOX = """(() => {
  for (const label of document.querySelectorAll('label[for]')) {
    const box = document.getElementById(label.htmlFor);
    if (label.textContent.trim() === %r && box && box.type === 'checkbox') { box.click(); return true; }
  }
  return false;
})()"""


def chromium_or_skip() -> str:
    exe = find_chromium()
    if exe is None:
        if IN_CI:
            pytest.fail("CI=true but no Chromium executable: .ci/run installs Debian's chromium package")
        pytest.skip("no Chromium executable (apt-get install chromium, or set $FOCUSGS_CHROMIUM)")
    return exe


def red_fraction(img: np.ndarray) -> float:
    """Share of pixels that are the synthetic G_comp's red (the base is grey, frusta are off)."""
    r, g, b = (img[..., i].astype(np.int16) for i in range(3))
    return float(((r > 170) & (g < 100) & (b < 100)).mean())


def wait_until(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.2)


def save(tmp_path, name: str, png: bytes) -> None:
    path = tmp_path / name
    path.write_bytes(png)
    os.makedirs(ARTIFACTS, exist_ok=True)
    shutil.copyfile(path, os.path.join(ARTIFACTS, name))


def test_page_draws_the_splats_and_toggling_gcomp_changes_it(tmp_path):
    exe = chromium_or_skip()
    scene = synthetic_scene()
    server = ViewerServer(scene, port=0, render_size=128)
    everything = frozenset(scene.parts)
    try:
        server.set_state(parts=frozenset(), cameras=False, segments=False, queries=False)
        with Browser(width=1100, height=700, executable=exe) as browser:
            empty_png, empty = open_viewer(browser, server)
            region = canvas_region(browser)
            server.set_state(parts=everything)
            full_png, full = settled_screenshot(browser, differs_from=empty, region=region, min_change=2.0)
            server.set_state(parts=frozenset({Part.BASE}))
            base_png, base = settled_screenshot(browser, differs_from=full, region=region, min_change=0.3)
            # the page's own checkbox turns G_comp back on (browser -> server -> browser)
            assert browser.evaluate(CLICK_CHECKBOX % "G_comp"), "no G_comp checkbox in the page"
            wait_until(lambda: Part.COMPLETION in server.state.parts, 30, "the G_comp click to reach the server")
            again_png, again = settled_screenshot(browser, differs_from=base, region=region, min_change=0.3)
            wait_until(lambda: server.frames > 0, 120, "a rasterizer panel frame")
    finally:
        server.stop()
    for name, png in (("0_empty.png", empty_png), ("1_all_parts.png", full_png), ("2_without_gcomp.png", base_png),
                      ("3_gcomp_clicked_on.png", again_png)):
        save(tmp_path, name, png)
    c_empty, c_full, c_base, c_again = (crop(i, region) for i in (empty, full, base, again))
    assert c_empty.std() < 3.0, "the empty scene should be a blank canvas"
    assert c_full.std() > 10.0 and mean_abs_diff(c_full, c_empty) > 5.0, "the splats did not render"
    assert red_fraction(c_empty) == 0.0
    assert red_fraction(c_full) > 0.003, "G_comp (red) is not visible"
    assert red_fraction(c_base) < 0.1 * red_fraction(c_full), "G_comp still visible after toggling it off"
    assert mean_abs_diff(c_base, c_empty) > 5.0, "G_base should still be drawn"
    assert mean_abs_diff(c_again, c_full) < 0.25 * mean_abs_diff(c_base, c_full)
    assert server.last_frame_ms is not None and server.last_frame_ms > 0
    assert region[2] - region[0] > 200 and region[3] - region[1] > 200, f"3D view too small: {region}"
