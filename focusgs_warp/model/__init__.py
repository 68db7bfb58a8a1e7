"""nn.Modules of FocusGS and the comparison rows, each beside its config dataclass."""

from focusgs_warp.model.focusgs import AmbiguityConfig, FocusGS, FocusGSConfig, QuerySource, Reconstruction
from focusgs_warp.model.gaussians import Gaussians
from focusgs_warp.model.presets import ROWS, preset

__all__ = ["ROWS", "AmbiguityConfig", "FocusGS", "FocusGSConfig", "Gaussians", "QuerySource", "Reconstruction",
           "preset"]
