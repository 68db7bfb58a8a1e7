"""nn.Modules of FocusGS and the comparison rows, each beside its config dataclass."""

from focusgs_warp.model.gaussians import Gaussians

__all__ = ["Gaussians"]
