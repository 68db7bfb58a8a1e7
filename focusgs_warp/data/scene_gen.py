"""Procedural ego-centric driving scenes written as USD stages (Z-up, metres).

Scene frame (the stage's world): x across the road (right of the ego's direction of travel), y along the
road (the ego drives towards +y), z up, the road surface at z = 0. The ego path runs along the centre of
the first right-hand lane and is stored in ``customLayerData["focusgs"]`` (see :func:`read_ego_path`), so
samples can be placed on it. Moving cars are ``Xform`` prims with a time-sampled translate (linear between
two time codes); ``timeCodesPerSecond`` is 12 (nuScenes' interpolated camera rate), so time code
``t * 12`` is the pose at ``t`` seconds.

Every mesh carries per-face (``uniform``) ``displayColor`` except the road surface, which is coloured only
through a bound ``UsdPreviewSurface`` (``diffuseColor``), and a custom int attribute
``focusgs:textureKind`` (see :class:`TextureKind`) that the ground-truth renderer uses to modulate the
colour procedurally. The same seed gives a byte-identical file.
"""

from __future__ import annotations

import enum
import os
import tempfile
from dataclasses import dataclass

import numpy as np

from focusgs_warp.errors import DataError
from focusgs_warp.io.usd_open import open_stage

GENERATOR_VERSION = "focusgs-scene-gen/1"
TIME_CODES_PER_SECOND = 12.0
EGO_SPEED_MPS = 8.0  # ego speed along its path, m/s (a 3.2 m bin then spans 0.4 s)


class TextureKind(enum.IntEnum):
    """Procedural colour modulation applied by the ground-truth renderer (``kernels/raycast.py``)."""

    FLAT = 0
    CHECKER = 1  # 0.5 m world-space checker, +-12 %
    NOISE = 2  # smooth value noise with 1.3 m cells, +-20 %
    FINE_NOISE = 3  # 0.15 m value noise (asphalt-like), +-25 %


@dataclass(frozen=True)
class EgoPath:
    """The ego's path in the scene frame: a polyline ``points [P, 3]`` (m) driven at ``speed`` m/s."""

    points: np.ndarray
    speed: float

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())

    def pose(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        """Position [3] (m) and unit forward direction [3] at arc length ``s`` (m) along the path."""
        seg = np.diff(self.points, axis=0)
        lens = np.linalg.norm(seg, axis=1)
        if not 0.0 <= s <= lens.sum():
            raise ValueError(f"s: expected an arc length in [0, {lens.sum():.3f}] m, got {s}")
        cum = np.concatenate([[0.0], np.cumsum(lens)])
        i = int(min(np.searchsorted(cum, s, side="right") - 1, len(seg) - 1))
        forward = seg[i] / lens[i]
        return self.points[i] + forward * (s - cum[i]), forward


class _Geo:
    """Accumulates polygons with per-face colours for one USD mesh."""

    def __init__(self) -> None:
        self.points: list[tuple[float, float, float]] = []
        self.counts: list[int] = []
        self.indices: list[int] = []
        self.colors: list[tuple[float, float, float]] = []

    def poly(self, pts, faces, color) -> None:
        base = len(self.points)
        self.points.extend(tuple(float(c) for c in p) for p in pts)
        for f in faces:
            self.counts.append(len(f))
            self.indices.extend(base + i for i in f)
            self.colors.append(tuple(float(c) for c in color))

    def quad(self, p0, p1, p2, p3, color) -> None:
        self.poly([p0, p1, p2, p3], [(0, 1, 2, 3)], color)

    def box(self, lo, hi, color, *, yaw: float = 0.0, pivot=None) -> None:
        """Axis-aligned box [lo, hi] (m), optionally rotated by ``yaw`` (rad) about z through ``pivot``."""
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        pts = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                        [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], dtype=np.float64)
        if yaw:
            c = np.asarray(pivot if pivot is not None else pts.mean(axis=0))
            rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
            pts = (pts - c) @ rot.T + c
        faces = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
        self.poly(pts, faces, color)

    def bipyramid(self, centre, radius: float, height: float, color, *, sides: int, phase: float) -> None:
        """A low-poly tree crown: ``sides``-gon ring with an apex above and below."""
        cx, cy, cz = centre
        ring = [(cx + radius * np.cos(phase + 2 * np.pi * k / sides),
                 cy + radius * np.sin(phase + 2 * np.pi * k / sides), cz) for k in range(sides)]
        pts = ring + [(cx, cy, cz + height / 2), (cx, cy, cz - height / 2)]
        top, bottom = sides, sides + 1
        faces = [(k, (k + 1) % sides, top) for k in range(sides)]
        faces += [((k + 1) % sides, k, bottom) for k in range(sides)]
        self.poly(pts, faces, color)

    @property
    def triangle_count(self) -> int:
        return sum(c - 2 for c in self.counts)


def _jitter(rng, color, amount: float = 0.06):
    return tuple(np.clip(np.asarray(color) + rng.uniform(-amount, amount, 3), 0.02, 0.98))


@dataclass
class _Layout:
    half_road: float  # road half width, m
    lane_width: float
    lanes: int  # lanes per direction
    parking: float  # parking strip width at each road edge, m
    sidewalk: float
    length: float  # road length along y, m


def _layout(rng) -> _Layout:
    lanes = int(rng.integers(1, 3))
    lane_width = float(rng.uniform(3.2, 3.7))
    parking = float(rng.uniform(2.2, 2.6))
    return _Layout(half_road=lanes * lane_width + parking, lane_width=lane_width, lanes=lanes,
                   parking=parking, sidewalk=float(rng.uniform(2.5, 4.5)), length=110.0)


def _road(rng, lay: _Layout) -> tuple[_Geo, _Geo, _Geo, _Geo]:
    """Road surface, lane markings, kerbs and sidewalks."""
    road, marks, kerbs, walks = _Geo(), _Geo(), _Geo(), _Geo()
    h, y0, y1 = lay.half_road, -lay.length / 2, lay.length / 2
    road.quad((-h, y0, 0), (h, y0, 0), (h, y1, 0), (-h, y1, 0), (0.25, 0.25, 0.27))
    white, yellow, z = (0.92, 0.92, 0.9), (0.9, 0.75, 0.15), 0.01
    for x, color in ((-0.08, yellow), (0.08, yellow)):  # double solid centre line
        marks.quad((x - 0.06, y0, z), (x + 0.06, y0, z), (x + 0.06, y1, z), (x - 0.06, y1, z), color)
    for side in (-1.0, 1.0):
        xe = side * (h - lay.parking)  # solid edge line between traffic and parking
        marks.quad((xe - 0.07, y0, z), (xe + 0.07, y0, z), (xe + 0.07, y1, z), (xe - 0.07, y1, z), white)
        for lane in range(1, lay.lanes):  # dashed lane separators
            xs = side * lane * lay.lane_width
            phase = float(rng.uniform(0, 9))
            for ys in np.arange(y0 + phase, y1 - 3, 9.0):
                marks.quad((xs - 0.07, ys, z), (xs + 0.07, ys, z), (xs + 0.07, ys + 3, z), (xs - 0.07, ys + 3, z),
                           white)
        xk = side * h
        lo, hi = sorted((xk, xk + side * 0.2))
        kerbs.box((lo, y0, 0.0), (hi, y1, 0.15), (0.62, 0.62, 0.6))
        lo, hi = sorted((xk + side * 0.2, xk + side * (0.2 + lay.sidewalk)))
        walks.box((lo, y0, 0.0), (hi, y1, 0.14), (0.55, 0.53, 0.5))
    return road, marks, kerbs, walks


def _buildings(rng, lay: _Layout) -> _Geo:
    """Facades with windows along both sides: varied widths, gaps, setbacks and heights."""
    geo = _Geo()
    palette = [(0.72, 0.62, 0.5), (0.6, 0.6, 0.62), (0.75, 0.72, 0.65), (0.55, 0.35, 0.28), (0.8, 0.8, 0.76),
               (0.45, 0.5, 0.55)]
    front = lay.half_road + 0.2 + lay.sidewalk
    for side in (-1.0, 1.0):
        y = -lay.length / 2 + float(rng.uniform(0, 4))
        while y < lay.length / 2 - 6:
            width = float(rng.uniform(7, 20))
            y_end = min(y + width, lay.length / 2)
            setback = float(rng.choice([0.0, 0.0, rng.uniform(0.5, 6.0)]))
            depth, height = float(rng.uniform(8, 14)), float(rng.uniform(5, 26))
            xf = side * (front + setback)
            lo, hi = sorted((xf, xf + side * depth))
            color = _jitter(rng, palette[int(rng.integers(len(palette)))])
            geo.box((lo, y, 0.0), (hi, y_end, height), color)
            _windows(rng, geo, xf, side, y, y_end, height)
            y = y_end + float(rng.choice([0.0, rng.uniform(1.5, 6.0)]))
    return geo


def _windows(rng, geo: _Geo, xf: float, side: float, y0: float, y1: float, height: float) -> None:
    """Window quads 3 cm in front of the road-facing facade at x = ``xf``."""
    glass = _jitter(rng, (0.2, 0.27, 0.35), 0.05)
    x = xf - side * 0.03
    floor_h, col_w = float(rng.uniform(2.8, 3.5)), float(rng.uniform(2.2, 3.2))
    win_w, win_h = col_w * float(rng.uniform(0.4, 0.65)), floor_h * float(rng.uniform(0.4, 0.55))
    cols = int((y1 - y0 - 1.0) // col_w)
    margin = (y1 - y0 - cols * col_w) / 2
    for floor in range(int((height - 1.0) // floor_h)):
        zc = 1.0 + floor * floor_h + floor_h / 2
        for c in range(cols):
            yc = y0 + margin + (c + 0.5) * col_w
            a, b = yc - win_w / 2, yc + win_w / 2
            geo.quad((x, a, zc - win_h / 2), (x, b, zc - win_h / 2), (x, b, zc + win_h / 2), (x, a, zc + win_h / 2),
                     glass)


def _car(rng, geo: _Geo, x: float, y: float, heading: float) -> None:
    """A low-poly car (body, cabin, four wheels) centred at (x, y) on the ground; heading +1 = +y."""
    color = _jitter(rng, [(0.7, 0.1, 0.1), (0.1, 0.2, 0.6), (0.85, 0.85, 0.85), (0.1, 0.1, 0.1),
                          (0.5, 0.5, 0.52), (0.8, 0.6, 0.1)][int(rng.integers(6))], 0.04)
    length, width = float(rng.uniform(3.9, 4.8)), float(rng.uniform(1.7, 1.9))
    hl, hw = length / 2, width / 2
    geo.box((x - hw, y - hl, 0.3), (x + hw, y + hl, 1.0), color)
    cab_y = y - heading * 0.3
    geo.box((x - hw + 0.1, cab_y - 1.1, 1.0), (x + hw - 0.1, cab_y + 1.1, 1.55), (0.15, 0.18, 0.22))
    for sx in (-1, 1):
        for sy in (-1, 1):
            wx, wy = x + sx * (hw - 0.15), y + sy * (hl - 0.75)
            geo.box((wx - 0.13, wy - 0.33, 0.0), (wx + 0.13, wy + 0.33, 0.66), (0.05, 0.05, 0.05))


def _street_furniture(rng, lay: _Layout) -> tuple[_Geo, _Geo, _Geo, _Geo]:
    """Light poles, signs, trees (trunk + crown) and fences."""
    poles, signs, trees, fences = _Geo(), _Geo(), _Geo(), _Geo()
    x_kerb = lay.half_road + 0.6
    for side in (-1.0, 1.0):
        for y in np.arange(-lay.length / 2 + float(rng.uniform(2, 12)), lay.length / 2, float(rng.uniform(16, 26))):
            x, h = side * x_kerb, float(rng.uniform(6, 8))
            poles.box((x - 0.08, y - 0.08, 0.0), (x + 0.08, y + 0.08, h), (0.35, 0.36, 0.38))
            lo, hi = sorted((x, x - side * 1.8))
            poles.box((lo, y - 0.05, h - 0.15), (hi, y + 0.05, h - 0.05), (0.35, 0.36, 0.38))
        for y in np.arange(-lay.length / 2 + float(rng.uniform(5, 15)), lay.length / 2, float(rng.uniform(25, 40))):
            x = side * (x_kerb + 0.3)
            signs.box((x - 0.04, y - 0.04, 0.0), (x + 0.04, y + 0.04, 2.6), (0.5, 0.5, 0.5))
            plate = [(0.8, 0.1, 0.1), (0.1, 0.3, 0.75), (0.95, 0.8, 0.1)][int(rng.integers(3))]
            signs.box((x - 0.03, y - 0.35, 2.0), (x + 0.03, y + 0.35, 2.7), plate,
                      yaw=float(rng.uniform(-0.3, 0.3)), pivot=(x, y, 2.3))
        for y in np.arange(-lay.length / 2 + float(rng.uniform(0, 10)), lay.length / 2, float(rng.uniform(9, 15))):
            if rng.random() < 0.3:
                continue
            x = side * (lay.half_road + 0.2 + lay.sidewalk * float(rng.uniform(0.45, 0.7)))
            trunk_h = float(rng.uniform(1.8, 3.0))
            trees.box((x - 0.15, y - 0.15, 0.0), (x + 0.15, y + 0.15, trunk_h + 0.5), (0.35, 0.25, 0.15))
            r = float(rng.uniform(1.2, 2.2))
            trees.bipyramid((x, y, trunk_h + r * 0.8), r, r * 2.0, _jitter(rng, (0.2, 0.45, 0.18), 0.08),
                            sides=int(rng.integers(5, 8)), phase=float(rng.uniform(0, np.pi)))
        _fences(rng, fences, lay, side)
    return poles, signs, trees, fences


def _fences(rng, geo: _Geo, lay: _Layout, side: float) -> None:
    """One or two picket-fence runs at the sidewalk's outer edge: thin posts and two rails."""
    x = side * (lay.half_road + 0.2 + lay.sidewalk - 0.1)
    color = _jitter(rng, (0.4, 0.3, 0.2))
    for _ in range(int(rng.integers(1, 3))):
        y0 = float(rng.uniform(-lay.length / 2, lay.length / 2 - 20))
        y1 = y0 + float(rng.uniform(8, 18))
        for y in np.arange(y0, y1 + 1e-6, 1.5):
            geo.box((x - 0.04, y - 0.04, 0.0), (x + 0.04, y + 0.04, 1.2), color)
        for z in (0.45, 1.0):
            geo.box((x - 0.025, y0, z), (x + 0.025, y1, z + 0.08), color)


def _define_mesh(stage, path: str, geo: _Geo, kind: TextureKind, *, colored: bool = True):
    from pxr import Gf, Sdf, UsdGeom, Vt

    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*np.round(p, 3).tolist()) for p in geo.points]))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray(geo.counts))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(geo.indices))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    if colored:
        pv = mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.uniform)
        pv.Set(Vt.Vec3fArray([Gf.Vec3f(*np.round(c, 3).tolist()) for c in geo.colors]))
    mesh.GetPrim().CreateAttribute("focusgs:textureKind", Sdf.ValueTypeNames.Int, custom=True).Set(int(kind))
    pts = np.asarray(geo.points)
    mesh.CreateExtentAttr([Gf.Vec3f(*pts.min(0).tolist()), Gf.Vec3f(*pts.max(0).tolist())])
    return mesh


def _bind_preview_material(stage, mesh, path: str, color) -> None:
    from pxr import Gf, Sdf, UsdShade

    material = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, path + "/Surface")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*color))
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.9)
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)


def _cars(rng, stage, lay: _Layout, end_code: float) -> int:
    """Parked cars in the parking strips and moving cars in the non-ego lanes; returns their triangles."""
    from pxr import Gf, UsdGeom

    triangles, index = 0, 0
    UsdGeom.Xform.Define(stage, "/World/Cars")
    placements = []  # (x, y, heading, speed)
    for side in (-1.0, 1.0):
        x = side * (lay.half_road - lay.parking / 2)
        y = -lay.length / 2 + float(rng.uniform(2, 8))
        while y < lay.length / 2 - 3:
            if rng.random() < 0.65:
                placements.append((x, y, side, 0.0))
            y += float(rng.uniform(5.5, 10.0))
    other_lanes = [-(k + 0.5) * lay.lane_width for k in range(lay.lanes)]
    other_lanes += [(k + 0.5) * lay.lane_width for k in range(1, lay.lanes)]
    for x in other_lanes:  # one speed per lane and >= 10 m spacing, so moving cars never collide
        direction = 1.0 if x > 0 else -1.0
        speed = direction * float(rng.uniform(4, 11))
        ys = np.sort(rng.uniform(-lay.length / 2 + 5, lay.length / 2 - 5, int(rng.integers(1, 3))))
        for k, y in enumerate(ys):
            if k == 0 or y - ys[k - 1] >= 10.0:
                placements.append((x, float(y), direction, speed))
    for x, y, heading, speed in placements:
        xf = UsdGeom.Xform.Define(stage, f"/World/Cars/Car_{index:02d}")
        op = xf.AddTranslateOp()
        if speed:
            op.Set(Gf.Vec3d(round(x, 3), round(y, 3), 0.0), 0.0)
            y_end = y + speed * end_code / TIME_CODES_PER_SECOND
            op.Set(Gf.Vec3d(round(x, 3), round(y_end, 3), 0.0), end_code)
        else:
            op.Set(Gf.Vec3d(round(x, 3), round(y, 3), 0.0))
        geo = _Geo()
        _car(rng, geo, 0.0, 0.0, heading)
        _define_mesh(stage, f"/World/Cars/Car_{index:02d}/Body", geo, TextureKind.FLAT)
        triangles += geo.triangle_count
        index += 1
    return triangles


def build_stage(seed: int):
    """An in-memory USD stage of one procedural street scene for ``seed`` (int >= 0)."""
    from pxr import Gf, Usd, UsdGeom, Vt

    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed: expected an int >= 0, got {seed!r}")
    rng = np.random.default_rng(seed)
    lay = _layout(rng)
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.LinearUnits.meters)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    # The ego path: centre of the first right-hand lane, 10 m clear of the road ends.
    ego_x = lay.lane_width / 2
    y0, y1 = -lay.length / 2 + 10, lay.length / 2 - 10
    end_code = float(np.ceil((y1 - y0) / EGO_SPEED_MPS * TIME_CODES_PER_SECOND))
    stage.SetTimeCodesPerSecond(TIME_CODES_PER_SECOND)
    stage.SetStartTimeCode(0.0)
    stage.SetEndTimeCode(end_code)

    UsdGeom.Xform.Define(stage, "/World/Static")
    ground = _Geo()
    ground.quad((-150, -150, -0.02), (150, -150, -0.02), (150, 150, -0.02), (-150, 150, -0.02), (0.33, 0.4, 0.24))
    road, marks, kerbs, walks = _road(rng, lay)
    poles, signs, trees, fences = _street_furniture(rng, lay)
    parts = [("Ground", ground, TextureKind.NOISE), ("Road", road, TextureKind.FINE_NOISE),
             ("Markings", marks, TextureKind.FLAT), ("Kerbs", kerbs, TextureKind.FLAT),
             ("Sidewalks", walks, TextureKind.CHECKER), ("Buildings", _buildings(rng, lay), TextureKind.NOISE),
             ("Poles", poles, TextureKind.FLAT), ("Signs", signs, TextureKind.FLAT),
             ("Trees", trees, TextureKind.NOISE), ("Fences", fences, TextureKind.FLAT)]
    triangles = 0
    for name, geo, kind in parts:
        mesh = _define_mesh(stage, f"/World/Static/{name}", geo, kind, colored=name != "Road")
        triangles += geo.triangle_count
        if name == "Road":  # coloured only through its material: exercises the reader's fallback
            _bind_preview_material(stage, mesh, "/World/Looks/Asphalt", (0.25, 0.25, 0.27))
    triangles += _cars(rng, stage, lay, end_code)
    stage.GetRootLayer().customLayerData = {"focusgs": {
        "generator": GENERATOR_VERSION,
        "seed": seed,
        "egoPath": Vt.Vec3dArray([Gf.Vec3d(ego_x, y0, 0.0), Gf.Vec3d(ego_x, y1, 0.0)]),
        "egoSpeedMps": EGO_SPEED_MPS,
        "triangleCount": triangles,
    }}
    return stage


def generate_scene(seed: int, out_path: str | os.PathLike) -> str:
    """Write the scene for ``seed`` to ``out_path`` (``.usda``/``.usdc``/``.usd``) atomically; returns the path."""
    out_path = os.fspath(out_path)
    ext = os.path.splitext(out_path)[1]
    if ext not in (".usda", ".usdc", ".usd"):
        raise DataError(f"out_path (--out): expected a .usda, .usdc or .usd file name, got {out_path!r}")
    stage = build_stage(seed)
    folder = os.path.dirname(os.path.abspath(out_path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=ext, dir=folder)
    os.close(fd)
    try:
        if not stage.GetRootLayer().Export(tmp):
            raise OSError(f"could not write USD stage {out_path!r}")
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)  # mkstemp creates 0600
        os.replace(tmp, out_path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return out_path


def read_ego_path(stage_or_path) -> EgoPath:
    """The ego path recorded by :func:`build_stage` in a stage (or a stage file path)."""
    from pxr import Usd

    stage = stage_or_path
    if not isinstance(stage_or_path, Usd.Stage):
        stage = open_stage(stage_or_path, what="USD stage")
    data = stage.GetRootLayer().customLayerData.get("focusgs")
    if not data or "egoPath" not in data:
        raise DataError(f"{stage.GetRootLayer().identifier!r}: no customLayerData['focusgs']['egoPath'] "
                         "(not written by focusgs scenes generate?)")
    points = np.array([[p[0], p[1], p[2]] for p in data["egoPath"]], dtype=np.float64)
    return EgoPath(points=points, speed=float(data.get("egoSpeedMps", EGO_SPEED_MPS)))


__all__ = ["EGO_SPEED_MPS", "GENERATOR_VERSION", "TIME_CODES_PER_SECOND", "EgoPath", "TextureKind",
           "build_stage", "generate_scene", "read_ego_path"]
