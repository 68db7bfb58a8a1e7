"""Profile one reconstruction of a row on CUDA: top kernels by CUDA time (for the completion-cost work).

    python scripts/gpu/profile_model.py --row focusgs --precision bf16 --out $OUT/profile_focusgs_bf16.txt
"""

import argparse
import os
import sys
import tempfile

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))

from focusgs_warp.bench.model import _infer_once, model_config, synthetic_sample  # noqa: E402
from focusgs_warp.model.focusgs import FocusGS  # noqa: E402
from focusgs_warp.precision import configure  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--row", default="focusgs")
p.add_argument("--precision", default="bf16")
p.add_argument("--set", dest="overrides", action="append", default=[])
p.add_argument("--out", required=True)
a = p.parse_args()
configure(a.precision)
with tempfile.TemporaryDirectory() as tmp:
    cfg = model_config(a.row, "paper", 224, 400, a.overrides, tmp)
    model = FocusGS(cfg).cuda().eval()
sample = synthetic_sample(224, 400, device="cuda")
for _ in range(3):
    _infer_once(model, sample, a.precision)
torch.cuda.synchronize()
with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CUDA, torch.profiler.ProfilerActivity.CPU],
                            record_shapes=False) as prof:
    with torch.profiler.record_function("reconstruct+render"):
        _infer_once(model, sample, a.precision)
    torch.cuda.synchronize()
text = prof.key_averages().table(sort_by="cuda_time_total", row_limit=40)
with open(a.out, "w") as f:
    f.write(text)
print(text[:6000])
