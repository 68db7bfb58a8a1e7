"""kernels.generic: one struct per float type, overloads for both, checked struct filling."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import warp as wp

from focusgs_warp.kernels import generic

Pair = generic.float_struct("TestPair", __name__, lambda s: {"values": wp.array(dtype=s), "scale": s})


@wp.kernel(enable_backward=False)
def scaled(pair: Any, out: wp.array(dtype=Any)):
    i = wp.tid()
    out[i] = pair.values[i] * pair.scale + out.dtype(0.5)


generic.overload_floats(scaled, lambda s: {"pair": Pair[s], "out": wp.array(dtype=s)})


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
