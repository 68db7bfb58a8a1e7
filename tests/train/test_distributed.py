"""Tests of focusgs_warp.train.distributed: single-process helpers and 2 Gloo ranks under torchrun.

Run as a script (``python test_distributed.py --worker OUT``) this file is the per-rank worker that
torchrun starts.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys

import torch
import torch.nn as nn

from focusgs_warp.train import distributed as du

_TORCHRUN_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT",
                  "GROUP_RANK", "ROLE_RANK", "TORCHELASTIC_RUN_ID")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_single_process_helpers(monkeypatch):
    """Without torchrun variables: one CPU process, pass-through collectives, safe NCCL env defaults."""
    for name in _TORCHRUN_VARS + ("NCCL_NVLS_ENABLE",):
        monkeypatch.delenv(name, raising=False)
    info = du.setup_distributed("cpu")
    assert (info.rank, info.world_size, info.device, info.backend, info.distributed) == (
        0, 1, torch.device("cpu"), None, False)
    assert os.environ["NCCL_NVLS_ENABLE"] == "0"
    assert du.is_main_process() and du.get_world_size() == 1
    assert du.all_reduce_mean({"a": 2, "b": 0.5}) == {"a": 2.0, "b": 0.5}
    assert du.all_reduce_any(True) and not du.all_reduce_any(False)
    du.barrier()
    du.cleanup()


def test_device_resolution_errors(monkeypatch):
    """Unknown devices and torchrun/LOCAL_RANK conflicts are rejected by name."""
    import pytest

    with pytest.raises(ValueError, match="device"):
        du.resolve_device("tpu")
    with pytest.raises(ValueError, match="device"):
        du.resolve_device("gpu0")
    assert du.resolve_device("auto") == (torch.device("cuda", torch.cuda.current_device())
                                         if torch.cuda.is_available() else torch.device("cpu"))
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "2")
    with pytest.raises(ValueError, match="RANK"):
        du.setup_distributed("cpu")


def test_parameter_checksum_sees_any_change():
    """Equal models give equal checksums; a one-ulp change alters the hash."""
    torch.manual_seed(0)
    a = nn.Linear(3, 2)
    b = nn.Linear(3, 2)
    b.load_state_dict(a.state_dict())
    assert du.parameter_checksum(a) == du.parameter_checksum(b)
    with torch.no_grad():
        b.bias[0] = torch.nextafter(b.bias[0], torch.tensor(1e9))
    assert du.parameter_checksum(a)[1] != du.parameter_checksum(b)[1]
    total = sum(float(p.detach().double().sum()) for p in a.parameters())
    assert du.parameter_checksum(a)[0] == total


def test_exit_worker_flushes_and_skips_finalization():
    """exit_worker: the status given, buffered stdout and logging kept, atexit handlers (finalization) skipped."""
    script = ("import atexit, logging, sys\n"
              "from focusgs_warp.train import distributed as du\n"
              "atexit.register(lambda: print('finalized', flush=True))\n"
              "logging.basicConfig(stream=sys.stderr)\n"
              "print('buffered', end='')\n"
              "logging.getLogger('w').warning('logged')\n"
              "du.exit_worker(3)\n"
              "print('not reached')\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # stdout to a pipe: block-buffered
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, env=env)
    assert proc.returncode == 3, proc.stderr
    assert proc.stdout == "buffered"  # lost without the flush; no "finalized": atexit skipped
    assert "logged" in proc.stderr


def test_two_gloo_ranks_keep_identical_parameters(tmp_path):
    """torchrun with 2 CPU ranks: different data shards and dropout, identical parameters after training."""
    env = {k: v for k, v in os.environ.items() if k not in _TORCHRUN_VARS}
    env.update(OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes=1", "--nproc_per_node=2",
           "--master_addr=127.0.0.1", f"--master_port={_free_port()}", os.path.abspath(__file__),
           "--worker", str(tmp_path)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        output, _ = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        output, _ = proc.communicate()
        raise AssertionError(f"torchrun did not finish within 60 s:\n{output}")
    assert proc.returncode == 0, output
    ranks = [json.load(open(tmp_path / f"rank{r}.json")) for r in range(2)]
    assert ranks[0]["checksum"] == ranks[1]["checksum"]
    assert ranks[0]["checksum"] != ranks[0]["initial_checksum"]
    assert not set(ranks[0]["indices"]) & set(ranks[1]["indices"])  # DistributedSampler shards the data
    assert ranks[0]["mean_of_rank"] == ranks[1]["mean_of_rank"] == 0.5
    assert all(r["step"] == 4 for r in ranks)
    for r in range(2):
        assert f"[rank {r}/2] step 4 parameter checksum" in output
    ckpt = torch.load(tmp_path / "run" / "checkpoints" / "step_00000004.pt", weights_only=True)
    assert len(ckpt["rng"]) == 2 and not torch.equal(ckpt["rng"][0]["torch"], ckpt["rng"][1]["torch"])


def _worker(out_dir: str, device: str = "cpu") -> None:
    """One torchrun rank: 4 steps of the Trainer on a tiny dropout model, results to rank<r>.json.

    ``device`` "cuda" runs the same check with NCCL on one GPU per rank (by hand, not in CI).
    """
    from torch.utils.data import TensorDataset

    from focusgs_warp.train.trainer import Trainer
    from focusgs_warp.train.trainer_config import TrainerConfig

    info = du.setup_distributed(device)
    torch.manual_seed(100 + info.rank)  # different initial weights per rank: DDP must broadcast rank 0's
    model = nn.Sequential(nn.Linear(3, 8), nn.Dropout(0.3), nn.Linear(8, 1))
    data = TensorDataset(torch.arange(16), torch.linspace(-1, 1, 48).reshape(16, 3), torch.rand(16, 1))
    indices: list[int] = []

    def loss_fn(m, batch):
        idx, x, y = batch
        indices.extend(idx.tolist())
        return (m(x) - y).square().mean(), {}

    cfg = TrainerConfig(max_steps=4, batch_size=2, warmup_steps=1, lr=1e-2, log_every=2, checkpoint_every=0,
                        out_dir=os.path.join(out_dir, "run"), progress_bar=False, tensorboard=False, device=device)
    trainer = Trainer(model, data, loss_fn, cfg, dist_info=info)
    initial = du.all_gather_object(du.parameter_checksum(model))[0]  # rank 0's start = DDP's start
    result = trainer.fit()
    mean_of_rank = du.all_reduce_mean({"r": info.rank})["r"]
    with open(os.path.join(out_dir, f"rank{info.rank}.json"), "w") as f:
        json.dump({"checksum": list(result.checksum), "initial_checksum": list(initial), "indices": indices,
                   "mean_of_rank": mean_of_rank, "step": result.step}, f)
    du.barrier()
    du.cleanup()
    du.exit_worker(0)


if __name__ == "__main__" and sys.argv[1:2] == ["--worker"]:
    _worker(*sys.argv[2:4])
