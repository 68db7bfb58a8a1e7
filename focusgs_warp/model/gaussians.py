"""The one Gaussian container of the project (G_base, G_comp and their union).

Conventions (docs/conventions.md): world frame right-handed, z up, metres; quaternions wxyz
(normalised inside the rasterizer); scales linear std-devs in metres; opacities post-sigmoid in
(0, 1); colours post-activation RGB in [0, 1]. Leading batch dims ``[*B]`` are allowed.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from focusgs_warp.checks import check_tensor


@dataclass
class Gaussians:
    """A set of 3D Gaussians.

    Attributes:
        means: centres in world coordinates [m], shape [*B, N, 3].
        quats: rotations as quaternions (w, x, y, z), shape [*B, N, 4].
        scales: per-axis standard deviations [m], linear (not log), shape [*B, N, 3].
        opacities: opacity in (0, 1), post-sigmoid, shape [*B, N].
        colors: RGB in [0, 1], post-activation, shape [*B, N, 3].
    """

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    colors: torch.Tensor

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check shapes agree (raises ValueError naming the field)."""
        lead = self.means.shape[:-2]
        dims = {}
        names = [f"B{i}" for i in range(len(lead))]
        check_tensor("means", self.means, (*names, "N", 3), dims=dims)
        check_tensor("quats", self.quats, (*names, "N", 4), dims=dims)
        check_tensor("scales", self.scales, (*names, "N", 3), dims=dims)
        check_tensor("opacities", self.opacities, (*names, "N"), dims=dims)
        check_tensor("colors", self.colors, (*names, "N", 3), dims=dims)

    @property
    def count(self) -> int:
        """Number of Gaussians N (per batch element)."""
        return self.means.shape[-2]

    def __len__(self) -> int:
        return self.count

    def map(self, fn) -> "Gaussians":
        """A new set with ``fn`` applied to every field tensor."""
        return Gaussians(**{f.name: fn(getattr(self, f.name)) for f in fields(self)})

    def to(self, *args, **kwargs) -> "Gaussians":
        return self.map(lambda t: t.to(*args, **kwargs))

    def detach(self) -> "Gaussians":
        return self.map(lambda t: t.detach())

    def select(self, index) -> "Gaussians":
        """Gaussians ``index`` along N (an int range, slice, bool mask or index tensor)."""
        return Gaussians(
            means=self.means[..., index, :],
            quats=self.quats[..., index, :],
            scales=self.scales[..., index, :],
            opacities=self.opacities[..., index],
            colors=self.colors[..., index, :],
        )

    @staticmethod
    def cat(parts: "list[Gaussians]") -> "Gaussians":
        """Union of several sets along N (e.g. G_base U G_comp)."""
        if not parts:
            raise ValueError("parts: expected at least one Gaussians")
        return Gaussians(
            means=torch.cat([p.means for p in parts], dim=-2),
            quats=torch.cat([p.quats for p in parts], dim=-2),
            scales=torch.cat([p.scales for p in parts], dim=-2),
            opacities=torch.cat([p.opacities for p in parts], dim=-1),
            colors=torch.cat([p.colors for p in parts], dim=-2),
        )
