"""Gaussians to and from files: OpenUSD (UsdVol.ParticleField3DGaussianSplat) and INRIA 3DGS PLY."""

from focusgs_warp.io.ply import export_ply, import_ply
from focusgs_warp.io.usd import (
    compose_stage, export_gaussian_sequence, export_gaussians, import_gaussians, sequence_time_codes,
    validate_stage,
)
from focusgs_warp.io.usd_cameras import Cameras

__all__ = [
    "Cameras", "compose_stage", "export_gaussian_sequence", "export_gaussians", "export_ply",
    "import_gaussians", "import_ply", "sequence_time_codes", "validate_stage",
]
