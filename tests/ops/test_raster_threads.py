"""The CPU rasterizer's compositing launched over groups of tiles from several threads (ops/_raster_impl.py):
the same images and gradients as one thread, each view's tiles in one backward group, errors surfaced."""

from __future__ import annotations

import pytest
import torch

from focusgs_warp import runtime
from focusgs_warp.ops import _raster_impl, rasterize
from focusgs_warp.runtime import torch_threads
from test_rasterize import ARGS, make_scene

PER_PAIR = ("means", "quats", "scales")  # their cotangents come through the per-pair (view, Gaussian) buffers


def _render_and_grads(scene, w, h, **kw):
    params = {k: scene[k].clone().requires_grad_(True) for k in ARGS}
    out = rasterize(**{**scene, **params}, width=w, height=h, **kw)
    g = torch.Generator().manual_seed(3)
    cot = [torch.randn(t.shape, generator=g, dtype=t.dtype) for t in (out.rgb, out.depth, out.alpha)]
    loss = sum((t * c).sum() for t, c in zip((out.rgb, out.depth, out.alpha), cot))
    loss.backward()
    return out, {k: params[k].grad for k in ARGS}


@pytest.mark.parametrize("threads, views", [(2, 3), (3, 3), (2, 1)])
def test_threaded_cpu_compositing_equals_one_thread(threads, views):
    """Images bit for bit; per-pair cotangents bit for bit (each view's tiles stay in one group, in order);
    opacity and colour cotangents, summed per group, to float64 rounding. Two Gaussian ranges, so two images
    share each view (the case a split by image would race on); one view: the forward alone is split."""
    scene, w, h = make_scene(120, views=views, dtype=torch.float64, seed=4, width=45, height=38)
    kw = dict(gaussian_ranges=[(0, 120), (30, 120)], background=torch.tensor([0.1, 0.3, 0.6], dtype=torch.float64))
    with torch_threads(1):
        one, g_one = _render_and_grads(scene, w, h, **kw)
    with torch_threads(threads):
        _render_and_grads(scene, w, h, **kw)  # the first call of a kernel runs its groups one after another
        many, g_many = _render_and_grads(scene, w, h, **kw)
    assert float(one.alpha.detach().max()) > 0.5
    for name in ("rgb", "depth", "alpha"):
        assert torch.equal(getattr(one, name), getattr(many, name)), name
    for name in PER_PAIR:
        assert torch.equal(g_one[name], g_many[name]), name
    for name in ("opacities", "colors"):
        assert float(g_one[name].abs().max()) > 0
        torch.testing.assert_close(g_many[name], g_one[name], rtol=1e-12, atol=1e-12)


def _binning(image_view, tiles_x=2, tiles_y=1):
    return _raster_impl.Binning(
        tile_start=torch.zeros(0), tile_end=torch.zeros(0), pair_ids=torch.zeros(0), tile_bits=0, tiles_x=tiles_x,
        tiles_y=tiles_y, n_images=len(image_view), n_gaussians=0, counts_per_image=torch.zeros(0),
        image_view=torch.tensor(image_view, dtype=torch.int32), visible=torch.zeros(0))


@pytest.mark.parametrize("threads, image_view, expected", [
    # two tiles per image: image i owns tiles 2i, 2i + 1
    (2, [0, 1, 2, 0, 1, 2], [[0, 1, 2, 3, 6, 7, 8, 9], [4, 5, 10, 11]]),
    (4, [0, 1, 2, 0, 1, 2], [[0, 1, 6, 7], [2, 3, 8, 9], [4, 5, 10, 11]]),  # no more groups than views
    (3, [5, 5, 2], [[4, 5], [0, 1, 2, 3]]),  # views 2, then 5
    (1, [0, 1, 2], [[0, 1, 2, 3, 4, 5]]),
    (2, [0, 0, 0], [[0, 1, 2, 3, 4, 5]]),  # one view: one launch
])
def test_backward_tile_groups_keep_each_view_in_one_group(threads, image_view, expected):
    with torch_threads(threads):
        groups = _raster_impl.tile_groups(_binning(image_view), torch.device("cpu"), by_view=True)
    assert [g.tolist() for g in groups] == expected
    assert all(g.dtype == torch.int32 for g in groups)


@pytest.mark.parametrize("threads, expected", [
    (2, [[0, 2, 4], [1, 3, 5]]),
    (4, [[0, 4], [1, 5], [2], [3]]),
    (8, [[0], [1], [2], [3], [4], [5]]),  # no more groups than tiles
    (1, [[0, 1, 2, 3, 4, 5]]),
])
def test_forward_tile_groups_take_every_nth_tile(threads, expected):
    with torch_threads(threads):
        groups = _raster_impl.tile_groups(_binning([0], tiles_x=3, tiles_y=2), torch.device("cpu"), by_view=False)
    assert [g.tolist() for g in groups] == expected


def test_run_cpu_parts_runs_every_part_and_raises_after_all_are_done():
    done = []

    def ok(i):
        return lambda: done.append(i)

    def bad():
        raise ValueError("part failed")

    runtime.run_cpu_parts("test-key", [ok(0), ok(1), ok(2)])  # first call of a key: in order, one thread
    assert done == [0, 1, 2]
    done.clear()
    runtime.run_cpu_parts("test-key", [ok(0), ok(1), ok(2)])
    assert sorted(done) == [0, 1, 2]
    done.clear()
    with pytest.raises(ValueError, match="part failed"):
        runtime.run_cpu_parts("test-key", [ok(0), bad, ok(2)])
    assert sorted(done) == [0, 2]


def _parts_in_child(queue):
    done = []
    runtime.run_cpu_parts("test-key", [lambda: done.append(0), lambda: done.append(1)])
    queue.put(sorted(done))


def test_run_cpu_parts_in_a_forked_child_makes_its_own_pool():
    """A fork (a DataLoader worker) inherits the pool object but not its threads: the child must not wait on it."""
    import multiprocessing

    runtime.run_cpu_parts("test-key", [lambda: None, lambda: None])
    runtime.run_cpu_parts("test-key", [lambda: None, lambda: None])  # warm: the pool exists now
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_parts_in_child, args=(queue,))
    child.start()
    child.join(timeout=60)
    if child.is_alive():
        child.kill()
        pytest.fail("run_cpu_parts hung in a forked child")
    assert child.exitcode == 0 and queue.get(timeout=5) == [0, 1]
