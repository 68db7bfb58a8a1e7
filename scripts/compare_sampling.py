"""Side by side on one machine: the FocusGS completion with different multi-view samplers, interleaved runs, medians.

    python scripts/compare_sampling.py --scale cpu --device cpu --repeats 5 [--variants torch,warp,dense]

Variants: ``torch`` (the pair-sparse ``sample_multiview``, config ``sampler: torch``), ``warp`` (the fused Warp op,
``sampler: warp``, same weights) and ``dense`` (the read ``sample_multiview`` replaced: every view, a permuted
einsum). Per variant: the completion stage of an inference reconstruction (synchronised around the stage, like
``focusgs bench model``), the whole reconstruction, and the reconstruction forward + backward in train mode (of the
completion means' sum). Ratios are against the first variant. Besides wall time the script reports this process's
CPU time (all its threads) for each, which other load on the machine disturbs less than the wall clock.
"""

import argparse
import contextlib
import os
import statistics
import sys
import tempfile
import time

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from focusgs_warp.bench.model import model_config, synthetic_sample  # noqa: E402
from focusgs_warp.bench.timing import StageTimer, synchronize  # noqa: E402
from focusgs_warp.model import deformable_attention as da  # noqa: E402
from focusgs_warp.model.focusgs import FocusGS  # noqa: E402
from focusgs_warp.report import device_name  # noqa: E402

SPARSE = da.sample_multiview
VARIANTS = ("torch", "warp", "dense")


def dense(feature_maps, uvn, weights):
    """The earlier implementation (every view read, one einsum per level)."""
    Q, V, L, P, G = weights.shape
    grid = (2.0 * uvn - 1.0).clamp(-2.0, 2.0)
    out, C = None, feature_maps[0].shape[1]
    for level, fmap in enumerate(feature_maps):
        sampled = F.grid_sample(fmap, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        part = torch.einsum("vgcqp,qvpg->qgc", sampled.reshape(V, G, C // G, Q, P), weights[:, :, level])
        out = part if out is None else out + part
    return out.reshape(Q, C)


@contextlib.contextmanager
def variant(name):
    """The torch sampler replaced by the dense read while ``name`` is "dense"."""
    da.sample_multiview = dense if name == "dense" else SPARSE
    try:
        yield
    finally:
        da.sample_multiview = SPARSE


class CpuStageTimer(StageTimer):
    """StageTimer that records this process's CPU time [ms] per stage too (``cpu_times``)."""

    def __init__(self, device) -> None:
        super().__init__(device)
        self.cpu_times = {}

    @contextlib.contextmanager
    def __call__(self, name: str):
        c0 = time.process_time()
        with super().__call__(name):
            yield
        self.cpu_times[name] = (time.process_time() - c0) * 1e3


def run_once(model, sample, device, mode, timer):
    """(wall ms, CPU ms) of one reconstruction ("fwd", stages timed by ``timer``) or forward + backward."""
    model.train(mode == "fwd+bwd")
    gen = torch.Generator().manual_seed(0)
    synchronize(device)
    t0, c0 = time.perf_counter(), time.process_time()
    with torch.set_grad_enabled(mode == "fwd+bwd"):
        recon = model(sample, generator=gen, stage=timer if mode == "fwd" else None)
        if mode == "fwd+bwd":
            recon.completion.means.sum().backward()
    synchronize(device)
    return (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--scale", default="cpu")
    p.add_argument("--device", default="cpu")
    p.add_argument("--resolution", default="112x200")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--variants", default="torch,warp,dense", help=f"comma-separated of {', '.join(VARIANTS)}")
    a = p.parse_args()
    names = [n.strip() for n in a.variants.split(",") if n.strip()]
    if not names or set(names) - set(VARIANTS):
        p.error(f"--variants: expected a comma-separated list of {', '.join(VARIANTS)}, got {a.variants!r}")
    h, w = (int(x) for x in a.resolution.split("x"))
    models = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            sampler = "warp" if name == "warp" else "torch"
            torch.manual_seed(0)  # same initial weights for every variant
            cfg = model_config("focusgs", a.scale, h, w, [f"completion.attention.sampler={sampler}"], tmp)
            models[name] = FocusGS(cfg).to(a.device)
    sample = synthetic_sample(h, w, device=a.device)
    cols = ("completion", "fwd", "fwd+bwd")
    times = {(n, m, clock): [] for n in names for m in cols for clock in ("wall", "cpu")}
    for i in range(a.repeats + 1):  # the first round warms up (Warp compiles, allocator)
        for name in names:
            with variant(name):
                for mode in ("fwd", "fwd+bwd"):
                    timer = CpuStageTimer(a.device)
                    wall, cpu = run_once(models[name], sample, a.device, mode, timer)
                    if i:
                        times[(name, mode, "wall")].append(wall)
                        times[(name, mode, "cpu")].append(cpu)
                        if mode == "fwd":
                            times[(name, "completion", "wall")].append(timer.times["completion"][0])
                            times[(name, "completion", "cpu")].append(timer.cpu_times["completion"])
    print(f"FocusGS {a.scale} preset at {h}x{w} on {device_name(a.device)} ({torch.get_num_threads()} torch threads), "
          f"interleaved, medians of {a.repeats}; load average at the end {os.getloadavg()[0]:.1f}")
    print("| variant | clock | completion stage (inference) ms | reconstruction fwd ms | fwd+bwd ms |")
    print("|---|---|---|---|---|")
    for clock in ("wall", "cpu"):
        base = {m: statistics.median(times[(names[0], m, clock)]) for m in cols}
        for name in names:
            cells = []
            for m in cols:
                med = statistics.median(times[(name, m, clock)])
                cells.append(f"{med:.1f} ({med / base[m]:.2f}x)")
            print(f"| {name} | {clock} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
