"""Input validation shared by every op: clear errors naming the argument and what was expected.

Shapes are written as tuples of ints and symbolic names; names are unified across calls that share
one ``dims`` dict, so ``check_tensor("means", means, ("N", 3), dims=d)`` followed by
``check_tensor("quats", quats, ("N", 4), dims=d)`` reports an N mismatch by name.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

Dim = int | str


def check_tensor(
    name: str,
    tensor,
    shape: Sequence[Dim] | None = None,
    *,
    dims: dict[str, int] | None = None,
    dtype: torch.dtype | Sequence[torch.dtype] | None = None,
    device: torch.device | None = None,
    finite: bool = False,
) -> torch.Tensor:
    """Validate one tensor argument and return it unchanged.

    Raises:
        TypeError: ``tensor`` is not a torch.Tensor or has the wrong dtype.
        ValueError: wrong rank/shape, device mismatch, or non-finite values when ``finite``.
    """
    if not isinstance(tensor, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(tensor).__name__}")
    if dtype is not None:
        allowed = (dtype,) if isinstance(dtype, torch.dtype) else tuple(dtype)
        if tensor.dtype not in allowed:
            names = " or ".join(str(d).replace("torch.", "") for d in allowed)
            raise TypeError(f"{name}: expected dtype {names}, got {str(tensor.dtype).replace('torch.', '')}")
    if shape is not None:
        _check_shape(name, tensor, shape, dims if dims is not None else {})
    if device is not None and tensor.device != torch.device(device):
        raise ValueError(f"{name}: expected a tensor on {torch.device(device)}, got one on {tensor.device}")
    if finite and tensor.numel() > 0 and not bool(torch.isfinite(tensor).all()):
        raise ValueError(f"{name}: contains NaN or inf values")
    return tensor


def finite_check(name: str, tensor: torch.Tensor) -> tuple[torch.Tensor, str]:
    """The ``check_device_values`` pair "``tensor`` has no NaN or inf", with ``check_tensor``'s message."""
    return torch.isfinite(tensor).all(), f"{name}: contains NaN or inf values"


def check_device_values(checks: Sequence[tuple[torch.Tensor, str | Callable[[], str]]], *,
                        read: torch.Tensor | None = None) -> int | None:
    """Several conditions on device values, read back to the host at once: one sync on CUDA, not one per check.

    ``checks`` are ``(condition, message)`` pairs in the order they are reported: ``condition`` a 0-d bool tensor
    (``torch.isfinite(x).all()``, ``(det.abs() > eps).all()``, ...), all on one device; ``message`` the error text,
    or a callable making it (only called on failure, so a message may read more device values). Raises
    ValueError with the message of the first failing pair.

    ``read``: a 0-d integer tensor on the same device (a count the caller needs on the host) read back in the
    same transfer and returned as an int; None returns None.
    """
    if not checks and read is None:
        return None
    values = [cond.reshape(()).to(torch.int64) for cond, _ in checks]
    if read is not None:
        if read.dim() != 0 or read.dtype.is_floating_point or read.dtype == torch.bool:
            raise ValueError(f"read: expected a 0-d integer tensor, got {read.dtype} of shape {list(read.shape)}")
        values.append(read.to(torch.int64))
    host = torch.stack(values).tolist()  # the one host read
    for good, (_, message) in zip(host, checks):
        if not good:
            raise ValueError(message() if callable(message) else message)
    return host[-1] if read is not None else None


def _check_shape(name: str, tensor: torch.Tensor, shape: Sequence[Dim], dims: dict[str, int]) -> None:
    expected = "[" + ", ".join(str(s) for s in shape) + "]"
    if tensor.dim() != len(shape):
        raise ValueError(f"{name}: expected shape {expected}, got {list(tensor.shape)}")
    for axis, (want, got) in enumerate(zip(shape, tensor.shape)):
        if isinstance(want, int):
            if want != got:
                raise ValueError(f"{name}: expected shape {expected}, got {list(tensor.shape)} (axis {axis})")
        elif want in dims and dims[want] != got:
            raise ValueError(
                f"{name}: expected shape {expected} with {want}={dims[want]}, got {list(tensor.shape)}"
            )
        else:
            dims[want] = got


def check_same_device(**tensors: torch.Tensor) -> torch.device:
    """All tensors on one device; returns it. The error names every argument and its device."""
    devices = {n: t.device for n, t in tensors.items() if isinstance(t, torch.Tensor)}
    unique = set(devices.values())
    if len(unique) > 1:
        listing = ", ".join(f"{n} on {d}" for n, d in devices.items())
        raise ValueError(f"all tensors must be on one device, got {listing}")
    return next(iter(unique))


def check_positive_int(name: str, value, *, minimum: int = 1) -> int:
    """An int >= minimum (bools rejected)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name}: expected an int, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value}")
    return value


def check_finite_float(name: str, value, *, minimum: float | None = None, strict: bool = False) -> float:
    """A finite real number, optionally >= minimum (> minimum when ``strict``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name}: expected a number, got {type(value).__name__}")
    value = float(value)
    if value != value or value in (float("inf"), float("-inf")):
        raise ValueError(f"{name}: expected a finite number, got {value}")
    if minimum is not None and (value <= minimum if strict else value < minimum):
        op = ">" if strict else ">="
        raise ValueError(f"{name}: expected a number {op} {minimum}, got {value}")
    return value
