"""The torch boundary: validated, differentiable ops backed by Warp kernels.

Each op validates its inputs (clear errors naming the argument), views tensors with
:func:`focusgs_warp.runtime.wp_view`, calls the kernels' launchers (never ``wp.launch`` itself) on the
tensors' device inside :func:`focusgs_warp.runtime.stream_scope`, and returns a dataclass (docs/kernels.md).
"""

from focusgs_warp.ops.ambiguity import AmbiguityMask, ambiguity_mask, dilate_mask
from focusgs_warp.ops.deformable_sampling import sample_multiview_warp
from focusgs_warp.ops.lifting import RaySegments, lift_segments
from focusgs_warp.ops.rasterize import RasterOutput, TileTest, rasterize
from focusgs_warp.ops.sampling import QuerySamples, sample_queries
from focusgs_warp.ops.sparse_conv import SparseConv3d, VoxelGeometry, build_voxel_geometry, sparse_conv3d

__all__ = [
    "AmbiguityMask", "QuerySamples", "RasterOutput", "RaySegments", "SparseConv3d", "TileTest", "VoxelGeometry",
    "ambiguity_mask", "build_voxel_geometry", "dilate_mask", "lift_segments", "rasterize", "sample_multiview_warp",
    "sample_queries", "sparse_conv3d",
]
