"""The run configs of the paper's table rows at each scale, as small YAML files (composed by
:mod:`focusgs_warp.presets`; how to add a row or a scale: docs/architecture.md, "Configs").

``base.yaml`` (what every row at every scale changes), ``scale/<scale>.yaml`` (what a scale changes),
``row/<row>.yaml`` (what a row changes). The names of the rows and scales are the names of these files.
"""

from __future__ import annotations

import os

CONFIG_DIR = os.path.dirname(os.path.abspath(__file__))
"""The folder of these files (installed with the package)."""


def names(kind: str, root: str = CONFIG_DIR) -> tuple[str, ...]:
    """The sorted names of the ``<root>/<kind>/*.yaml`` files ("row" or "scale")."""
    folder = os.path.join(root, kind)
    return tuple(sorted(f[:-len(".yaml")] for f in os.listdir(folder) if f.endswith(".yaml")))


ROWS = names("row")
"""The table rows: ``pixel_baseline`` (a), ``depth_init`` (b), ``random_completion`` (c), ``focusgs`` (d), the
mask variants, the completion ablations and ``omni_like`` (one file each in ``row/``)."""

SCALES = names("scale")
"""The scales: ``paper``, ``gpu``, ``cpu``, ``tiny`` (one file each in ``scale/``)."""

__all__ = ["CONFIG_DIR", "ROWS", "SCALES", "names"]
