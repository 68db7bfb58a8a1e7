"""nn.Modules of FocusGS and the comparison rows, each beside its config dataclass."""

from focusgs_warp.model.focusgs import FocusGS, FocusGSConfig, Reconstruction
from focusgs_warp.model.gaussians import Gaussians
from focusgs_warp.model.presets import ROWS, preset
from focusgs_warp.model.query_sources import AmbiguityConfig, Anchors, QuerySource

__all__ = ["ROWS", "AmbiguityConfig", "Anchors", "FocusGS", "FocusGSConfig", "Gaussians", "QuerySource", "Reconstruction",
           "preset"]
