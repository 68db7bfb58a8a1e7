"""Samples, the synthetic driving benchmark, and loaders for nuScenes (Omni-Scene bins) and RealEstate10K.

Submodules import their heavy dependencies (cv2, pxr, warp) lazily or on first use; importing this
package only loads the sample containers.
"""

from focusgs_warp.data.sample import Sample, Views

__all__ = ["Sample", "Views"]
