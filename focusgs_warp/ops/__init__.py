"""The torch boundary: validated, differentiable ops backed by Warp kernels.

Each op validates its inputs (clear errors naming the argument), views tensors with ``wp.from_torch``,
launches on the tensors' device and returns a dataclass.
"""

from focusgs_warp.ops.rasterize import RasterOutput, rasterize

__all__ = ["RasterOutput", "rasterize"]
