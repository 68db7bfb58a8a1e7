"""Warp runtime glue: one-time initialisation, torch-device -> Warp-device mapping, torch <-> Warp views.

Every op calls :func:`init` before its first :func:`wp_view` (the one torch -> Warp view helper; its reverse
is :func:`torch_view`) and calls the kernels' launchers inside :func:`stream_scope` of its input tensors'
device, so CUDA work runs on torch's current stream; a launcher takes its device from its arrays.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import os
import threading
from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch

_initialised = False


DEBUG_ENV = "FOCUSGS_WARP_DEBUG"


def debug_requested() -> bool:
    """Whether ``$FOCUSGS_WARP_DEBUG`` asks for Warp's debug build ("1"; unset, "" or "0": no)."""
    value = os.environ.get(DEBUG_ENV, "")
    if value not in ("", "0", "1"):
        raise ValueError(f"{DEBUG_ENV}: expected 0 or 1, got {value!r}")
    return value == "1"


def init() -> None:
    """Initialise Warp once per process (warnings only; kernel cache from ``WARP_CACHE_PATH`` if set).

    With ``FOCUSGS_WARP_DEBUG=1`` every kernel is compiled in Warp's debug mode (an array access outside its shape
    raises an assertion, on CPU and CUDA) and CUDA launches are verified (``wp.config.verify_cuda``: a
    synchronisation after each launch, so a CUDA error names the kernel that caused it). Much slower; for finding
    a crash, not for timing."""
    global _initialised
    if _initialised:
        return
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # no banner or per-module load lines
    cache = os.environ.get("WARP_CACHE_PATH")
    if cache:
        wp.config.kernel_cache_dir = cache
    if debug_requested():
        wp.config.mode = "debug"
        wp.config.verify_cuda = True
    wp.init()
    _initialised = True


def warp_device(device: torch.device | str) -> str:
    """Warp device string for a torch device ("cpu" or "cuda:N")."""
    device = torch.device(device)
    if device.type == "cpu":
        return "cpu"
    if device.type == "cuda":
        index = device.index if device.index is not None else torch.cuda.current_device()
        return f"cuda:{index}"
    raise ValueError(f"device: expected a CPU or CUDA tensor, got device {device}")


# Warp stream wrappers of torch streams, keyed by (device index, CUDA stream handle). A fresh ``wp.Stream`` per
# scope would register the handle and create a CUDA event for the entry sync on every op; cached, each torch
# stream is wrapped once and its event reused. Bounded, so user-made streams are not kept alive forever.
_STREAMS: dict[tuple[int, int], object] = {}
_STREAMS_MAX = 16


def _warp_stream(device: torch.device):
    """The cached Warp wrapper of torch's current stream on CUDA ``device``."""
    import warp as wp

    torch_stream = torch.cuda.current_stream(device)
    key = (torch_stream.device.index, torch_stream.cuda_stream)
    stream = _STREAMS.get(key)
    if stream is None:
        if len(_STREAMS) >= _STREAMS_MAX:
            _STREAMS.pop(next(iter(_STREAMS)))  # oldest first
        stream = _STREAMS[key] = wp.stream_from_torch(torch_stream)  # keeps a reference to torch_stream
    return stream


@contextlib.contextmanager
def stream_scope(device: torch.device | str):
    """Run Warp launches on torch's current stream of ``device`` (no-op on CPU)."""
    import warp as wp

    device = torch.device(device)
    if device.type != "cuda":
        yield
        return
    with wp.ScopedStream(_warp_stream(device)):
        yield


# Warp runs a CPU launch as a serial loop on the calling thread, and its ctypes call releases the GIL, so
# launches over disjoint parts of the work can run on several threads at once. The first run of each key is
# serial, so a module is loaded (compiled) by one thread.
class _Pool(NamedTuple):
    workers: int
    pid: int  # the process that made it: a forked child (e.g. a DataLoader worker) inherits it but not its threads
    executor: concurrent.futures.ThreadPoolExecutor


_CPU_POOL: _Pool | None = None  # made on first use, grown on demand, remade after a fork
_CPU_WARM: set = set()
_CPU_LOCK = threading.Lock()


def _cpu_pool(workers: int) -> concurrent.futures.ThreadPoolExecutor:
    """The shared pool, with at least ``workers`` threads, of this process (call with ``_CPU_LOCK`` held)."""
    global _CPU_POOL
    if _CPU_POOL is not None and _CPU_POOL.pid != os.getpid():
        _CPU_POOL = None
    if _CPU_POOL is None or _CPU_POOL.workers < workers:
        if _CPU_POOL is not None:
            _CPU_POOL.executor.shutdown(wait=False)  # its running parts finish; new ones go to the new pool
        _CPU_POOL = _Pool(workers, os.getpid(),
                          concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="focusgs-cpu"))
    return _CPU_POOL.executor


def cpu_launch_threads() -> int:
    """How many threads a CPU op splits one Warp launch over: torch's intra-op thread count
    (``OMP_NUM_THREADS`` or ``torch.set_num_threads``), so one setting governs torch and Warp on the CPU.

    One under ``FOCUSGS_WARP_DEBUG=1``: Warp's debug builds crashed (SIGSEGV inside raster_composite_fwd, at a
    different render each run) when two threads launched them at once, and ran clean on one thread (2026-12-21,
    an Omni-like checkpoint's evaluation on this CPU); the release builds pass the suite threaded."""
    if debug_requested():
        return 1
    return max(1, torch.get_num_threads())


@contextlib.contextmanager
def torch_threads(threads: int | None):
    """``torch.set_num_threads(threads)`` inside the block, restored after (None: unchanged)."""
    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def run_cpu_parts(key, parts: Sequence[Callable[[], None]]) -> None:
    """Run ``parts`` (CPU Warp launches that write disjoint outputs) on up to :func:`cpu_launch_threads` threads,
    the first in the calling thread; returns when all are done and re-raises the first error. The first call
    for a ``key`` (e.g. the kernel and its dtype) runs them one after another."""
    if len(parts) <= 1 or key not in _CPU_WARM:
        for part in parts:
            part()
        _CPU_WARM.add(key)
        return
    with _CPU_LOCK:
        pool = _cpu_pool(len(parts) - 1)
        futures = [pool.submit(part) for part in parts[1:]]
    error = None
    try:
        parts[0]()
    except BaseException as e:  # still wait for the others: they write into the caller's buffers
        error = e
    for f in futures:
        try:
            f.result()
        except BaseException as e:
            error = error or e
    if error is not None:
        raise error


def wp_view(tensor: torch.Tensor, dtype=None):
    """Warp array sharing ``tensor``'s storage on its device, without gradient tracking.

    ``dtype`` packs the last axis (``wp.vec3`` views ``[N, 3]`` as ``[N]`` vec3); None keeps the scalar type.
    A non-contiguous input is copied first, so a tensor that a kernel writes must be contiguous (the ops
    allocate their outputs, which always are). An empty tensor may carry any strides (one made from numpy keeps
    zero strides, which ``.contiguous()`` does not change and Warp's vector views reject): it is viewed as a fresh
    row-major empty tensor of its shape, since there is no storage to share.
    """
    import warp as wp

    tensor = tensor.detach()
    if tensor.numel() == 0:
        tensor = torch.empty(tensor.shape, dtype=tensor.dtype, device=tensor.device)
    elif not tensor.is_contiguous():
        tensor = tensor.contiguous()
    return wp.from_torch(tensor, dtype=dtype, requires_grad=False)


def torch_view(array) -> torch.Tensor:
    """Torch tensor sharing a Warp array's storage (the reverse of :func:`wp_view`), without gradients."""
    import warp as wp

    return wp.to_torch(array, requires_grad=False)


def wp_float(dtype: torch.dtype):
    """The Warp float type of a torch float dtype (float32 or float64)."""
    import warp as wp

    if dtype == torch.float64:
        return wp.float64
    if dtype == torch.float32:
        return wp.float32
    raise TypeError(f"expected a float32 or float64 tensor, got {dtype}")
