"""The paper's numbers that more than one place uses, each named once (FocusGS on nuScenes at Omni-Scene's size).

Config defaults, the preset rules (:mod:`focusgs_warp.presets`) and the benchmarks' defaults refer to these
names. A paper number that one config field alone uses stays that field's default, where its docstring says
"(paper: ...)". The YAML files cannot name a constant; the one place a paper number is written there is the
``paper`` scale's ``data.resolution`` (``configs/scale/paper.yaml``), the size that scale trains at.
"""

from __future__ import annotations

RESOLUTION = (224, 400)
"""(H, W) of the input images [pixels]: nuScenes at Omni-Scene's size."""

NUM_VIEWS = 6
"""Input cameras per sample (nuScenes' surround rig)."""

N_QUERIES = 60_000
"""N_q, the completion query budget at :data:`RESOLUTION`; other resolutions keep the queries per input pixel
(:func:`focusgs_warp.presets.scaled_queries`)."""

__all__ = ["N_QUERIES", "NUM_VIEWS", "RESOLUTION"]
