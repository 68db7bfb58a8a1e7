"""FocusGS with NVIDIA Warp kernels.

Importing the package is cheap: Warp is initialised lazily by the first op that launches a kernel
(:func:`focusgs_warp.runtime.init`), and ``pxr`` (usd-core) only by :mod:`focusgs_warp.io.usd`.
Conventions (frames, units, quaternion order, depth): ``docs/conventions.md``.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
