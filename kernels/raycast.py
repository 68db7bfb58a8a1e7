"""Ground-truth ray casting of a triangle mesh (``wp.Mesh`` BVH): shaded RGB and camera-z depth per pixel.

Conventions (docs/conventions.md): OpenCV pinhole cameras, pixel centres at +0.5, ray direction
``r = R_c2w K^-1 [u, v, 1]^T`` with unit camera-z component, so the hit parameter ``t`` of
``wp.mesh_query_ray`` is the camera-z depth in metres.

Shading is view-independent (so every view of a surface point sees the same colour): the barycentric
interpolation of the corner colours, times a procedural texture factor of the world position (the
``TextureKind`` codes of ``focusgs_warp.data.scene_gen``), times Lambert shading with one directional sun
plus a sky-dependent ambient term. Both faces of a triangle are lit (the normal is turned to face the ray).
Rays that miss get a sky gradient and depth 0. RGB averages ``S`` sub-pixel samples; depth comes from a
separate ray through the pixel centre.

Everything is float32 (not generic). What travels together is packed: ``RaycastScene`` (the mesh, its colours
and the light) and ``RaycastCameras`` (intrinsics and camera-to-world frames). One launcher,
:func:`raycast_render_launch`.
"""

import warp as wp

from focusgs_warp.kernels.generic import fill_struct

wp.set_module_options({"enable_backward": False})

TEXTURE_FLAT = wp.constant(0)
TEXTURE_CHECKER = wp.constant(1)
TEXTURE_NOISE = wp.constant(2)
TEXTURE_FINE_NOISE = wp.constant(3)


@wp.struct
class RaycastScene:
    """A triangle mesh with per-corner colours and per-triangle texture kinds, lit by a sun and the sky."""

    mesh: wp.uint64  # wp.Mesh id (its BVH)
    corner_colors: wp.array[wp.vec3]  # [T*3]
    texture_kinds: wp.array[wp.int32]  # [T]
    sun: wp.vec3  # unit direction towards the sun
    ambient: float  # ambient light fraction in [0, 1]
    max_t: float  # longest ray, in units of the direction's length


@wp.struct
class RaycastCameras:
    """Per view: intrinsics ``Ks`` (pixels), camera-to-world rotation and camera centre (world metres)."""

    Ks: wp.array[wp.mat33]
    rot_c2w: wp.array[wp.mat33]
    origins: wp.array[wp.vec3]


@wp.func
def raycast_hash(i: int, j: int, k: int) -> float:
    """A deterministic pseudo-random value in [0, 1) for an integer lattice point."""
    h = wp.uint32(i) * wp.uint32(73856093) ^ wp.uint32(j) * wp.uint32(19349663) ^ wp.uint32(k) * wp.uint32(83492791)
    h = (h ^ (h >> wp.uint32(13))) * wp.uint32(1274126177)
    h = h ^ (h >> wp.uint32(16))
    return float(h & wp.uint32(16777215)) / 16777216.0


@wp.func
def raycast_value_noise(p: wp.vec3, cell: float) -> float:
    """Trilinearly interpolated lattice noise with ``cell``-metre cells, in [0, 1]."""
    q = p / cell
    fx = wp.floor(q[0])
    fy = wp.floor(q[1])
    fz = wp.floor(q[2])
    i = int(fx)
    j = int(fy)
    k = int(fz)
    # smoothstep weights avoid visible lattice creases
    tx = q[0] - fx
    ty = q[1] - fy
    tz = q[2] - fz
    tx = tx * tx * (3.0 - 2.0 * tx)
    ty = ty * ty * (3.0 - 2.0 * ty)
    tz = tz * tz * (3.0 - 2.0 * tz)
    a = wp.lerp(raycast_hash(i, j, k), raycast_hash(i + 1, j, k), tx)
    b = wp.lerp(raycast_hash(i, j + 1, k), raycast_hash(i + 1, j + 1, k), tx)
    c = wp.lerp(raycast_hash(i, j, k + 1), raycast_hash(i + 1, j, k + 1), tx)
    d = wp.lerp(raycast_hash(i, j + 1, k + 1), raycast_hash(i + 1, j + 1, k + 1), tx)
    return wp.lerp(wp.lerp(a, b, ty), wp.lerp(c, d, ty), tz)


@wp.func
def raycast_texture(kind: int, p: wp.vec3) -> float:
    """Multiplicative colour modulation at world point ``p`` (m) for texture ``kind``."""
    if kind == TEXTURE_CHECKER:
        s = int(wp.floor(p[0] / 0.5)) + int(wp.floor(p[1] / 0.5)) + int(wp.floor(p[2] / 0.5))
        if s % 2 == 0:
            return 1.12
        return 0.88
    if kind == TEXTURE_NOISE:
        return 0.8 + 0.4 * (0.65 * raycast_value_noise(p, 1.3) + 0.35 * raycast_value_noise(p, 0.37))
    if kind == TEXTURE_FINE_NOISE:
        return 0.75 + 0.5 * raycast_value_noise(p, 0.15)
    return 1.0


@wp.func
def raycast_sky(d: wp.vec3) -> wp.vec3:
    """Sky colour for a ray direction ``d`` (z up): horizon haze to zenith blue."""
    s = wp.clamp(d[2] / wp.length(d), 0.0, 1.0)
    s = wp.sqrt(s)
    return wp.lerp(wp.vec3(0.86, 0.88, 0.9), wp.vec3(0.42, 0.6, 0.86), s)


@wp.func
def raycast_shade(scene: RaycastScene, origin: wp.vec3, direction: wp.vec3) -> wp.vec3:
    """Colour seen along one ray (sky when it hits nothing)."""
    q = wp.mesh_query_ray(scene.mesh, origin, direction, scene.max_t)
    if not q.result:
        return raycast_sky(direction)
    f = q.face
    cc = scene.corner_colors
    albedo = q.u * cc[3 * f] + q.v * cc[3 * f + 1] + (1.0 - q.u - q.v) * cc[3 * f + 2]
    p = origin + q.t * direction
    n = q.normal
    if wp.dot(n, direction) > 0.0:
        n = -n
    light = scene.ambient * (0.75 + 0.25 * n[2]) + (1.0 - scene.ambient) * wp.max(wp.dot(n, scene.sun), 0.0)
    return albedo * (raycast_texture(scene.texture_kinds[f], p) * light)


@wp.kernel
def raycast_render(
    scene: RaycastScene,
    cams: RaycastCameras,
    offsets: wp.array[wp.vec2],
    # outputs
    rgb: wp.array3d[wp.vec3],
    depth: wp.array3d[float],
):
    """One thread per (view, row, column): ``rgb`` averages the sub-pixel ``offsets``; ``depth`` from the centre."""
    v, y, x = wp.tid()
    K = cams.Ks[v]
    R = cams.rot_c2w[v]
    o = cams.origins[v]
    color = wp.vec3(0.0)
    for s in range(offsets.shape[0]):
        px = float(x) + offsets[s][0]
        py = float(y) + offsets[s][1]
        d = R * wp.vec3((px - K[0, 2]) / K[0, 0], (py - K[1, 2]) / K[1, 1], 1.0)
        c = raycast_shade(scene, o, d)
        color += wp.vec3(wp.clamp(c[0], 0.0, 1.0), wp.clamp(c[1], 0.0, 1.0), wp.clamp(c[2], 0.0, 1.0))
    rgb[v, y, x] = color / float(offsets.shape[0])
    dc = R * wp.vec3((float(x) + 0.5 - K[0, 2]) / K[0, 0], (float(y) + 0.5 - K[1, 2]) / K[1, 1], 1.0)
    q = wp.mesh_query_ray(scene.mesh, o, dc, scene.max_t)
    z = float(0.0)
    if q.result:
        z = q.t
    depth[v, y, x] = z


def raycast_scene(mesh: wp.Mesh, corner_colors: wp.array, texture_kinds: wp.array, *, sun, ambient: float,
                  max_t: float) -> RaycastScene:
    """``RaycastScene`` of a mesh (its BVH built), its colours and the light (``sun`` a unit 3-vector)."""
    return fill_struct(RaycastScene, mesh=mesh.id, corner_colors=corner_colors, texture_kinds=texture_kinds,
                       sun=wp.vec3(*sun), ambient=float(ambient), max_t=float(max_t))


def raycast_cameras(Ks: wp.array, rot_c2w: wp.array, origins: wp.array) -> RaycastCameras:
    """``RaycastCameras`` of ``[V]`` mat33, mat33 and vec3 arrays."""
    return fill_struct(RaycastCameras, Ks=Ks, rot_c2w=rot_c2w, origins=origins)


def raycast_render_launch(scene: RaycastScene, cams: RaycastCameras, offsets: wp.array, rgb: wp.array,
                          depth: wp.array) -> None:
    """Render ``rgb [V, H, W] vec3`` and ``depth [V, H, W]`` (one thread per pixel) on ``rgb``'s device."""
    if rgb.size:
        wp.launch(raycast_render, dim=rgb.shape, inputs=[scene, cams, offsets], outputs=[rgb, depth],
                  device=rgb.device)
