"""A predicted sky: the colour a ray gets where no Gaussian covers it, as a function of its world direction.

Without it the renderer composites onto black (Omni-Scene's protocol, ``../shared/reference``). Rows that put
G_base at the (pseudo) depth leave slivers of sky uncovered in novel views (behind building edges and poles that
hid it from the inputs; the clip rule keeps completion queries out of the sky), and a black sliver against a
bright sky costs about 100x the squared error of an ordinary pixel: on the CPU tiny scale, with the ground
truth's colour painted into just those pixels, row (b)'s novel PSNR goes from 22.68 to 24.11 dB
(``scripts/hole_reach.py``, docs/results/cpu_online_tiny.md, "Sky holes").

The sky is per sample, from the input views only: the coarsest backbone level, averaged over views and pixels,
goes through a 2-layer MLP to real spherical-harmonic coefficients of degree ``sh_degree`` per colour channel;
a ray's colour is ``sigmoid(sum_k c_k Y_k(d))`` for its unit world direction d (world z up, so the degree-1
terms already give the vertical gradient of a clear sky). The last layer starts at zero, so an untrained sky is
uniform grey (0.5). It is rendered behind every G_final render (``decoder.render(..., sky=)``), never behind
the renders of G_comp alone, and it is not a Gaussian: PLY holds only the Gaussians, the USD export writes the
sky as a DomeLight with a lat-long texture (``focusgs_warp.io.usd_sky``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from focusgs_warp.checks import check_positive_int
from focusgs_warp.config import check_fields
from focusgs_warp.geometry import pixel_rays

MAX_DEGREE = 2
_C0 = 0.28209479177387814  # 1 / (2 sqrt(pi))
_C1 = 0.4886025119029199  # sqrt(3 / (4 pi))
_C2 = (1.0925484305920792, 0.31539156525252005, 0.5462742152960396)  # sqrt(15/4pi), sqrt(5/16pi), sqrt(15/16pi)


@dataclass(frozen=True)
class SkyConfig:
    """The sky head (module docstring). ``model.sky: {}`` turns it on with these defaults."""

    sh_degree: int = 2
    """Spherical-harmonic degree of the sky's colour over directions, 0 (one colour) to 2."""
    hidden: int = 64
    """Width of the MLP's hidden layer."""
    detach_features: bool = False
    """Read the backbone level without passing the sky's gradient back into the backbone (the head alone learns
    the sky). Off by default (the head and the backbone train together)."""

    def __post_init__(self) -> None:
        check_fields(self)
        if not isinstance(self.sh_degree, int) or isinstance(self.sh_degree, bool) or not 0 <= self.sh_degree <= MAX_DEGREE:
            raise ValueError(f"sh_degree: expected an integer in [0, {MAX_DEGREE}], got {self.sh_degree!r}")
        check_positive_int("hidden", self.hidden)
        if not isinstance(self.detach_features, bool):
            raise ValueError(f"detach_features: expected true or false, got {self.detach_features!r}")

    @property
    def num_coeffs(self) -> int:
        return (self.sh_degree + 1) ** 2


def sh_basis(dirs: torch.Tensor, degree: int) -> torch.Tensor:
    """Real spherical harmonics ``[..., (degree + 1)^2]`` of unit directions ``dirs`` [..., 3] (orthonormal on the
    sphere; order Y00, Y1-1, Y10, Y11, Y2-2, Y2-1, Y20, Y21, Y22)."""
    if not 0 <= degree <= MAX_DEGREE:
        raise ValueError(f"degree: expected an integer in [0, {MAX_DEGREE}], got {degree!r}")
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, _C0)]
    if degree >= 1:
        out += [_C1 * y, _C1 * z, _C1 * x]
    if degree >= 2:
        out += [_C2[0] * x * y, _C2[0] * y * z, _C2[1] * (3 * z * z - 1), _C2[0] * x * z, _C2[2] * (x * x - y * y)]
    return torch.stack(out, -1)


def ray_directions(Ks: torch.Tensor, viewmats: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Unit world directions ``[V, H, W, 3]`` of the pixel centres of pinhole views (``geometry.pixel_rays``)."""
    _, dirs = pixel_rays(Ks, viewmats, height, width)
    return dirs / torch.linalg.vector_norm(dirs, dim=-1, keepdim=True)


@dataclass
class Sky:
    """One sample's sky: ``coeffs`` [(degree + 1)^2, 3] float32 SH coefficients of the pre-sigmoid colour."""

    coeffs: torch.Tensor
    degree: int

    def colour(self, dirs: torch.Tensor) -> torch.Tensor:
        """``[..., 3]`` colour in (0, 1) of unit world directions ``dirs`` [..., 3]."""
        return torch.sigmoid(sh_basis(dirs.float(), self.degree) @ self.coeffs.float().to(dirs.device))

    def at(self, views) -> torch.Tensor:
        """``[V, H, W, 3]`` sky colour behind every pixel of ``views`` (a ``Views``)."""
        return self.colour(ray_directions(views.Ks.float(), views.viewmats.float(), views.height, views.width))

    def detach(self) -> "Sky":
        return Sky(self.coeffs.detach(), self.degree)

    def to(self, device) -> "Sky":
        return Sky(self.coeffs.to(device), self.degree)


class SkyHead(nn.Module):
    """Backbone features of the input views -> :class:`Sky` (module docstring)."""

    def __init__(self, in_channels: int, config: SkyConfig) -> None:
        super().__init__()
        self.config = config
        self.mlp = nn.Sequential(nn.Linear(in_channels, config.hidden), nn.GELU(),
                                 nn.Linear(config.hidden, 3 * config.num_coeffs))
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, features: torch.Tensor) -> Sky:
        """``features`` [V, C, h, w] (one level of the backbone for the sample's views)."""
        if self.config.detach_features:
            features = features.detach()
        pooled = features.float().mean(dim=(0, 2, 3))
        coeffs = self.mlp(pooled).float().view(self.config.num_coeffs, 3)
        return Sky(coeffs=coeffs, degree=self.config.sh_degree)


__all__ = ["SkyConfig", "Sky", "SkyHead", "sh_basis", "ray_directions"]
