"""Uncertainty-aware query sampling (paper "Uncertainty-Aware Query Sampling").

Exactly ``n_queries`` points on the union of segments, treated as a disjoint union (overlaps are not merged).
``weighting`` says how a segment is chosen; the point is then uniform on it:

- ``"length"`` (the paper's ``p ~ U(O_3d)``): probability ``length / total length``. Segment length grows with
  depth (``Delta = kappa_rel d + kappa_abs``), so far pixels get proportionally more queries.
- ``"pixel"``: every segment (= every lifted pixel) equally likely, so the budget follows the 2D mask.

Draws (``draw``), two realisations of the same distribution (N_q independent choices with those probabilities):

- ``"cdf"`` (this function's default; the model's ``ambiguity.query_draw`` defaults to ``"race"``): a float64
  CDF of the weights in the segments' (view, row, column) order (``torch.cumsum``, O(S)), then one Warp thread per
  query doing a binary search (O(N_q log S)) for its uniform. A segment more or less early in the order shifts the
  CDF under every later query, and neighbours in that order often lie across a depth edge (the mask is made of
  depth edges), so a small change of the mask moves most queries, by metres.
- ``"race"``: every segment runs a Poisson process of rate = its weight, seeded by its own (view, pixel) and the
  draw's seed (one Warp thread per segment, a few candidates each, :data:`RACE_MARGIN`); the N_q earliest
  arrivals over all segments are the queries (``torch.topk``), with uniform positions of their own. The labels of
  successive arrivals of independent Poisson processes are independent with probability rate / total rate, so
  the distribution is the ``cdf`` draw's. A segment's candidates do not depend on the other segments: a segment
  added to or removed from the mask changes only its own queries and the few around the N_q-th arrival.
  Queries come in arrival order. O(S log S) work, S * (N_q / S + ~6 sqrt(N_q / S) + 6) candidates.

Reproducibility: the ``cdf`` draw's ``2 * n_queries`` uniforms (float64) are always drawn on the CPU from
``generator`` (a CPU ``torch.Generator``; ``None`` uses torch's default CPU generator) and then moved to the
segments' device, so one seed gives the same draws on CPU and CUDA. The segment choices then agree except when a
draw falls within float64 rounding of a CDF boundary (CUDA's cumsum may round differently), and positions agree
to float32 rounding. The ``race`` draw takes one 31-bit seed from ``generator``; its uniforms are hashes of
(seed, view, pixel, index), the same on every device (arrival times agree to float64 rounding of ``log``).

Empty mask: when ``segments`` has no segment, ``fallback`` is used instead (a :class:`RaySegments`, or a
zero-argument callable returning one, evaluated only then, e.g.
``lambda: lift_segments(depth, torch.ones_like(mask), Ks, viewmats)`` = every valid pixel's segment). The result
says so in ``used_fallback``. With no usable fallback an empty input raises ValueError.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from focusgs_warp.checks import check_device_values, check_positive_int
from focusgs_warp.ops.lifting import RaySegments
from focusgs_warp.runtime import init, stream_scope, wp_view


WEIGHTINGS = ("length", "pixel")
"""How :func:`sample_queries` chooses a segment (module docstring)."""

DRAWS = ("cdf", "race")
"""How :func:`sample_queries` realises the choice (module docstring, "Draws")."""

RACE_MARGIN = 6.0
"""Candidates per segment in a ``race`` draw: ``ceil(lam + RACE_MARGIN (sqrt(lam) + 1))`` for ``lam`` expected
queries on it. A segment needs more with probability 1e-9 or less (the Poisson tail; 6e-11 at one expected query),
and then the draw is repeated with twice as many (the same result as with unlimited candidates)."""


@dataclass(frozen=True)
class QuerySamples:
    """Result of :func:`sample_queries`.

    Attributes:
        positions: ``[Q, 3]`` float32 world points, metres.
        segment_index: ``[Q]`` int64 row of ``segments`` each point lies on.
        t: ``[Q]`` float32 in [0, 1] (float32 rounding can reach 1): ``positions = p0 + t (p1 - p0)`` of that segment.
        segments: the :class:`RaySegments` actually sampled (the fallback's when ``used_fallback``).
        used_fallback: True when the input had no segment and ``fallback`` was sampled instead.
    """

    positions: torch.Tensor
    segment_index: torch.Tensor
    t: torch.Tensor
    segments: RaySegments
    used_fallback: bool

    @property
    def view_index(self) -> torch.Tensor:
        """``[Q]`` int64 source view of each query."""
        return self.segments.view_index[self.segment_index]


def _check_generator(generator):
    if generator is not None:
        if not isinstance(generator, torch.Generator):
            raise TypeError(f"generator: expected a torch.Generator or None, got {type(generator).__name__}")
        if generator.device.type != "cpu":
            raise ValueError(f"generator: expected a CPU generator (draws are made on the CPU so seeds "
                             f"reproduce across devices), got one on {generator.device}")
    return generator


def draw_uniforms(n_queries: int, generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(u_segment, u_position)``: two ``[n_queries]`` float64 CPU tensors in [0, 1) from ``generator``."""
    u = torch.rand(2, n_queries, dtype=torch.float64, generator=_check_generator(generator))
    return u[0], u[1]


def _resolve(segments, fallback) -> tuple[RaySegments, bool]:
    if not isinstance(segments, RaySegments):
        raise TypeError(f"segments: expected RaySegments, got {type(segments).__name__}")
    if segments.count > 0:
        return segments, False
    if fallback is None:
        raise ValueError("segments: no segment to sample (empty mask) and no fallback given; pass "
                         "fallback=RaySegments or a callable returning one (e.g. all valid pixels lifted)")
    if callable(fallback) and not isinstance(fallback, RaySegments):
        fallback = fallback()
    if not isinstance(fallback, RaySegments):
        raise TypeError(f"fallback: expected RaySegments or a callable returning it, got {type(fallback).__name__}")
    if fallback.count == 0:
        raise ValueError("fallback: has no segment either (no pixel with valid depth); nothing to sample")
    return fallback, True


def sample_queries(
    segments: RaySegments,
    n_queries: int,
    *,
    generator: torch.Generator | None = None,
    fallback: RaySegments | Callable[[], RaySegments] | None = None,
    weighting: str = "length",
    draw: str = "cdf",
) -> QuerySamples:
    """Draw exactly ``n_queries`` points uniformly over the union of ``segments`` (module docstring).

    Args:
        segments: from :func:`focusgs_warp.ops.lifting.lift_segments`.
        n_queries: N_q >= 1.
        generator: CPU ``torch.Generator`` (or None for torch's default CPU generator).
        fallback: sampled instead when ``segments`` is empty (RaySegments or a callable returning one).
        weighting: ``"length"`` (uniform over the union, the paper) or ``"pixel"`` (uniform over segments).
        draw: ``"cdf"`` (inverse CDF of the segments in their order) or ``"race"`` (keyed by each segment's view and
            pixel, so a segment more or less moves few queries); the same distribution (module docstring).

    Returns:
        :class:`QuerySamples` on the segments' device.
    """
    check_positive_int("n_queries", n_queries, minimum=1)
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting: expected one of {WEIGHTINGS}, got {weighting!r}")
    if draw not in DRAWS:
        raise ValueError(f"draw: expected one of {DRAWS}, got {draw!r}")
    if draw == "race":
        # one 31-bit seed from the CPU generator (a CPU tensor read through numpy: never a device read)
        seed = int(torch.randint(0, 2**31 - 1, (1,), generator=_check_generator(generator)).numpy()[0])
        source, used_fallback = _resolve(segments, fallback)
        return _race(source, n_queries, weighting, seed, used_fallback)
    u_segment, u_position = draw_uniforms(n_queries, generator)
    source, used_fallback = _resolve(segments, fallback)
    device = source.p0.device
    lengths = source.lengths()
    if weighting == "pixel":
        if not bool(torch.isfinite(lengths).all()):  # the one host read: the total is the count, known here
            raise ValueError("segments: every length must be finite")
        lengths = torch.ones_like(lengths)
    cdf = torch.cumsum(lengths, 0)
    total = float(lengths.numel()) if weighting == "pixel" else float(cdf[-1])  # "length": the one host read
    if not math.isfinite(total) or total <= 0.0:
        raise ValueError(f"segments: total length must be finite and > 0, got {total}")
    positions = torch.empty(n_queries, 3, dtype=torch.float32, device=device)
    segment_index = torch.empty(n_queries, dtype=torch.int32, device=device)
    t = torch.empty(n_queries, dtype=torch.float32, device=device)
    init()
    import warp as wp

    from focusgs_warp.kernels import lifting as k

    u_segment, u_position = u_segment.to(device), u_position.to(device)
    p0, p1 = source.p0.contiguous(), source.p1.contiguous()
    with stream_scope(device):
        k.lift_sample_launch(wp_view(cdf), wp_view(p0, wp.vec3), wp_view(p1, wp.vec3), wp_view(u_segment),
                             wp_view(u_position), wp_view(positions, wp.vec3), wp_view(segment_index), wp_view(t))
    return QuerySamples(positions=positions, segment_index=segment_index.long(), t=t, segments=source,
                        used_fallback=used_fallback)


def race_counts(expected: torch.Tensor) -> torch.Tensor:
    """Candidates per segment [S] int64 for ``expected`` [S] queries on each (see :data:`RACE_MARGIN`)."""
    return torch.ceil(expected + RACE_MARGIN * (expected.sqrt() + 1.0)).long()


def _race(source: RaySegments, n_queries: int, weighting: str, seed: int, used_fallback: bool) -> QuerySamples:
    """The ``race`` draw: every segment runs a Poisson process of rate = its weight (1 or its length), keyed by
    ``(seed, view, pixel)``; the ``n_queries`` earliest arrivals over all segments are the queries."""
    device = source.p0.device
    S = source.count
    H, W = source.image_size
    keys = (source.view_index * (H * W) + source.pixel_index).contiguous()
    lengths = source.lengths()
    checks = []
    if weighting == "pixel":  # the same count for every segment, known here
        checks.append((torch.isfinite(lengths).all(), "segments: every length must be finite"))
        rates = torch.ones_like(lengths)
        # a CPU tensor read through numpy: never a device read
        per_segment = int(race_counts(torch.tensor([n_queries / S], dtype=torch.float64)).numpy()[0])
        counts, n_candidates = torch.full((S,), per_segment, dtype=torch.int64, device=device), S * per_segment
    else:
        rates = lengths
        total = lengths.sum()
        counts = race_counts(n_queries * lengths / total)
        total, n_candidates = torch.stack([total, counts.sum().double()]).tolist()  # this weighting's first read
        if not math.isfinite(total) or total <= 0.0:
            raise ValueError(f"segments: total length must be finite and > 0, got {total}")
        n_candidates = int(n_candidates)
    init()
    from focusgs_warp.kernels import lifting as k

    for _ in range(8):  # a segment out of candidates (probability <= 1e-9 per segment) repeats with twice as many
        if n_candidates >= 2**31:
            raise ValueError(f"n_queries: {n_queries} queries on {S} segments need {n_candidates} race candidates, "
                             "more than the kernels' int32 indices allow")
        slots = (torch.cumsum(counts, 0) - counts).int()
        times = torch.empty(n_candidates, dtype=torch.float64, device=device)
        u_position = torch.empty(n_candidates, dtype=torch.float32, device=device)
        segment = torch.empty(n_candidates, dtype=torch.int32, device=device)
        last = torch.empty(n_candidates, dtype=torch.int8, device=device)
        with stream_scope(device):
            k.lift_race_launch(wp_view(keys), wp_view(rates), wp_view(slots), wp_view(counts.int()), seed,
                               wp_view(times), wp_view(u_position), wp_view(segment), wp_view(last))
        pick = torch.topk(times, n_queries, largest=False, sorted=True).indices
        if not check_device_values(checks, read=last[pick].any().long()):  # the (last) host read
            break
        counts, n_candidates = counts * 2, n_candidates * 2
    else:
        raise RuntimeError("race draw: a segment ran out of candidates 8 times (a bug: about 1e-9 per segment)")
    index, t = segment[pick].long(), u_position[pick]
    a, b = source.p0[index], source.p1[index]
    return QuerySamples(positions=a + t[:, None] * (b - a), segment_index=index, t=t, segments=source,
                        used_fallback=used_fallback)
