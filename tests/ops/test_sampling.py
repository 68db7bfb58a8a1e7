"""sample_queries: exact count, points on segments, length-weighted choice, seeds, fallback, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from focusgs_warp.ops.lifting import RaySegments, lift_segments
from focusgs_warp.ops.sampling import draw_uniforms, sample_queries
from focusgs_warp.reference.ambiguity import sample_queries_reference

# Upper 0.1 % points of the chi-square distribution (scipy.stats.chi2.ppf(0.999, df)).
CHI2_999 = {4: 18.467, 9: 27.877}


def make_segments(p0, p1, device) -> RaySegments:
    """RaySegments from explicit endpoints (origins at p0, unit camera-z fields filled consistently)."""
    p0 = torch.as_tensor(p0, dtype=torch.float32, device=device)
    p1 = torch.as_tensor(p1, dtype=torch.float32, device=device)
    s = p0.shape[0]
    zeros = torch.zeros(s, device=device)
    idx = torch.arange(s, device=device)
    return RaySegments(p0=p0, p1=p1, origins=p0, dirs=p1 - p0, depth=zeros + 0.5, t_near=zeros, t_far=zeros + 1,
                       view_index=idx * 0, pixel_index=idx, image_size=(1, s))


def lifted(device, *, empty=False):
    """Segments of a small random scene (or an empty mask)."""
    g = torch.Generator().manual_seed(2)
    depth = torch.rand(2, 6, 8, generator=g) * 20 + 1
    mask = torch.zeros(2, 6, 8, dtype=torch.bool) if empty else torch.rand(2, 6, 8, generator=g) < 0.5
    Ks = torch.tensor([[10.0, 0, 4], [0, 10, 3], [0, 0, 1]]).repeat(2, 1, 1)
    viewmats = torch.eye(4).repeat(2, 1, 1)
    viewmats[1, :3, 3] = torch.tensor([1.0, -2.0, 0.5])
    return lift_segments(depth.to(device), mask.to(device), Ks.to(device), viewmats.to(device)), (depth, Ks, viewmats)


def test_exact_count_and_points_on_segments(device):
    """Exactly N_q points, each at p0 + t (p1 - p0) of its segment with t in [0, 1]."""
    seg, _ = lifted(device)
    out = sample_queries(seg, 5000, generator=torch.Generator().manual_seed(0))
    assert out.positions.shape == (5000, 3) and out.segment_index.shape == (5000,) and not out.used_fallback
    assert out.positions.device == seg.p0.device and out.segment_index.dtype == torch.int64
    i, t = out.segment_index, out.t.double()[:, None]
    assert bool((i >= 0).all()) and bool((i < seg.count).all()) and bool(((t >= 0) & (t <= 1)).all())
    expect = seg.p0.double()[i] + t * (seg.p1.double()[i] - seg.p0.double()[i])
    torch.testing.assert_close(out.positions.double(), expect, rtol=1e-5, atol=1e-4)
    assert torch.equal(out.view_index, seg.view_index[i])


def test_matches_reference_with_same_uniforms(device):
    """With the same uniforms the Warp binary search equals torch.searchsorted on the float64 CDF."""
    seg, _ = lifted(device)
    out = sample_queries(seg, 3000, generator=torch.Generator().manual_seed(4))
    u_seg, u_pos = draw_uniforms(3000, torch.Generator().manual_seed(4))
    positions, idx = sample_queries_reference(seg.p0.cpu(), seg.p1.cpu(), u_seg, u_pos)
    assert torch.equal(out.segment_index.cpu(), idx)
    torch.testing.assert_close(out.positions.cpu().double(), positions, rtol=1e-5, atol=1e-4)


def test_choice_frequencies_follow_length(device):
    """Segment counts pass a chi-square test against length weights, and t is uniform (fixed seed)."""
    lengths = np.array([1.0, 2.0, 3.0, 4.0, 10.0])
    p0 = np.zeros((5, 3))
    p1 = np.stack([lengths * 0.6, np.zeros(5), lengths * 0.8], 1)  # world length = lengths
    seg = make_segments(p0, p1, device)
    n = 40000
    out = sample_queries(seg, n, generator=torch.Generator().manual_seed(123))
    counts = np.bincount(out.segment_index.cpu().numpy(), minlength=5)
    expected = n * lengths / lengths.sum()
    assert ((counts - expected) ** 2 / expected).sum() < CHI2_999[4]
    t_counts = np.histogram(out.t.cpu().numpy(), bins=10, range=(0.0, 1.0))[0]
    assert ((t_counts - n / 10) ** 2 / (n / 10)).sum() < CHI2_999[9]
    # a grossly wrong weighting (uniform over segments) must fail the same test
    uniform = np.full(5, n / 5)
    assert ((counts - uniform) ** 2 / uniform).sum() > CHI2_999[4]


def test_pixel_weighting_is_uniform_over_segments(device):
    """weighting="pixel": counts follow equal weights (chi-square), not lengths; same as the reference."""
    lengths = np.array([1.0, 2.0, 3.0, 4.0, 10.0])
    p0 = np.zeros((5, 3))
    p1 = np.stack([lengths * 0.6, np.zeros(5), lengths * 0.8], 1)
    seg = make_segments(p0, p1, device)
    n = 40000
    out = sample_queries(seg, n, generator=torch.Generator().manual_seed(5), weighting="pixel")
    counts = np.bincount(out.segment_index.cpu().numpy(), minlength=5)
    uniform = np.full(5, n / 5)
    assert ((counts - uniform) ** 2 / uniform).sum() < CHI2_999[4]
    by_length = n * lengths / lengths.sum()
    assert ((counts - by_length) ** 2 / by_length).sum() > CHI2_999[4]
    u_seg, u_pos = draw_uniforms(n, torch.Generator().manual_seed(5))
    positions, idx = sample_queries_reference(seg.p0.cpu(), seg.p1.cpu(), u_seg, u_pos, weighting="pixel")
    assert torch.equal(out.segment_index.cpu(), idx)
    torch.testing.assert_close(out.positions.cpu().double(), positions, rtol=1e-5, atol=1e-4)


def test_bad_weighting_names_the_argument():
    seg, _ = lifted("cpu")
    with pytest.raises(ValueError, match="weighting"):
        sample_queries(seg, 10, weighting="area")


def test_reproducible_from_seed(device):
    """One seed gives identical queries, another seed different ones, and the CPU computation from that seed."""
    seg, _ = lifted(device)
    a = sample_queries(seg, 2000, generator=torch.Generator().manual_seed(9))
    b = sample_queries(seg, 2000, generator=torch.Generator().manual_seed(9))
    c = sample_queries(seg, 2000, generator=torch.Generator().manual_seed(10))
    assert torch.equal(a.positions, b.positions) and torch.equal(a.segment_index, b.segment_index)
    assert not torch.equal(a.segment_index, c.segment_index)
    # the draws come from the CPU generator whatever the device: equal to a CPU computation with that seed
    u_seg, u_pos = draw_uniforms(2000, torch.Generator().manual_seed(9))
    positions, idx = sample_queries_reference(seg.p0.cpu(), seg.p1.cpu(), u_seg, u_pos)
    assert torch.equal(a.segment_index.cpu(), idx)
    torch.testing.assert_close(a.positions.cpu().double(), positions, rtol=1e-5, atol=1e-4)


def test_empty_mask_fallback(device):
    """An empty mask samples the fallback (evaluated lazily), reported in used_fallback."""
    empty, (depth, Ks, viewmats) = lifted(device, empty=True)
    assert empty.count == 0
    calls = []

    def fallback():
        calls.append(1)
        ones = torch.ones(depth.shape, dtype=torch.bool, device=device)
        return lift_segments(depth.to(device), ones, Ks.to(device), viewmats.to(device))

    out = sample_queries(empty, 100, generator=torch.Generator().manual_seed(0), fallback=fallback)
    assert out.used_fallback and calls == [1] and out.positions.shape == (100, 3)
    assert out.segments.count == depth.numel()
    full, _ = lifted(device)
    not_used = sample_queries(full, 10, fallback=fallback)
    assert not not_used.used_fallback and calls == [1]
    with pytest.raises(ValueError, match="fallback"):
        sample_queries(empty, 10)
    with pytest.raises(ValueError, match="fallback"):
        sample_queries(empty, 10, fallback=empty)


def test_bad_input(device):
    """Bad counts, generators and segment types raise naming the argument."""
    seg, _ = lifted(device)
    with pytest.raises(ValueError, match="n_queries"):
        sample_queries(seg, 0)
    with pytest.raises(TypeError, match="n_queries"):
        sample_queries(seg, 10.0)
    with pytest.raises(TypeError, match="generator"):
        sample_queries(seg, 10, generator=3)
    with pytest.raises(TypeError, match="segments"):
        sample_queries(seg.p0, 10)
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="generator"):
            sample_queries(seg, 10, generator=torch.Generator(device="cuda"))


@pytest.mark.parametrize("weighting,draw,reads", [("length", "cdf", 1), ("pixel", "cdf", 1), ("length", "race", 2),
                                                  ("pixel", "race", 1)])
def test_host_reads_per_call(weighting, draw, reads):
    """The cdf draw reads one device value back (the total length, or the finiteness of the lengths when the
    total is the segment count known on the host); the race reads whether a segment ran out of candidates beside
    that check, and the length weighting reads its total and its candidate count first. A read is a CUDA sync."""
    from focusgs_warp.bench.roofline import Counter, counting

    seg, _ = lifted("cpu")
    opts = dict(generator=torch.Generator().manual_seed(0), weighting=weighting, draw=draw)
    sample_queries(seg, 64, **opts)  # Warp compiles
    with Counter() as counter, counting(counter):
        sample_queries(seg, 64, **opts)
    assert sum(counter.syncs.values()) == reads, dict(counter.sync_names)


def _weighted_segments(device):
    lengths = np.array([1.0, 2.0, 3.0, 4.0, 10.0])
    p0 = np.zeros((5, 3))
    p1 = np.stack([lengths * 0.6, np.zeros(5), lengths * 0.8], 1)  # world length = lengths
    return make_segments(p0, p1, device), lengths


def _warp_cpu_available() -> bool:
    import warp as wp

    return wp.is_cpu_available()


@pytest.mark.parametrize("weighting", ["length", "pixel"])
def test_race_follows_the_weights_with_uniform_positions(device, weighting):
    """draw="race": exactly N_q points on their segments; counts pass a chi-square test against the weighting's
    probabilities and fail it against the other's; t is uniform (fixed seed)."""
    seg, lengths = _weighted_segments(device)
    n = 40000
    out = sample_queries(seg, n, generator=torch.Generator().manual_seed(11), weighting=weighting, draw="race")
    assert out.positions.shape == (n, 3) and out.segment_index.dtype == torch.int64 and out.t.shape == (n,)
    i, t = out.segment_index, out.t.double()[:, None]
    expect = seg.p0.double()[i] + t * (seg.p1.double()[i] - seg.p0.double()[i])
    torch.testing.assert_close(out.positions.double(), expect, rtol=1e-5, atol=1e-4)
    counts = np.bincount(i.cpu().numpy(), minlength=5)
    by_length, uniform = n * lengths / lengths.sum(), np.full(5, n / 5)
    right, wrong = (by_length, uniform) if weighting == "length" else (uniform, by_length)
    assert ((counts - right) ** 2 / right).sum() < CHI2_999[4]
    assert ((counts - wrong) ** 2 / wrong).sum() > CHI2_999[4]
    t_counts = np.histogram(out.t.cpu().numpy(), bins=10, range=(0.0, 1.0))[0]
    assert ((t_counts - n / 10) ** 2 / (n / 10)).sum() < CHI2_999[9]
    # The same hashes on every device; arrival times to float64 rounding of log. The CPU reference needs Warp's CPU
    # compiler, which the GPU machines' staged Warp lacks (2026-12-21: both CUDA cases failed on it, not on a draw).
    if device.type == "cuda" and _warp_cpu_available():
        ref = sample_queries(make_segments(seg.p0.cpu(), seg.p1.cpu(), "cpu"), n, weighting=weighting, draw="race",
                             generator=torch.Generator().manual_seed(11))
        assert torch.equal(out.segment_index.cpu(), ref.segment_index)
        torch.testing.assert_close(out.positions.cpu(), ref.positions)


def test_race_is_reproducible_from_seed_and_matches_the_reference(device):
    """One seed, one draw; another seed, another. The queries are the N_q earliest of the numpy twin's candidates
    (seed: one draw of the generator), in arrival order."""
    from focusgs_warp.ops.sampling import race_counts
    from focusgs_warp.reference.ambiguity import race_candidates_reference

    seg, _ = lifted(device)
    a, b, c = (sample_queries(seg, 2000, generator=torch.Generator().manual_seed(s), draw="race") for s in (9, 9, 10))
    assert torch.equal(a.positions, b.positions) and torch.equal(a.segment_index, b.segment_index)
    assert not torch.equal(a.segment_index, c.segment_index)
    seed = int(torch.randint(0, 2**31 - 1, (1,), generator=torch.Generator().manual_seed(9)))
    lengths = seg.lengths().cpu()
    keys = (seg.view_index * (seg.image_size[0] * seg.image_size[1]) + seg.pixel_index).cpu()
    ref = race_candidates_reference(keys.numpy(), lengths.numpy(), race_counts(2000 * lengths / lengths.sum()).numpy(),
                                    seed)  # weighting "length", the default
    first = np.argsort(ref["times"], kind="stable")[:2000]
    assert np.array_equal(a.segment_index.cpu().numpy(), ref["segment"][first])
    assert np.array_equal(a.t.cpu().numpy(), ref["t"][first])


def _drop(seg: RaySegments, rows: torch.Tensor) -> RaySegments:
    keep = torch.ones(seg.count, dtype=torch.bool, device=seg.p0.device)
    keep[rows] = False
    fields = ("p0", "p1", "origins", "dirs", "depth", "t_near", "t_far", "view_index", "pixel_index")
    return RaySegments(**{f: getattr(seg, f)[keep] for f in fields}, image_size=seg.image_size)


@pytest.mark.parametrize("weighting", ["length", "pixel"])
def test_race_moves_few_queries_when_the_mask_changes_a_little(weighting):
    """1 % of the segments (scattered) leave the mask: the race keeps about 99 % of the queries (all but those
    segments' own and a few at the N_q-th arrival), the cdf draw under half (every later query's CDF position
    shifts by the segments dropped before it)."""
    g = torch.Generator().manual_seed(6)
    depth = torch.rand(2, 24, 32, generator=g) * 20 + 1
    mask = torch.rand(2, 24, 32, generator=g) < 0.5
    Ks = torch.tensor([[30.0, 0, 16], [0, 30, 12], [0, 0, 1]]).repeat(2, 1, 1)
    seg = lift_segments(depth, mask, Ks, torch.eye(4).repeat(2, 1, 1))
    fewer = _drop(seg, torch.randperm(seg.count, generator=g)[:seg.count // 100])
    n = 4000

    def queries(s, draw):
        out = sample_queries(s, n, generator=torch.Generator().manual_seed(3), weighting=weighting, draw=draw)
        i = out.segment_index
        return set(zip((s.view_index[i] * 10**6 + s.pixel_index[i]).tolist(), out.t.tolist()))

    kept = {draw: len(queries(seg, draw) & queries(fewer, draw)) / n for draw in ("race", "cdf")}
    assert kept["race"] > 0.97, kept
    assert kept["cdf"] < 0.5, kept


def test_race_chooses_with_replacement():
    """N_q independent choices, as the cdf draw makes: with N_q = S / 2 (pixel weighting) the number of distinct
    segments hit is S (1 - (1 - 1/S)^N_q) on average, not N_q (the race must not choose without replacement)."""
    seg = make_segments(torch.zeros(2000, 3), torch.ones(2000, 3), "cpu")
    n = 1000
    hit = [sample_queries(seg, n, generator=torch.Generator().manual_seed(s), weighting="pixel",
                          draw="race").segment_index.unique().numel() for s in range(5)]
    expected = 2000 * (1 - (1 - 1 / 2000) ** n)  # 787; the standard deviation of one draw is about 9
    assert abs(np.mean(hit) - expected) < 15, (hit, expected)


def test_race_out_of_candidates_repeats_to_the_same_draw(monkeypatch):
    """With no margin most segments run out of candidates; the repeats with twice as many give exactly the draw
    that enough candidates give (a segment's arrivals do not depend on how many are made)."""
    from focusgs_warp.ops import sampling

    seg, _ = lifted("cpu")
    for weighting in ("pixel", "length"):
        opts = dict(generator=torch.Generator().manual_seed(5), weighting=weighting, draw="race")
        want = sample_queries(seg, 3000, **opts)
        opts["generator"] = torch.Generator().manual_seed(5)
        monkeypatch.setattr(sampling, "RACE_MARGIN", 0.0)
        got = sample_queries(seg, 3000, **opts)
        monkeypatch.undo()
        assert torch.equal(got.segment_index, want.segment_index) and torch.equal(got.positions, want.positions)


def test_bad_draw_names_the_argument():
    seg, _ = lifted("cpu")
    with pytest.raises(ValueError, match=r"draw: expected one of \('cdf', 'race'\), got 'poisson'"):
        sample_queries(seg, 10, draw="poisson")
