"""``compare.png``: GT | render | depth | where G_comp acts, one row per view, written atomically."""

import cv2
import numpy as np
import torch
from tiny_model import tiny_config, tiny_sample

from focusgs_warp.eval.compare import save_compare
from focusgs_warp.model.focusgs import FocusGS


def test_save_compare_writes_gt_and_render_side_by_side(tmp_path):
    sample = tiny_sample(height=24, width=40)
    with torch.no_grad():
        recon = FocusGS(tiny_config("focusgs")).eval()(sample)
        render = recon.render(sample.targets.select([0, 3])).rgb
    path = save_compare(recon, sample, str(tmp_path / "out" / "compare.png"), views=[0, 3])
    assert path == str(tmp_path / "out" / "compare.png") and [p.name for p in (tmp_path / "out").iterdir()] == ["compare.png"]
    image = cv2.imread(path)[..., ::-1]
    assert image.shape == (2 * 24, 4 * 40, 3)
    to8 = lambda x: (x.clamp(0, 1).numpy() * 255).round().astype(np.uint8)  # noqa: E731
    assert np.array_equal(image[24:, :40], to8(sample.targets.images[3]))  # row 2, panel 1: view 3's ground truth
    assert np.array_equal(image[:24, 40:80], to8(render[0]))  # row 1, panel 2: view 0's render
