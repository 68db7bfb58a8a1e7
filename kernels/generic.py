"""float32 / float64 generics shared by every kernel family (the pattern is written down in docs/kernels.md).

Kernels and ``@wp.func``s are written once at module level with ``typing.Any`` annotations and registered for
both float types with :func:`overload_floats`; constants inside them are built from an argument's type
(``out.dtype(0.0)``, ``type(x)(0.5)``) so the float64 overload computes in float64 throughout.

Warp structs cannot be generic (a field typed ``Any`` is rejected when the struct is filled), so a struct that
holds float data is made once per float type by :func:`float_struct`: ``RasterCamera[wp.float32]``. A kernel
takes such a struct as an ``Any`` argument and its overloads name the concrete struct.
"""

from __future__ import annotations

from collections.abc import Callable

from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})

FLOAT_TYPES = (wp.float32, wp.float64)


def vec(length: int, scalar):
    """The Warp vector type of ``length`` components of ``scalar``."""
    return wp.types.vector(length, scalar)


def mat(rows: int, cols: int, scalar):
    """The Warp matrix type of ``rows x cols`` components of ``scalar``."""
    return wp.types.matrix((rows, cols), scalar)


def float_struct(name: str, module: str, fields: Callable) -> dict:
    """``{wp.float32: <name>F32, wp.float64: <name>F64}``: one ``@wp.struct`` per float type.

    ``fields(scalar)`` returns the field annotations (an ordered dict of name -> Warp type); ``module`` is the
    ``__name__`` of the kernel file, so each struct belongs to that file's Warp module.
    """
    out = {}
    for scalar in FLOAT_TYPES:
        suffix = "F32" if scalar == wp.float32 else "F64"
        cls = type(f"{name}{suffix}", (), {"__annotations__": dict(fields(scalar)), "__module__": module,
                                           "__qualname__": f"{name}{suffix}", "__doc__": f"{name} ({scalar.__name__})"})
        out[scalar] = wp.struct(cls)
    return out


def overload_floats(kernel, types: Callable) -> None:
    """Register ``kernel`` for float32 and float64; ``types(scalar)`` maps its ``Any`` arguments to Warp types."""
    for scalar in FLOAT_TYPES:
        wp.overload(kernel, types(scalar))


def fill_struct(struct_type, **fields):
    """An instance of ``struct_type`` with ``fields`` set (unknown names raise AttributeError)."""
    s = struct_type()
    for name, value in fields.items():
        if name not in struct_type.vars:
            raise AttributeError(f"{struct_type.key}: no field {name!r}")
        setattr(s, name, value)
    return s


@wp.func
def quat_to_rotmat(q: Any):
    """Rotation matrix of the unit quaternion ``q = (w, x, y, z)`` (already normalised), either float type."""
    w = q[0]
    x = q[1]
    y = q[2]
    z = q[3]
    one = type(w)(1.0)
    two = type(w)(2.0)
    return wp.matrix(one - two * (y * y + z * z), two * (x * y - w * z), two * (x * z + w * y),
                     two * (x * y + w * z), one - two * (x * x + z * z), two * (y * z - w * x),
                     two * (x * z - w * y), two * (y * z + w * x), one - two * (x * x + y * y), shape=(3, 3))


@wp.func
def quat_to_rotmat_vjp(q: Any, g: Any):
    """Gradient with respect to the unit quaternion ``q = (w, x, y, z)`` of ``<g, quat_to_rotmat(q)>``, ``g`` the
    3x3 cotangent of the matrix (no normalisation: the callers' own normalisations add theirs)."""
    w = q[0]
    x = q[1]
    y = q[2]
    z = q[3]
    two = type(w)(2.0)
    four = type(w)(4.0)
    gw = two * (-z * g[0, 1] + y * g[0, 2] + z * g[1, 0] - x * g[1, 2] - y * g[2, 0] + x * g[2, 1])
    gx = two * (y * g[0, 1] + z * g[0, 2] + y * g[1, 0] - w * g[1, 2] + z * g[2, 0] + w * g[2, 1])
    gx = gx - four * x * (g[1, 1] + g[2, 2])
    gy = two * (x * g[0, 1] + w * g[0, 2] + x * g[1, 0] + z * g[1, 2] - w * g[2, 0] + z * g[2, 1])
    gy = gy - four * y * (g[0, 0] + g[2, 2])
    gz = two * (-w * g[0, 1] + x * g[0, 2] + w * g[1, 0] + y * g[1, 2] + x * g[2, 0] + y * g[2, 1])
    gz = gz - four * z * (g[0, 0] + g[1, 1])
    return wp.vector(gw, gx, gy, gz)
