"""Front-to-back alpha compositing per pixel, forward and hand-written backward.

One thread per pixel; threads ``256 b .. 256 b + 255`` are the 16x16 pixels of tile ``b`` (of image
``b // tiles``), so a CUDA block is a tile and every thread of a tile walks the same sorted list.
Constants are gsplat's: alpha = min(0.99, o exp(-sigma)), skipped below 1/255, and compositing stops
(excluding that Gaussian) once transmittance would fall to 1e-4 or below.

The depth channel is composited like a colour: ``depth = sum_i w_i z_i`` (not divided by alpha).

Backward walks each tile's list back to front, recovering T by division as gsplat does. On CUDA the
per-Gaussian gradients of the 32 pixels of a warp are summed with shuffles and added with one atomic
per warp (the loop is uniform over the tile for that reason); on CPU every pixel adds its own.
"""

from types import SimpleNamespace

import warp as wp

from focusgs_warp.kernels.raster_binning import TILE

wp.set_module_options({"enable_backward": False})

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
BLOCK = TILE * TILE

_WARP_SUM = """
#if defined(__CUDA_ARCH__)
    for (int o = 16; o > 0; o >>= 1) x += __shfl_down_sync(0xffffffff, x, o);
#endif
    return x;
"""

_IS_LEADER = """
#if defined(__CUDA_ARCH__)
    return (threadIdx.x & 31) == 0;
#else
    return true;
#endif
"""

@wp.func_native(_WARP_SUM)
def warp_sum_f32(x: wp.float32) -> wp.float32: ...

@wp.func_native(_WARP_SUM)
def warp_sum_f64(x: wp.float64) -> wp.float64: ...

_ON_CUDA = """
#if defined(__CUDA_ARCH__)
    return true;
#else
    return false;
#endif
"""

@wp.func_native(_IS_LEADER)
def warp_leader(dummy: int) -> bool: ...

@wp.func_native(_ON_CUDA)
def on_cuda(dummy: int) -> bool: ...

def _build(scalar, warp_sum):
    vec2 = wp.types.vector(2, scalar)
    vec3 = wp.types.vector(3, scalar)

    @wp.func
    def pixel_of(tid: int, tiles_x: int, tiles_per_image: int) -> wp.vec4i:
        # (image, tile slot within image, px, py)
        block = tid // BLOCK
        local = tid - block * BLOCK
        img = block // tiles_per_image
        tile = block - img * tiles_per_image
        ty = tile // tiles_x
        tx = tile - ty * tiles_x
        return wp.vec4i(img, tile, tx * TILE + local % TILE, ty * TILE + local // TILE)

    @wp.func
    def offset_and_sigma(m: vec2, c: vec3, px: scalar, py: scalar) -> vec3:
        # (dx, dy, sigma) with d = mean2d - pixel centre, sigma = 0.5 d^T conic d
        dx = m[0] - px
        dy = m[1] - py
        return vec3(dx, dy, scalar(0.5) * (c[0] * dx * dx + c[2] * dy * dy) + c[1] * dx * dy)

    @wp.kernel
    def raster_composite_fwd(
        tile_start: wp.array(dtype=int),
        tile_end: wp.array(dtype=int),
        pair_ids: wp.array(dtype=int),
        means2d: wp.array(dtype=vec2),
        conics: wp.array(dtype=vec3),
        depths: wp.array(dtype=scalar),
        opacities: wp.array(dtype=scalar),
        colors: wp.array(dtype=vec3),
        backgrounds: wp.array(dtype=vec3),
        n_gaussians: int,
        width: int,
        height: int,
        tiles_x: int,
        tiles_per_image: int,
        tile_bits: int,
        # outputs
        out_rgb: wp.array(dtype=vec3),
        out_depth: wp.array(dtype=scalar),
        out_alpha: wp.array(dtype=scalar),
        last_ids: wp.array(dtype=int),
        tile_last: wp.array(dtype=int),
    ):
        tid = wp.tid()
        p = pixel_of(tid, tiles_x, tiles_per_image)
        if p[2] >= width or p[3] >= height:
            return
        slot = (p[0] << tile_bits) + p[1]
        px = scalar(p[2]) + scalar(0.5)
        py = scalar(p[3]) + scalar(0.5)
        T = scalar(1.0)
        rgb = vec3(scalar(0.0))
        d = scalar(0.0)
        last = int(-1)
        for j in range(tile_start[slot], tile_end[slot]):
            pair = pair_ids[j]
            n = pair % n_gaussians
            c = conics[pair]
            sigma = offset_and_sigma(means2d[pair], c, px, py)[2]
            if sigma < scalar(0.0):
                continue
            alpha = wp.min(scalar(ALPHA_MAX), opacities[n] * wp.exp(-sigma))
            if alpha < scalar(ALPHA_MIN):
                continue
            next_T = T * (scalar(1.0) - alpha)
            if next_T <= scalar(T_MIN):
                break
            w = alpha * T
            rgb = rgb + colors[n] * w
            d = d + depths[pair] * w
            T = next_T
            last = j
        pix = (p[0] * height + p[3]) * width + p[2]
        out_rgb[pix] = rgb + backgrounds[p[0]] * T
        out_depth[pix] = d
        out_alpha[pix] = scalar(1.0) - T
        last_ids[pix] = last
        if last >= 0:
            wp.atomic_max(tile_last, slot, last)

    @wp.kernel
    def raster_composite_bwd(
        tile_start: wp.array(dtype=int),
        tile_last: wp.array(dtype=int),
        pair_ids: wp.array(dtype=int),
        means2d: wp.array(dtype=vec2),
        conics: wp.array(dtype=vec3),
        depths: wp.array(dtype=scalar),
        opacities: wp.array(dtype=scalar),
        colors: wp.array(dtype=vec3),
        backgrounds: wp.array(dtype=vec3),
        out_alpha: wp.array(dtype=scalar),
        last_ids: wp.array(dtype=int),
        adj_rgb: wp.array(dtype=vec3),
        adj_depth: wp.array(dtype=scalar),
        adj_alpha: wp.array(dtype=scalar),
        n_gaussians: int,
        width: int,
        height: int,
        tiles_x: int,
        tiles_per_image: int,
        tile_bits: int,
        # outputs
        adj_means2d: wp.array(dtype=vec2),
        adj_conics: wp.array(dtype=vec3),
        adj_depths: wp.array(dtype=scalar),
        adj_opacities: wp.array(dtype=scalar),
        adj_colors: wp.array(dtype=vec3),
    ):
        tid = wp.tid()
        p = pixel_of(tid, tiles_x, tiles_per_image)
        slot = (p[0] << tile_bits) + p[1]
        inside = p[2] < width and p[3] < height
        zero = scalar(0.0)
        px = scalar(p[2]) + scalar(0.5)
        py = scalar(p[3]) + scalar(0.5)
        T_final = scalar(1.0)
        last = int(-1)
        g_rgb = vec3(zero)
        g_d = zero
        g_T = zero
        if inside:
            pix = (p[0] * height + p[3]) * width + p[2]
            T_final = scalar(1.0) - out_alpha[pix]
            last = last_ids[pix]
            g_rgb = adj_rgb[pix]
            g_d = adj_depth[pix]
            # rgb gets T_final * background and alpha = 1 - T_final
            g_T = wp.dot(backgrounds[p[0]], g_rgb) - adj_alpha[pix]
        T = T_final
        acc_rgb = vec3(zero)
        acc_d = zero
        start = tile_start[slot]
        top = tile_last[slot]
        # uniform over the tile: every thread runs every step so warp shuffles see all 32 lanes
        for step in range(top - start + 1):
            j = top - step
            pair = pair_ids[j]
            n = pair % n_gaussians
            c = conics[pair]
            off = offset_and_sigma(means2d[pair], c, px, py)
            dx = off[0]
            dy = off[1]
            sigma = off[2]
            vis = wp.exp(-sigma)
            o = opacities[n]
            alpha = wp.min(scalar(ALPHA_MAX), o * vis)
            valid = j <= last and sigma >= zero and alpha >= scalar(ALPHA_MIN)
            v_m = vec2(zero)
            v_c = vec3(zero)
            v_z = zero
            v_o = zero
            v_col = vec3(zero)
            if valid:
                ra = scalar(1.0) / (scalar(1.0) - alpha)
                T = T * ra
                fac = alpha * T
                col = colors[n]
                z = depths[pair]
                v_col = g_rgb * fac
                v_z = g_d * fac
                v_alpha = wp.dot(col * T - acc_rgb * ra, g_rgb) + (z * T - acc_d * ra) * g_d
                v_alpha = v_alpha - T_final * ra * g_T
                acc_rgb = acc_rgb + col * fac
                acc_d = acc_d + z * fac
                if o * vis <= scalar(ALPHA_MAX):
                    v_sigma = -o * vis * v_alpha
                    v_c = vec3(scalar(0.5) * v_sigma * dx * dx, v_sigma * dx * dy, scalar(0.5) * v_sigma * dy * dy)
                    v_m = vec2(v_sigma * (c[0] * dx + c[1] * dy), v_sigma * (c[1] * dx + c[2] * dy))
                    v_o = vis * v_alpha
            v_m = vec2(warp_sum(v_m[0]), warp_sum(v_m[1]))
            v_c = vec3(warp_sum(v_c[0]), warp_sum(v_c[1]), warp_sum(v_c[2]))
            v_z = warp_sum(v_z)
            v_o = warp_sum(v_o)
            v_col = vec3(warp_sum(v_col[0]), warp_sum(v_col[1]), warp_sum(v_col[2]))
            # on CPU only contributing pixels add; on CUDA the lane-0 sum always does
            if warp_leader(tid) and (valid or on_cuda(tid)):
                wp.atomic_add(adj_means2d, pair, v_m)
                wp.atomic_add(adj_conics, pair, v_c)
                wp.atomic_add(adj_depths, pair, v_z)
                wp.atomic_add(adj_opacities, n, v_o)
                wp.atomic_add(adj_colors, n, v_col)

    return SimpleNamespace(fwd=raster_composite_fwd, bwd=raster_composite_bwd)

KERNELS = {wp.float32: _build(wp.float32, warp_sum_f32), wp.float64: _build(wp.float64, warp_sum_f64)}
