"""Process-group set-up for training under ``torchrun`` (one or many machines) and small collectives.

``torchrun --nproc_per_node G [--nnodes N ...] -m focusgs_warp.cli train ...`` sets RANK, WORLD_SIZE,
LOCAL_RANK, MASTER_ADDR and MASTER_PORT; :func:`setup_distributed` reads them. CUDA ranks use NCCL and
own ``cuda:LOCAL_RANK`` (made the current device, so tensors and therefore Warp launches, which follow
the tensor's device, stay on each rank's GPU); CPU ranks use Gloo. Without those variables it is a
single process and no process group is created.
"""

from __future__ import annotations

import hashlib
import logging
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from typing import NoReturn

import torch
import torch.distributed as dist
import torch.nn as nn

from focusgs_warp.train.checkpoint import unwrap_model

# NVLink SHARP / multicast paths are unavailable on the machines we use and hang or fail at init.
_SAFE_ENV = {"NCCL_NVLS_ENABLE": "0", "TORCH_SYMM_MEM_DISABLE_MULTICAST": "1", "NVSHMEM_DISABLE_NVLS": "1"}


@dataclass(frozen=True)
class DistInfo:
    """Where this process runs."""

    rank: int
    """Global rank (0 when not distributed)."""
    world_size: int
    """Number of processes (1 when not distributed)."""
    local_rank: int
    """Rank on this machine; the CUDA device index of a CUDA rank."""
    device: torch.device
    """The device this rank trains on."""
    backend: str | None
    """"nccl", "gloo", or None when not distributed."""

    @property
    def distributed(self) -> bool:
        """Whether a process group is in use (world_size > 1)."""
        return self.world_size > 1


def _env_int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None:
        return default
    try:
        return int(raw)
    except ValueError:
        raise ValueError(f"environment variable {name}: expected an int, got {raw!r}") from None


def resolve_device(device_arg: str | torch.device, *, local_rank: int | None = None) -> torch.device:
    """"auto" (CUDA when available, else CPU), "cpu", "cuda" or "cuda:N" -> torch.device.

    Under torchrun (``local_rank`` given) a CUDA rank always gets ``cuda:local_rank``; an explicit
    different index is an error.
    """
    text = str(device_arg)
    if text == "auto":
        text = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(text)
    except RuntimeError:
        raise ValueError(f"device: expected 'auto', 'cpu', 'cuda' or 'cuda:N', got {device_arg!r}") from None
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"device: expected 'auto', 'cpu', 'cuda' or 'cuda:N', got {device_arg!r}")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device: {device_arg!r} asked for but CUDA is not available")
        if local_rank is not None:
            if device.index is not None and device.index != local_rank:
                raise ValueError(f"device: {device_arg!r} conflicts with LOCAL_RANK={local_rank} under torchrun "
                                 "(pass 'cuda' or 'auto': each rank uses cuda:LOCAL_RANK)")
            device = torch.device("cuda", local_rank)
        elif device.index is None:
            device = torch.device("cuda", torch.cuda.current_device())
        if device.index >= torch.cuda.device_count():
            raise ValueError(f"device: {device} does not exist ({torch.cuda.device_count()} CUDA device(s))")
    return device


def setup_distributed(device_arg: str | torch.device = "auto") -> DistInfo:
    """Resolve the device and, when WORLD_SIZE > 1, join the process group (NCCL on CUDA, Gloo on CPU)."""
    for key, value in _SAFE_ENV.items():
        os.environ.setdefault(key, value)
    world_size = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local_rank = _env_int("LOCAL_RANK", 0)
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"environment: expected 0 <= RANK < WORLD_SIZE, got RANK={rank} WORLD_SIZE={world_size}")
    distributed = world_size > 1
    device = resolve_device(device_arg, local_rank=local_rank if distributed else None)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if not distributed:
        return DistInfo(rank=0, world_size=1, local_rank=0, device=device, backend=None)
    backend = "nccl" if device.type == "cuda" else "gloo"
    if not dist.is_initialized():
        kwargs = {"device_id": device} if device.type == "cuda" else {}
        dist.init_process_group(backend=backend, init_method="env://", rank=rank, world_size=world_size, **kwargs)
    return DistInfo(rank=rank, world_size=world_size, local_rank=local_rank, device=device, backend=backend)


def is_distributed() -> bool:
    """Whether a process group with more than one process is initialised."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def get_rank() -> int:
    """Global rank (0 without a process group)."""
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def get_world_size() -> int:
    """Number of processes (1 without a process group)."""
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def is_main_process() -> bool:
    """Rank 0 (true without a process group)."""
    return get_rank() == 0


def _collective_device() -> torch.device:
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def barrier() -> None:
    """Wait for every rank (no-op without a process group)."""
    if not is_distributed():
        return
    if dist.get_backend() == "nccl":
        dist.barrier(device_ids=[torch.cuda.current_device()])
    else:
        dist.barrier()


def all_reduce_mean(values: Mapping[str, float]) -> dict[str, float]:
    """Mean over ranks of each scalar. Every rank must pass the same keys (checked; ValueError otherwise)."""
    out = {k: float(v) for k, v in values.items()}
    if not is_distributed():
        return out
    keys = sorted(out)
    gathered: list = [None] * get_world_size()
    dist.all_gather_object(gathered, keys)
    if any(g != keys for g in gathered):
        raise ValueError(f"values: every rank must pass the same keys, got {gathered}")
    if not keys:
        return out
    buf = torch.tensor([out[k] for k in keys], dtype=torch.float64, device=_collective_device())
    dist.all_reduce(buf, op=dist.ReduceOp.SUM)
    buf /= get_world_size()
    return dict(zip(keys, buf.tolist()))


def all_reduce_any(flag: bool) -> bool:
    """True on every rank when ``flag`` is true on any rank (e.g. a stop request seen by one rank)."""
    if not is_distributed():
        return bool(flag)
    buf = torch.tensor([1.0 if flag else 0.0], device=_collective_device())
    dist.all_reduce(buf, op=dist.ReduceOp.MAX)
    return bool(buf.item() > 0)


def all_gather_object(obj) -> list:
    """``[obj of rank 0, obj of rank 1, ...]`` (``[obj]`` without a process group)."""
    if not is_distributed():
        return [obj]
    gathered: list = [None] * get_world_size()
    dist.all_gather_object(gathered, obj)
    return gathered


def parameter_checksum(model: nn.Module) -> tuple[float, str]:
    """(float64 sum of every parameter, sha256 of their bytes in name order): equal iff ranks agree."""
    digest = hashlib.sha256()
    total = 0.0
    for name, param in unwrap_model(model).named_parameters():
        data = param.detach().cpu().contiguous().reshape(-1)
        total += float(data.double().sum())
        digest.update(name.encode())
        digest.update(data.view(torch.uint8).numpy().tobytes())
    return total, digest.hexdigest()


def cleanup() -> None:
    """Leave the process group if one was created."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def exit_worker(code: int) -> NoReturn:
    """End a torchrun worker now with exit status ``code``, after flushing stdout, stderr and logging.

    It skips the interpreter's finalization, on purpose: DistributedDataParallel keeps the Gloo process
    group and its threads alive past ``destroy_process_group`` (pytorch/pytorch#107298; measured here: the
    ``pt_gloo_runloop`` threads are still there after :func:`cleanup`), and when Python then tears down,
    one of them now and then aborts the process ("terminate called without an active exception",
    SIGABRT), so torchrun reports a failed run after every rank had finished and saved. Call it after
    :func:`cleanup`, once everything that must reach the disk is written (checkpoints are written
    atomically and closed before this).
    """
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed or broken stream: nothing left to save
            pass
    os._exit(int(code))


__all__ = [
    "DistInfo", "all_gather_object", "all_reduce_any", "all_reduce_mean", "barrier", "cleanup", "exit_worker",
    "get_rank", "get_world_size", "is_distributed", "is_main_process", "parameter_checksum", "resolve_device",
    "setup_distributed",
]
