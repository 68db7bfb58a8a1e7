"""The sample structure every dataset produces (synthetic benchmark, nuScenes bins, RealEstate10K).

Conventions: docs/conventions.md (OpenCV cameras, world-to-camera ``viewmats``, ``Ks`` in pixels,
camera-z depth in metres). Images are float32 RGB in [0, 1], channel-last.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from focusgs_warp.checks import check_tensor


@dataclass
class Views:
    """A set of V posed views of one size.

    Attributes:
        images: RGB in [0, 1], float32, shape [V, H, W, 3].
        Ks: pinhole intrinsics in pixels, shape [V, 3, 3].
        viewmats: world-to-camera (OpenCV), shape [V, 4, 4].
        depths: ground-truth camera-z depth [m] (0 = no surface / sky), shape [V, H, W], or None.
        names: one label per view (e.g. "CAM_FRONT@1"), length V.
    """

    images: torch.Tensor
    Ks: torch.Tensor
    viewmats: torch.Tensor
    depths: torch.Tensor | None = None
    names: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        dims = {}
        check_tensor("images", self.images, ("V", "H", "W", 3), dims=dims)
        check_tensor("Ks", self.Ks, ("V", 3, 3), dims=dims)
        check_tensor("viewmats", self.viewmats, ("V", 4, 4), dims=dims)
        if self.depths is not None:
            check_tensor("depths", self.depths, ("V", "H", "W"), dims=dims)
        if self.names and len(self.names) != dims["V"]:
            raise ValueError(f"names: expected {dims['V']} names, got {len(self.names)}")

    @property
    def count(self) -> int:
        return self.images.shape[0]

    @property
    def height(self) -> int:
        return self.images.shape[1]

    @property
    def width(self) -> int:
        return self.images.shape[2]

    def select(self, index: list[int]) -> "Views":
        """The views at ``index`` (a list of view indices)."""
        idx = torch.as_tensor(index, dtype=torch.long)
        return Views(
            images=self.images[idx],
            Ks=self.Ks[idx],
            viewmats=self.viewmats[idx],
            depths=None if self.depths is None else self.depths[idx],
            names=[self.names[i] for i in index] if self.names else [],
        )

    def to(self, device) -> "Views":
        return Views(
            images=self.images.to(device),
            Ks=self.Ks.to(device),
            viewmats=self.viewmats.to(device),
            depths=None if self.depths is None else self.depths.to(device),
            names=list(self.names),
        )


@dataclass
class Sample:
    """One reconstruction problem (an Omni-Scene "bin", or a RealEstate10K context/target split).

    Attributes:
        key: a unique sample id.
        inputs: the context views (6 surround cameras at frame 0 for driving data).
        targets: the views to render and score (18 for driving data: 12 novel then the 6 inputs).
        pseudo_depth: monocular-like metric depth per input view [m], shape [V_in, H, W], or None.
        pseudo_conf: its confidence in [0, 1], shape [V_in, H, W], or None.
        target_rel_depth: relative depth in [0, 1] per target view (the PCC reference), or None.
        novel: per target view, True when it is not one of the input views, length V_t.
    """

    key: str
    inputs: Views
    targets: Views
    pseudo_depth: torch.Tensor | None = None
    pseudo_conf: torch.Tensor | None = None
    target_rel_depth: torch.Tensor | None = None
    novel: list[bool] = field(default_factory=list)

    def __post_init__(self) -> None:
        vi, h, w = self.inputs.count, self.inputs.height, self.inputs.width
        for name in ("pseudo_depth", "pseudo_conf"):
            t = getattr(self, name)
            if t is not None:
                check_tensor(name, t, (vi, h, w))
        if self.target_rel_depth is not None:
            check_tensor("target_rel_depth", self.target_rel_depth,
                         (self.targets.count, self.targets.height, self.targets.width))
        if self.novel and len(self.novel) != self.targets.count:
            raise ValueError(f"novel: expected {self.targets.count} flags, got {len(self.novel)}")

    def to(self, device) -> "Sample":
        move = lambda t: None if t is None else t.to(device)  # noqa: E731
        return Sample(
            key=self.key,
            inputs=self.inputs.to(device),
            targets=self.targets.to(device),
            pseudo_depth=move(self.pseudo_depth),
            pseudo_conf=move(self.pseudo_conf),
            target_rel_depth=move(self.target_rel_depth),
            novel=list(self.novel),
        )


__all__ = ["Sample", "Views"]
