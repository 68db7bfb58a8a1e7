"""focusgs_warp.runtime: torch <-> Warp views."""

import numpy as np
import pytest
import torch
import warp as wp

from focusgs_warp.kernels.generic import vec
from focusgs_warp.runtime import init, torch_view, wp_view


def test_wp_view_shares_storage():
    init()
    t = torch.zeros(4, 3)
    torch_view(wp_view(t, vec(3, wp.float32)))[2, 1] = 5.0
    assert t[2, 1] == 5.0


def test_wp_view_of_empty_tensors_with_any_strides():
    """Empty tensors made from numpy keep zero strides, which .contiguous() leaves and Warp's vector views reject."""
    init()
    for t in (torch.from_numpy(np.zeros((0, 3), np.float32)), torch.zeros(5, 0, 3)[:, :0].transpose(0, 1)):
        assert t.numel() == 0
        view = wp_view(t, vec(3, wp.float32))
        assert view.shape == t.shape[:-1] and view.dtype == vec(3, wp.float32)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="streams need CUDA")
def test_stream_scope_on_cuda_wraps_each_torch_stream_once_and_runs_on_it():
    """Ops launch on torch's current stream; its Warp wrapper (and the entry-sync event) is made once per stream."""
    from focusgs_warp import runtime
    from focusgs_warp.ops.ambiguity import dilate_mask

    init()
    mask = torch.rand(2, 64, 96, device="cuda") > 0.97
    expected = dilate_mask(mask, kernel_size=5)
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())  # mask and expected were made on the default stream
    with torch.cuda.stream(side):
        first = runtime._warp_stream(torch.device("cuda"))
        assert first.cuda_stream == side.cuda_stream
        assert runtime._warp_stream(torch.device("cuda")) is first
        big = mask.repeat(8, 1, 1)  # queued on the side stream, so the op must wait for it there
        out = dilate_mask(big, kernel_size=5)
    torch.cuda.current_stream().wait_stream(side)
    torch.testing.assert_close(out, expected.repeat(8, 1, 1))
    assert runtime._warp_stream(torch.device("cuda")).cuda_stream == torch.cuda.current_stream().cuda_stream


_OOB_SCRIPT = """
import torch, warp as wp
from focusgs_warp import runtime
runtime.init()
print("mode", wp.config.mode, "verify_cuda", wp.config.verify_cuda, flush=True)

@wp.kernel
def read_past_end(a: wp.array(dtype=float), out: wp.array(dtype=float)):
    out[0] = a[wp.tid() + 4]

a, out = wp.zeros(4, dtype=float, device="cpu"), wp.zeros(1, dtype=float, device="cpu")
wp.launch(read_past_end, dim=1, inputs=[a], outputs=[out], device="cpu")
wp.synchronize()
print("no assertion", flush=True)
"""


def _run_with_debug_env(value, tmp_path):
    import os
    import subprocess
    import sys

    script = tmp_path / "read_past_end.py"  # Warp reads kernel source from a file, not from `python -c`
    script.write_text(_OOB_SCRIPT)
    env = dict(os.environ, FOCUSGS_WARP_DEBUG=value, WARP_CACHE_PATH=str(tmp_path / "cache"))
    return subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=300)


def test_debug_env_compiles_bounds_checked_kernels(tmp_path):
    """FOCUSGS_WARP_DEBUG=1: Warp's debug mode and verified CUDA launches; an out-of-bounds read then stops the
    process at the access instead of reading past the array."""
    run = _run_with_debug_env("1", tmp_path)
    assert "mode debug verify_cuda True" in run.stdout, run.stdout + run.stderr
    assert run.returncode != 0 and "no assertion" not in run.stdout, run.stdout + run.stderr
    assert "Assertion failed: 'i >= -arr.shape[0] && i < arr.shape[0]'" in run.stdout + run.stderr, run.stderr


def test_debug_env_rejects_other_values(monkeypatch):
    from focusgs_warp import runtime

    monkeypatch.setenv("FOCUSGS_WARP_DEBUG", "yes")
    with pytest.raises(ValueError, match="FOCUSGS_WARP_DEBUG: expected 0 or 1, got 'yes'"):
        runtime.debug_requested()
    monkeypatch.setenv("FOCUSGS_WARP_DEBUG", "0")
    assert not runtime.debug_requested()


def test_debug_env_launches_cpu_kernels_on_one_thread(monkeypatch):
    """Warp's debug builds crashed when launched from two threads at once: under FOCUSGS_WARP_DEBUG=1 a CPU op
    splits its launch over one thread whatever torch's thread count."""
    from focusgs_warp import runtime

    with runtime.torch_threads(2):
        monkeypatch.setenv("FOCUSGS_WARP_DEBUG", "0")
        assert runtime.cpu_launch_threads() == 2
        monkeypatch.setenv("FOCUSGS_WARP_DEBUG", "1")
        assert runtime.cpu_launch_threads() == 1
