"""Samples, the synthetic driving benchmark, and loaders for nuScenes (Omni-Scene bins) and RealEstate10K."""

from focusgs_warp.data.sample import Sample, Views

__all__ = ["Sample", "Views"]
