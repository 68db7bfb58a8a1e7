"""The torch boundary: validated, differentiable ops backed by Warp kernels.

Each op validates its inputs (clear errors naming the argument), views tensors with ``wp.from_torch``,
launches on the tensors' device and returns a dataclass.
"""

from focusgs_warp.ops.ambiguity import AmbiguityMask, ambiguity_mask, dilate_mask
from focusgs_warp.ops.lifting import RaySegments, lift_segments
from focusgs_warp.ops.rasterize import RasterOutput, rasterize
from focusgs_warp.ops.sampling import QuerySamples, sample_queries

__all__ = [
    "AmbiguityMask", "QuerySamples", "RasterOutput", "RaySegments", "ambiguity_mask", "dilate_mask",
    "lift_segments", "rasterize", "sample_queries",
]
