"""Training throughput of the paper FocusGS config on synthetic 224x400 samples (1 GPU, or N under torchrun).

    python scripts/train_throughput.py --steps 20                           # one GPU
    torchrun --nproc_per_node 2 scripts/train_throughput.py --steps 20      # DDP over 2 GPUs (NCCL)
    python scripts/train_throughput.py --steps 20 --amp --tag amp           # float16 autocast (trainer.amp)
    python scripts/train_throughput.py --tag ckpt model.pixel.grad_checkpointing=true   # dotted overrides

Prints (and writes to $OUT/train_throughput[_TAG].json) steps, median it/s after 3 steps, peak memory.
"""
import argparse
import dataclasses
import json
import os
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from focusgs_warp.bench.model import synthetic_sample
from focusgs_warp.configs import SCALES
from focusgs_warp.model.focusgs import FocusGS
from focusgs_warp.presets import run_preset
from focusgs_warp.report import write_json
from focusgs_warp.train.cli_train import make_loss_fn
from focusgs_warp.train.losses import FocusGSLoss, LossConfig
from focusgs_warp.train.objective import Objective
from focusgs_warp.train.distributed import cleanup, setup_distributed
from focusgs_warp.train.trainer import Trainer

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--steps", type=int, default=20)
parser.add_argument("--scale", default="paper", choices=SCALES)
parser.add_argument("--amp", action="store_true", help="trainer.amp: float16 autocast + GradScaler (CUDA)")
parser.add_argument("--tag", default="", help="suffix of the JSON file name")
parser.add_argument("overrides", nargs="*", help="dotted key=value overrides of the run config")
args = parser.parse_args()
steps, scale, amp = args.steps, args.scale, args.amp
out = os.environ.get("OUT", ".")
info = setup_distributed("auto")
cfg = run_preset("focusgs", scale, args.overrides)
height, width = cfg.data.resolution
run_dir = os.path.join(os.environ.get("TMPDIR", "/tmp"), f"train_throughput_{os.getpid() if info.rank == 0 else 'r'}")
tcfg = dataclasses.replace(cfg.trainer, max_steps=steps, warmup_steps=2, out_dir=run_dir, progress_bar=False,
                           tensorboard=False, preview_every=0, checkpoint_every=0, log_every=1, amp=amp)
data = [synthetic_sample(height, width, device="cpu", seed=i) for i in range(4 * info.world_size)]
objective = Objective(FocusGSLoss(LossConfig(lambda_lpips=0.0, lambda_comp_lpips=0.0)).to(info.device))
cuda = info.device.type == "cuda"
if cuda:
    torch.cuda.reset_peak_memory_stats(info.device)
t0 = time.perf_counter()
res = Trainer(FocusGS(cfg.model), data, make_loss_fn(objective), tcfg, collate_fn=list, dist_info=info).fit()
wall = time.perf_counter() - t0
if info.rank == 0:
    rows = [json.loads(line) for line in open(os.path.join(run_dir, "metrics.jsonl"))]
    ips = sorted([r["train/it_per_s"] for r in rows if "train/it_per_s" in r][3:]) or [None]  # first 3 steps dropped
    per_step = tcfg.batch_size * info.world_size
    summary = {"device": torch.cuda.get_device_name(info.device) if cuda else "cpu", "world_size": info.world_size,
               "scale": scale, "amp": amp, "overrides": args.overrides, "steps": res.step, "wall_s": wall, "median_it_per_s_after_3": ips[len(ips) // 2],
               "samples_per_s": None if ips[0] is None else ips[len(ips) // 2] * per_step,
               "peak_memory_gib_rank0": torch.cuda.max_memory_allocated(info.device) / 2**30 if cuda else None,
               "loss_first": rows[0]["train/loss"], "loss_last": rows[-1]["train/loss"]}
    print(json.dumps(summary, indent=1))
    write_json(os.path.join(out, f"train_throughput{'_' + args.tag if args.tag else ''}.json"), summary, indent=1)
cleanup()
