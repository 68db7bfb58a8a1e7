"""Tests for focusgs_warp.checks (shared input validation)."""

import pytest
import torch

from focusgs_warp.checks import (check_device_values, check_finite_float, check_positive_int, check_same_device,
                                 check_tensor, finite_check)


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


def test_device_values_report_the_first_failure_and_build_messages_lazily():
    """check_device_values raises the first failing pair's message; a callable message is made only on failure."""
    made = []

    def message():
        made.append(1)
        return "b: made on failure"

    ok, bad = torch.tensor(True), torch.tensor(False)
    check_device_values([(ok, "a"), (torch.ones(3, dtype=torch.bool).all(), message)])
    assert not made
    with pytest.raises(ValueError, match="^b: made on failure$"):
        check_device_values([(ok, "a"), (bad, message), (bad, "c")])
    assert made == [1]
    with pytest.raises(ValueError, match="x: contains NaN or inf values"):
        check_device_values([finite_check("w", torch.zeros(2)), finite_check("x", torch.tensor([1.0, float("inf")]))])
    check_device_values([])  # nothing to read


def test_device_values_read_a_count_in_the_same_transfer():
    """``read`` comes back as an int beside the checks (with none, too); a failing check still raises first."""
    ok, bad = torch.tensor(True), torch.tensor(False)
    count = torch.tensor([3, 4], dtype=torch.int32).sum()
    assert check_device_values([(ok, "a")]) is None
    assert check_device_values([(ok, "a")], read=count) == 7
    assert check_device_values([], read=torch.tensor(2**40)) == 2**40
    with pytest.raises(ValueError, match="^a$"):
        check_device_values([(bad, "a")], read=count)
    for wrong in (torch.tensor(1.0), torch.tensor(True), torch.tensor([1, 2])):
        with pytest.raises(ValueError, match=r"read: expected a 0-d integer tensor"):
            check_device_values([(ok, "a")], read=wrong)
