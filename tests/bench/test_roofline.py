"""focusgs_warp.bench.roofline: FLOPs, exponentials and bytes of dispatched operators, against hand arithmetic."""

import pytest
import torch
import torch.nn.functional as F

from focusgs_warp.bench import roofline as mod

# round peak rates, so which resource bounds an operator is decided by the arithmetic below, not by a card
CARD = dict(bf16=1e12, tf32=1e11, fp32=1e10, exp=1e9, bytes=1e9)


def _run(fn, *, tf32=False):
    counter = mod.Counter(CARD, tf32=tf32)
    with counter, counter.at("x"):
        fn()
    return counter


def test_a_matmul_counts_its_flops_and_its_three_tensors():
    a, b = torch.randn(64, 32), torch.randn(32, 16)
    c = _run(lambda: torch.mm(a, b))
    flops, moved = 2 * 64 * 32 * 16, (64 * 32 + 32 * 16 + 64 * 16) * 4
    cost = c.cost["x"]
    assert cost["flops"] == flops and cost["bytes"] == moved and cost["exps"] == 0
    # fp32 without TF32: 65,536 FLOP / 1e10 = 6.6 us against 14,336 B / 1e9 = 14.3 us -> memory-bound
    assert cost["s"] == pytest.approx(moved / CARD["bytes"]) and cost["s_memory"] == cost["s"]
    assert c.op_seconds["x"]["mm"] == pytest.approx(moved / CARD["bytes"])
    assert c.ops["x"] == 1


def test_the_peak_follows_the_dtype_and_tf32():
    a, b = torch.randn(256, 256), torch.randn(256, 256)
    flops = 2 * 256 ** 3
    fp32 = _run(lambda: torch.mm(a, b)).cost["x"]
    assert fp32["s"] == pytest.approx(flops / CARD["fp32"]) and fp32["s_compute"] == fp32["s"]
    tf32 = _run(lambda: torch.mm(a, b), tf32=True).cost["x"]
    assert tf32["s"] == pytest.approx(max(flops / CARD["tf32"], 3 * 256 * 256 * 4 / CARD["bytes"]))
    ab, bb = a.bfloat16(), b.bfloat16()
    bf16 = _run(lambda: torch.mm(ab, bb)).cost["x"]
    assert bf16["bytes"] == 3 * 256 * 256 * 2
    assert bf16["s"] == pytest.approx(max(flops / CARD["bf16"], bf16["bytes"] / CARD["bytes"]))


def test_fused_attention_counts_both_matmuls_and_one_exponential_per_score():
    q = torch.randn(1, 2, 64, 8, requires_grad=True)
    k = torch.randn(1, 2, 48, 8, requires_grad=True)
    v = torch.randn(1, 2, 48, 8, requires_grad=True)  # CPU's flash kernel wants the value width of the keys
    counter = mod.Counter(CARD)
    with counter:
        with counter.at("fwd"):
            out = F.scaled_dot_product_attention(q, k, v)
        with counter.at("bwd"):
            out.backward(torch.ones_like(out))
    names = set(counter.op_seconds["fwd"])
    assert any("scaled_dot_product" in n for n in names), names  # the fused kernel, not matmul + softmax
    scores = 1 * 2 * 64 * 48
    assert counter.cost["fwd"]["flops"] == 2 * scores * (8 + 8)
    assert counter.cost["fwd"]["exps"] == scores
    assert counter.cost["bwd"]["flops"] == pytest.approx(2.5 * 2 * scores * (8 + 8))
    assert counter.cost["bwd"]["exps"] == scores


def test_a_gather_reads_what_it_writes_not_its_whole_source():
    src, idx = torch.randn(10_000, 8), torch.tensor([3, 70, 9_000])
    cost = _run(lambda: torch.index_select(src, 0, idx)).cost["x"]
    assert cost["bytes"] == 2 * 3 * 8 * 4 + 3 * 8  # written, read again from the source, the int64 indices
    added = _run(lambda: src + 1.0).cost["x"]
    assert added["bytes"] == 2 * 10_000 * 8 * 4  # an elementwise operator reads and writes the whole tensor


def test_views_and_allocations_move_nothing():
    x = torch.randn(100, 100)
    c = _run(lambda: (x.view(-1), x.t(), torch.empty(1000, 1000), torch.zeros_like(x)))
    assert c.cost["x"]["bytes"] == 0 and c.cost["x"]["flops"] == 0
    assert c.ops["x"] == 2  # the two allocations reach the dispatcher as launches; the views do not


def test_without_a_card_only_the_counts_are_kept():
    counter, a = mod.Counter(), torch.randn(4, 4)
    with counter, counter.at("x"):
        torch.mm(a, a)
    assert counter.ops["x"] == 1 and not counter.cost


def test_a_warp_launch_counts_each_array_argument_once():
    import warp as wp

    wp.init()
    counter = mod.Counter(CARD)
    pts, out = wp.zeros(100, dtype=wp.vec3, device="cpu"), wp.zeros((10, 4), dtype=wp.float32, device="cpu")
    with counter.at("x"):
        counter.add_warp_launch([pts, 7, out, 0.5])  # scalars move nothing
    assert counter.cost["x"]["warp_bytes"] == 100 * 12 + 40 * 4
    assert counter.cost["x"]["s"] == pytest.approx((100 * 12 + 40 * 4) / CARD["bytes"])


def test_counting_sees_warp_launches_and_readbacks_and_restores_warp():
    import warp as wp

    wp.init()

    @wp.kernel
    def _double(x: wp.array(dtype=wp.float32), y: wp.array(dtype=wp.float32)):
        i = wp.tid()
        y[i] = 2.0 * x[i]

    x, y = wp.ones(64, dtype=wp.float32, device="cpu"), wp.zeros(64, dtype=wp.float32, device="cpu")
    launch, numpy, tolist = wp.launch, wp.array.numpy, torch.Tensor.tolist
    counter = mod.Counter(CARD)
    with mod.counting(counter), counter.at("k"):
        wp.launch(_double, dim=64, inputs=[x], outputs=[y], device="cpu")
        assert float(y.numpy()[3]) == 2.0
        assert torch.arange(3).tolist() == [0, 1, 2]  # a host read that dispatches no operator
    assert counter.warp["k"] == 1 and counter.syncs["k"] == 2
    assert dict(counter.sync_names["k"]) == {"wp.array.numpy": 1, "tolist": 1}
    assert counter.cost["k"]["warp_bytes"] == 2 * 64 * 4
    assert wp.launch is launch and wp.array.numpy is numpy and torch.Tensor.tolist is tolist


def test_card_for_device_names_what_it_needs():
    with pytest.raises(ValueError, match=r"--floor: auto needs a CUDA device, got cpu"):
        mod.card_for_device("cpu")


def test_the_summary_reports_the_floor_in_ms():
    a, b = torch.randn(256, 256), torch.randn(256, 256)
    counter = _run(lambda: torch.mm(a, b))
    s = mod.summary(counter)["x"]
    assert s["ops"] == 1 and s["roofline"]["ms"] == pytest.approx(2 * 256 ** 3 / CARD["fp32"] * 1e3)
    floor = s["roofline"]
    assert floor["ms_compute"] == floor["ms"] and floor["top_ops_ms"] == {"mm": floor["ms"]}

