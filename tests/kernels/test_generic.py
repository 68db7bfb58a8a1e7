"""kernels.generic: one struct per float type, overloads for both, checked struct filling."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
import warp as wp

from focusgs_warp.kernels import generic

Pair = generic.float_struct("TestPair", __name__, lambda s: {"values": wp.array(dtype=s), "scale": s})


@wp.kernel(enable_backward=False)
def scaled(pair: Any, out: wp.array(dtype=Any)):
    i = wp.tid()
    out[i] = pair.values[i] * pair.scale + out.dtype(0.5)


generic.overload_floats(scaled, lambda s: {"pair": Pair[s], "out": wp.array(dtype=s)})


@wp.kernel(enable_backward=False)
def rotations(quats: wp.array(dtype=Any), out: wp.array(dtype=Any)):
    i = wp.tid()
    out[i] = generic.quat_to_rotmat(quats[i])


generic.overload_floats(rotations, lambda s: {"quats": wp.array(dtype=generic.vec(4, s)),
                                              "out": wp.array(dtype=generic.mat(3, 3, s))})


@wp.kernel(enable_backward=False)
def rotation_vjps(quats: wp.array(dtype=Any), cots: wp.array(dtype=Any), out: wp.array(dtype=Any)):
    i = wp.tid()
    out[i] = generic.quat_to_rotmat_vjp(quats[i], cots[i])


generic.overload_floats(rotation_vjps, lambda s: {"quats": wp.array(dtype=generic.vec(4, s)),
                                                  "cots": wp.array(dtype=generic.mat(3, 3, s)),
                                                  "out": wp.array(dtype=generic.vec(4, s))})


def test_float_struct_makes_one_struct_per_type():
    assert set(Pair) == set(generic.FLOAT_TYPES)
    assert Pair[wp.float32] is not Pair[wp.float64]
    assert Pair[wp.float64].vars["values"].type.dtype == wp.float64


@pytest.mark.parametrize("scalar", generic.FLOAT_TYPES)
def test_overloaded_kernel_computes_in_its_type(wdev, scalar):
    """1 + 2^-30 survives in float64 and rounds away in float32."""
    values = wp.array(np.array([1.0 + 2.0**-30, 2.0]), dtype=scalar, device=wdev)
    out = wp.zeros(2, dtype=scalar, device=wdev)
    pair = generic.fill_struct(Pair[scalar], values=values, scale=scalar(2.0))
    wp.launch(scaled, dim=2, inputs=[pair], outputs=[out], device=wdev)
    got = out.numpy()
    assert got[1] == 4.5
    assert (got[0] > 2.5) == (scalar == wp.float64)


def test_fill_struct_rejects_unknown_fields():
    with pytest.raises(AttributeError, match="valuez"):
        generic.fill_struct(Pair[wp.float32], valuez=None)


@pytest.mark.parametrize("scalar", generic.FLOAT_TYPES)
def test_quat_to_rotmat_matches_the_axis_angle_rotation(wdev, scalar):
    """q = (cos a/2, sin a/2 n) rotates by a about n: Rodrigues' formula, computed independently in numpy."""
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(16, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(-np.pi, np.pi, size=16)
    quats = np.concatenate([np.cos(angles / 2)[:, None], np.sin(angles / 2)[:, None] * axes], axis=1)
    out = wp.zeros(16, dtype=generic.mat(3, 3, scalar), device=wdev)
    wp.launch(rotations, dim=16, inputs=[wp.array(quats, dtype=generic.vec(4, scalar), device=wdev)], outputs=[out],
              device=wdev)
    cross = np.array([[[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]] for n in axes])
    expect = (np.eye(3) + np.sin(angles)[:, None, None] * cross
              + (1 - np.cos(angles))[:, None, None] * cross @ cross)
    tol = 1e-6 if scalar == wp.float32 else 1e-13
    np.testing.assert_allclose(out.numpy(), expect, atol=tol)


def test_quat_to_rotmat_vjp_is_the_gradient_of_the_matrix_entries(wdev):
    """Against torch autograd of the same matrix formula written out (no normalisation), float64."""
    rng = np.random.default_rng(1)
    q = torch.tensor(rng.normal(size=(8, 4)), dtype=torch.float64, requires_grad=True)
    g = torch.tensor(rng.normal(size=(8, 3, 3)), dtype=torch.float64)
    w, x, y, z = q.unbind(-1)
    R = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(8, 3, 3)
    (expect,) = torch.autograd.grad((R * g).sum(), q)
    out = wp.zeros(8, dtype=generic.vec(4, wp.float64), device=wdev)
    wp.launch(rotation_vjps, dim=8, inputs=[wp.array(q.detach().numpy(), dtype=generic.vec(4, wp.float64), device=wdev),
                                            wp.array(g.numpy(), dtype=generic.mat(3, 3, wp.float64), device=wdev)],
              outputs=[out], device=wdev)
    np.testing.assert_allclose(out.numpy(), expect.numpy(), rtol=1e-12, atol=1e-12)
