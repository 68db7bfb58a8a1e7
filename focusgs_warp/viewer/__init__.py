"""``focusgs view``: a reconstruction in the browser (viser), G_base / G_comp / G_vol apart.

- :mod:`~focusgs_warp.viewer.scene`: pure scene assembly (layers for a toggle state, frustum poses).
- :mod:`~focusgs_warp.viewer.load`: scenes from USD / PLY files, checkpoints and Reconstructions.
- :mod:`~focusgs_warp.viewer.render`: the browser's viewpoint through ``focusgs_warp.ops.rasterize``.
- :mod:`~focusgs_warp.viewer.server`: the viser server and its panel (needs the ``viewer`` extra).
- :mod:`~focusgs_warp.viewer.browser`: headless Chromium screenshots (tests, README picture).
"""

from focusgs_warp.viewer.scene import ColorBy, Layer, Part, ViewerScene, ViewState, scene_layers

__all__ = ["ColorBy", "Layer", "Part", "ViewState", "ViewerScene", "scene_layers"]
