"""Tests for focusgs_warp.checks (shared input validation)."""

import pytest
import torch

from focusgs_warp.checks import check_finite_float, check_positive_int, check_same_device, check_tensor


def test_shape_names_unify_across_arguments():
    """A symbolic dim seen once must match later tensors sharing the dims dict."""
    dims = {}
    check_tensor("means", torch.zeros(5, 3), ("N", 3), dims=dims)
    with pytest.raises(ValueError, match=r"quats: expected shape \[N, 4\] with N=5"):
        check_tensor("quats", torch.zeros(4, 4), ("N", 4), dims=dims)


def test_rank_dtype_and_finite_errors_name_the_argument():
    """Wrong rank, dtype and NaN each raise with the argument's name."""
    with pytest.raises(ValueError, match="scales: expected shape"):
        check_tensor("scales", torch.zeros(3), ("N", 3))
    with pytest.raises(TypeError, match="opacities: expected dtype float32"):
        check_tensor("opacities", torch.zeros(3, dtype=torch.int32), dtype=torch.float32)
    with pytest.raises(ValueError, match="colors: contains NaN"):
        check_tensor("colors", torch.tensor([float("nan")]), finite=True)
    with pytest.raises(TypeError, match="means: expected a torch.Tensor"):
        check_tensor("means", [1, 2, 3])


def test_scalar_checks():
    """Ints and floats are checked for type, range and finiteness."""
    assert check_positive_int("width", 3) == 3
    with pytest.raises(ValueError, match="width: expected an int >= 1, got 0"):
        check_positive_int("width", 0)
    with pytest.raises(TypeError, match="width"):
        check_positive_int("width", True)
    with pytest.raises(ValueError, match="eps2d: expected a number >= 0"):
        check_finite_float("eps2d", -1.0, minimum=0.0)
    with pytest.raises(ValueError, match="near_plane: expected a finite number"):
        check_finite_float("near_plane", float("nan"))


def test_same_device():
    """Tensors on one device pass and report it."""
    assert check_same_device(a=torch.zeros(1), b=torch.zeros(2)) == torch.device("cpu")
