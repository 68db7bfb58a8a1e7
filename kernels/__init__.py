"""Pure-Warp kernels, installed as ``focusgs_warp.kernels``. One file = one op family = one Warp module.

Never imports torch: launchers take and return ``wp.array``s. The torch boundary is ``focusgs_warp.ops``.
"""
