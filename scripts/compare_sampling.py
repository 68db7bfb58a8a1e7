"""Side by side on one machine: the completion stage with the pair-sparse ``sample_multiview`` vs the dense
read it replaced (every view, a permuted einsum), interleaved runs, medians; forward and forward+backward.

    python scripts/compare_sampling.py --scale cpu --device cpu --repeats 5
"""

import argparse
import os
import statistics
import sys
import tempfile
import time

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from focusgs_warp.bench.timing import synchronize  # noqa: E402

from focusgs_warp.report import device_name  # noqa: E402
from focusgs_warp.bench.model import model_config, synthetic_sample  # noqa: E402
from focusgs_warp.model import deformable_attention as da  # noqa: E402
from focusgs_warp.model.focusgs import FocusGS  # noqa: E402

SPARSE = da.sample_multiview


def dense(feature_maps, uvn, weights):
    """The previous implementation (every view read, one einsum per level)."""
    Q, V, L, P, G = weights.shape
    grid = (2.0 * uvn - 1.0).clamp(-2.0, 2.0)
    out, C = None, feature_maps[0].shape[1]
    for level, fmap in enumerate(feature_maps):
        sampled = F.grid_sample(fmap, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        part = torch.einsum("vgcqp,qvpg->qgc", sampled.reshape(V, G, C // G, Q, P), weights[:, :, level])
        out = part if out is None else out + part
    return out.reshape(Q, C)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--scale", default="cpu")
    p.add_argument("--device", default="cpu")
    p.add_argument("--resolution", default="112x200")
    p.add_argument("--repeats", type=int, default=5)
    a = p.parse_args()
    h, w = (int(x) for x in a.resolution.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        model = FocusGS(model_config("focusgs", a.scale, h, w, [], tmp)).to(a.device)
    sample = synthetic_sample(h, w, device=a.device)
    times = {("sparse", "fwd"): [], ("dense", "fwd"): [], ("sparse", "fwd+bwd"): [], ("dense", "fwd+bwd"): []}
    for i in range(a.repeats + 1):
        for name, fn in (("sparse", SPARSE), ("dense", dense)):
            da.sample_multiview = fn
            for mode in ("fwd", "fwd+bwd"):
                model.train(mode != "fwd")
                gen = torch.Generator().manual_seed(0)
                synchronize(a.device)
                t0 = time.perf_counter()
                with torch.set_grad_enabled(mode != "fwd"):
                    recon = model(sample, generator=gen, stage=None)
                    if mode != "fwd":
                        recon.completion.means.sum().backward()
                synchronize(a.device)
                if i:
                    times[(name, mode)].append((time.perf_counter() - t0) * 1e3)
    da.sample_multiview = SPARSE
    print(f"FocusGS {a.scale} preset at {h}x{w} on {device_name(a.device)}, whole reconstruction, medians of {a.repeats}")
    for mode in ("fwd", "fwd+bwd"):
        s, d = (statistics.median(times[(n, mode)]) for n in ("sparse", "dense"))
        print(f"{mode:8s} sparse {s:9.1f} ms   dense {d:9.1f} ms   ratio {s / d:.2f}")


if __name__ == "__main__":
    main()
