"""nn.Modules of FocusGS and the comparison rows, each beside its config dataclass.

The configs of the paper's table rows: :func:`focusgs_warp.presets.preset`."""

from focusgs_warp.model.focusgs import FocusGS, FocusGSConfig, Reconstruction
from focusgs_warp.model.gaussians import Gaussians
from focusgs_warp.model.query_sources import AmbiguityConfig, Anchors, QuerySource

__all__ = ["AmbiguityConfig", "Anchors", "FocusGS", "FocusGSConfig", "Gaussians", "QuerySource", "Reconstruction"]
