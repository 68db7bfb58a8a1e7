"""Synthetic benchmark bins rendered on the fly on the training device (the ``online`` data kind).

:class:`OnlineStreets` loads N procedural streets once and, for ``dataset[i]``, places a bin, ray-casts its
18 target views and computes the pseudo depths on the dataset's device, returning the same
:class:`~focusgs_warp.data.sample.Sample` as :func:`focusgs_warp.data.dataset.load_sample` reads from a
``focusgs data build`` folder (same bin protocol, view order, world frame and dtypes; see ``build.py``).

Geometry (the choice, and why): each street is one ``wp.Mesh`` on the device (``usd_mesh.load_usd_mesh`` at
time 0, BVH built once). Moving cars are the mesh prims whose world transform is time-sampled; for a frame
at time code ``t`` their vertices become ``W(t) W(0)^-1 x(0)`` (``W`` = the prim's local-to-world from
``UsdGeom.XformCache``, so any xform stack and USD's interpolation are honoured; float64 on the device), are
written into the mesh's points in place, and the BVH is refit (``wp.Mesh.refit``). One mesh keeps the
ray caster unchanged (the kernel of ``focusgs data build``, so the pictures are the disk builder's); a refit
is O(triangles) and a street has ~3-10k triangles of which 1-3 cars (~200-650 vertices) move. The refit
boxes of the moved cars grow, but the timing of 6 views at 112x200 on the (noisy, shared) CPU was within
noise of a freshly built BVH at the start, middle and end of a street's time range; a GPU comparison is
not measured. Vertices after a move equal ``load_usd_mesh`` at that time up to one float32 ulp (tested).
Deforming meshes (time-sampled points, topology or visibility) are rejected. The scene-generation helper starts
processes with "spawn": a script calling it needs the usual ``if __name__ == "__main__":`` guard.

Bins: with ``bins_per_scene=k`` (the test split) bin ``i`` is bin ``i % k`` of scene ``i // k``, placed
exactly like ``build_dataset(scenes, samples_per_scene=k, seed=seed)`` does (same arc lengths and keys);
with ``length=L`` (training) bin ``i`` draws its scene, arc length and frame gaps from
``SeedSequence([seed, tag, i])``. The pseudo depths draw from a ``torch.Generator`` on the device seeded with the
bin's seed, so index ``i`` gives the same bin every time on one device (CPU and CUDA differ).

With ``quantize=True`` (default) the sample also carries the disk format's rounding: RGB to 8-bit levels,
depth, pseudo depth, confidence and disparity through float16, and the PCC reference computed from the
rounded disparity, exactly as ``load_sample`` sees them. Use ``num_workers=0`` with a CUDA device (a CUDA
dataset raises inside a DataLoader worker); on the CPU, forked workers give the same bins (tested).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from focusgs_warp.checks import check_positive_int
from focusgs_warp.config import check_fields
from focusgs_warp.data import pseudo_depth_torch as pdt
from focusgs_warp.data import rig as rigmod
from focusgs_warp.data.build import FRAME_GAP_M, PATH_MARGIN_M, _placements, view_names
from focusgs_warp.data.online_scenes import SPLIT_SEEDS, generate_scenes, seed_in_split, split_scene_seeds
from focusgs_warp.data.render_gt import prepare_mesh, render_views
from focusgs_warp.data.sample import Sample, Views
from focusgs_warp.data.scene_gen import TIME_CODES_PER_SECOND, read_ego_path
from focusgs_warp.data.usd_mesh import _open, _stage_transform, load_usd_mesh
from focusgs_warp.runtime import init, stream_scope

_RANDOM_BINS = 0x0B1A  # SeedSequence tag of the random placements (keeps them apart from build.py's)


@dataclass(frozen=True)
class OnlineConfig:
    """The ``online`` data kind (``data.kind: online``; ``data.root`` is the folder of its USD streets and
    ``data.resolution`` the image size)."""

    train_scenes: int = 64
    """Streets of the train split (scene seeds 10_000, 10_001, ...; ``online_scenes``)."""
    test_scenes: int = 4
    """Streets of the test split (scene seeds 1_000_000, 1_000_001, ...), never in the train split."""
    train_length: int = 1_000_000
    """Virtual length of the train split: bin ``i`` is a random placement drawn from (seed, i)."""
    test_bins_per_scene: int = 8
    """Fixed bins per test street, placed like ``focusgs data build --samples-per-scene``."""
    spp: int = 4
    """RGB samples per pixel."""
    seed: int = 0
    """Seeds the placements and the pseudo depths."""
    device: str = "auto"
    """Render device: "auto" (the current CUDA device when there is one, else CPU), "cpu", "cuda[:N]"."""
    workers: int | None = None
    """Processes generating missing streets (None: all cores)."""
    quantize: bool = True
    """Round like the disk format (8-bit RGB, float16 depths)."""

    def __post_init__(self) -> None:
        check_fields(self)
        for name in ("train_scenes", "test_scenes", "train_length", "test_bins_per_scene", "spp"):
            check_positive_int(name, getattr(self, name))
        check_positive_int("seed", self.seed, minimum=0)
        if self.workers is not None:
            check_positive_int("workers", self.workers)
        if self.device != "auto":
            try:
                kind = torch.device(self.device).type
            except (RuntimeError, TypeError):
                kind = None
            if kind not in ("cpu", "cuda"):
                raise ValueError(f"device: expected 'auto', 'cpu' or 'cuda[:N]', got {self.device!r}")


def open_online(cfg: OnlineConfig, split: Literal["train", "test"], *, scene_dir, resolution) -> "OnlineStreets":
    """The ``split`` of the online kind: generates the split's missing streets into ``scene_dir`` first."""
    if split not in ("train", "test"):
        raise ValueError(f"split: the online data kind has splits 'train' and 'test', got {split!r}")
    device = cfg.device
    if device == "auto":
        device = f"cuda:{torch.cuda.current_device()}" if torch.cuda.is_available() else "cpu"
    count = cfg.train_scenes if split == "train" else cfg.test_scenes
    paths = generate_scenes(split_scene_seeds(split, count), scene_dir, workers=cfg.workers)
    if split == "train":
        return OnlineStreets(paths, resolution=resolution, split=split, length=cfg.train_length, seed=cfg.seed,
                             spp=cfg.spp, device=device, quantize=cfg.quantize)
    return OnlineStreets(paths, resolution=resolution, split=split, bins_per_scene=cfg.test_bins_per_scene,
                         seed=cfg.seed, spp=cfg.spp, device=device, quantize=cfg.quantize)


@dataclass
class _Street:
    """One street on the device: its mesh, and how to move its cars."""

    name: str
    seed: int | None
    ego_path: object  # scene_gen.EgoPath
    stage: object  # Usd.Stage (queried for the car transforms of each frame)
    prepared: object  # render_gt.PreparedMesh
    points: torch.Tensor  # [T*3, 3] float32, the mesh's points (shared with Warp)
    cars: list  # the moving Usd.Prims
    car_rest_inv: np.ndarray  # [P, 4, 4] W(0)^-1 of each moving prim
    car_vertex: torch.Tensor  # [Nc] int64, vertex indices of the moving prims
    car_owner: torch.Tensor  # [Nc] int64, index into ``cars``
    car_rest: torch.Tensor  # [Nc, 3] float64, vertex positions at time 0


def parse_resolution(value) -> tuple[int, int]:
    """'HxW' or (H, W) -> (H, W), both >= 16."""
    if isinstance(value, str):
        try:
            h, w = (int(v) for v in value.lower().split("x"))
        except ValueError:
            raise ValueError(f"resolution: expected 'HxW' like '224x400', got {value!r}") from None
    elif isinstance(value, (tuple, list)) and len(value) == 2 and all(isinstance(v, int) for v in value):
        h, w = value
    else:
        raise TypeError(f"resolution: expected 'HxW' or (H, W) ints, got {value!r}")
    if h < 16 or w < 16:
        raise ValueError(f"resolution: expected H, W >= 16, got {value!r}")
    return int(h), int(w)


def _world(stage_mat: np.ndarray, cache, prim) -> np.ndarray:
    return stage_mat @ np.asarray(cache.GetLocalToWorldTransform(prim), dtype=np.float64).T


def _moving_prims(stage, names: list[str]) -> list[bool]:
    """Per mesh prim: whether its world transform is time-sampled; deforming meshes raise ValueError."""
    from pxr import UsdGeom

    out = []
    for name in names:
        prim = stage.GetPrimAtPath(name)
        mesh = UsdGeom.Mesh(prim)
        for attr in (mesh.GetPointsAttr(), mesh.GetFaceVertexCountsAttr(), mesh.GetFaceVertexIndicesAttr(),
                     mesh.GetVisibilityAttr()):
            if attr and attr.ValueMightBeTimeVarying():
                raise ValueError(f"{name}: time-sampled {attr.GetName()} is not supported by the online data "
                                 "kind (only rigid motion); render it with `focusgs data build`")
        moving, p = False, prim
        while p and not p.IsPseudoRoot():
            xf = UsdGeom.Xformable(p)
            moving = moving or bool(xf and xf.TransformMightBeTimeVarying())
            p = p.GetParent()
        out.append(moving)
    return out


def load_street(path, *, device) -> _Street:
    """Open one USD street and upload it to ``device`` (torch device)."""
    from pxr import Usd, UsdGeom

    init()
    stage = _open(path)
    ego_path = read_ego_path(stage)
    scene = load_usd_mesh(stage, time=0.0)
    moving = np.asarray(_moving_prims(stage, scene.prim_names), dtype=bool)
    car_ids = np.flatnonzero(moving)
    stage_mat = _stage_transform(stage)
    cache = UsdGeom.XformCache(Usd.TimeCode(0.0))
    cars = [stage.GetPrimAtPath(scene.prim_names[k]) for k in car_ids]
    rest_inv = np.stack([np.linalg.inv(_world(stage_mat, cache, p)) for p in cars]) if cars else np.zeros((0, 4, 4))
    owner_of_prim = np.full(len(scene.prim_names), -1, dtype=np.int64)
    owner_of_prim[car_ids] = np.arange(len(car_ids))
    vertex_owner = np.repeat(owner_of_prim[scene.prim_paths], 3)
    car_vertex = np.flatnonzero(vertex_owner >= 0)
    points = torch.from_numpy(np.ascontiguousarray(scene.vertices, dtype=np.float32)).to(device)
    prepared = prepare_mesh(scene, device=device, points=points)
    info = stage.GetRootLayer().customLayerData.get("focusgs", {})
    name = os.path.splitext(os.path.basename(stage.GetRootLayer().realPath or str(path)))[0]
    return _Street(name=name, seed=info.get("seed"), ego_path=ego_path, stage=stage, prepared=prepared,
                   points=points, cars=cars, car_rest_inv=rest_inv,
                   car_vertex=torch.from_numpy(car_vertex).to(device),
                   car_owner=torch.from_numpy(vertex_owner[car_vertex]).to(device),
                   car_rest=torch.from_numpy(scene.vertices[car_vertex].astype(np.float64)).to(device))


def move_cars(street: _Street, time_code: float) -> None:
    """Put the street's moving prims at ``time_code`` and refit its BVH (on the device's current stream)."""
    from pxr import Usd, UsdGeom

    if not street.cars:
        return
    cache = UsdGeom.XformCache(Usd.TimeCode(float(time_code)))
    stage_mat = _stage_transform(street.stage)
    delta = np.stack([_world(stage_mat, cache, p) for p in street.cars]) @ street.car_rest_inv
    delta = torch.from_numpy(delta).to(street.points.device)[street.car_owner]  # [Nc, 4, 4]
    moved = torch.einsum("nij,nj->ni", delta[:, :3, :3], street.car_rest) + delta[:, :3, 3]
    street.points.index_copy_(0, street.car_vertex, moved.float())
    with stream_scope(street.points.device):
        street.prepared.mesh.refit()


@dataclass(frozen=True)
class Bin:
    """Where one bin lies: its street, the ego arc lengths of frames 0, 1, 2 (m) and its seed."""

    key: str
    street: int
    arc: tuple[float, float, float]
    seed: int


class OnlineStreets(torch.utils.data.Dataset):
    """Bins of procedural USD streets rendered on ``device`` at each ``__getitem__`` (module docstring).

    Args:
        scenes: USD street files (``focusgs scenes generate`` / ``online_scenes.generate_scenes``).
        resolution: "HxW" or (H, W); the nuScenes rig scaled exactly.
        split: "train" or "test" checks every street's scene seed against the split's seed range
            (``online_scenes``); None skips the check.
        length: a virtual length of randomly placed bins (training). bins_per_scene: fixed bins per
            street, placed like ``focusgs data build`` (evaluation). Give exactly one.
        seed: seeds the placements and the pseudo depths. spp: RGB samples per pixel.
        device: torch device to render on. quantize: round like the disk format (module docstring).
    """

    def __init__(self, scenes, *, resolution, split: str | None = None, length: int | None = None,
                 bins_per_scene: int | None = None, seed: int = 0, spp: int = 4, device="cpu",
                 quantize: bool = True) -> None:
        self.size = parse_resolution(resolution)
        if split is not None and split not in SPLIT_SEEDS:
            raise ValueError(f"split: expected one of {sorted(SPLIT_SEEDS)} or None, got {split!r}")
        if (length is None) == (bins_per_scene is None):
            raise ValueError(f"length, bins_per_scene: give exactly one, got {length!r} and {bins_per_scene!r}")
        if length is not None:
            check_positive_int("length", length)
        if bins_per_scene is not None:
            check_positive_int("bins_per_scene", bins_per_scene)
        check_positive_int("seed", seed, minimum=0)
        check_positive_int("spp", spp)
        if not isinstance(quantize, bool):
            raise TypeError(f"quantize: expected a bool, got {quantize!r}")
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device: {device!r} requested but CUDA is not available")
        scenes = [os.fspath(s) for s in scenes] if not isinstance(scenes, (str, os.PathLike)) else [os.fspath(scenes)]
        if not scenes:
            raise ValueError("scenes: expected at least one USD street file")
        self.rig = rigmod.nuscenes_rig(self.size)
        self.split, self.seed, self.spp, self.quantize = split, seed, spp, quantize
        self.length, self.bins_per_scene = length, bins_per_scene
        self.streets = [load_street(s, device=self.device) for s in scenes]
        names = [s.name for s in self.streets]
        if len(set(names)) != len(names):
            raise ValueError(f"scenes: file names must be unique (they name the bins), got {names}")
        for path, street in zip(scenes, self.streets):
            if split is not None and not seed_in_split(street.seed, split):
                raise ValueError(f"scenes: {path!r} has scene seed {street.seed!r}, outside the {split} split's "
                                 f"seed range {SPLIT_SEEDS[split]} (see focusgs_warp.data.online_scenes)")
        self._fixed = self._fixed_bins() if bins_per_scene is not None else None
        self._Ks = torch.from_numpy(self.rig.Ks).float().to(self.device)

    def _fixed_bins(self) -> list[Bin]:
        out = []
        for index, street in enumerate(self.streets):
            for p in _placements(street.name, street.ego_path, index, self.bins_per_scene, self.seed):
                out.append(Bin(key=p.key, street=index, arc=p.arc, seed=p.seed))
        return out

    def __len__(self) -> int:
        return len(self._fixed) if self._fixed is not None else self.length

    def bin(self, index: int) -> Bin:
        """The placement of bin ``index`` (no rendering)."""
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"index: expected an int, got {type(index).__name__}")
        if not -len(self) <= index < len(self):
            raise IndexError(f"index: expected an int in [0, {len(self)}), got {index}")
        index = int(index) % len(self)
        if self._fixed is not None:
            return self._fixed[index]
        ss = np.random.SeedSequence([self.seed, _RANDOM_BINS, index])
        rng = np.random.default_rng(ss)
        street = int(rng.integers(len(self.streets)))
        lo = PATH_MARGIN_M + FRAME_GAP_M[1]
        hi = self.streets[street].ego_path.length - lo
        if hi <= lo:
            raise ValueError(f"scenes: street {self.streets[street].name!r} is too short for a bin")
        s0 = float(rng.uniform(lo, hi))
        d1, d2 = rng.uniform(*FRAME_GAP_M, size=2)
        return Bin(key=f"{self.streets[street].name}_r{index:07d}", street=street,
                   arc=(s0, float(s0 - d1), float(s0 + d2)), seed=int(ss.generate_state(1)[0]))

    def raycast(self, b: Bin) -> dict:
        """RGB [18, H, W, 3], depth [18, H, W] (float32, device), Ks, viewmats [18, ...] of a bin, target order."""
        street, (h, w) = self.streets[b.street], self.size
        poses = [rigmod.ego_to_scene(*street.ego_path.pose(s)) for s in b.arc]
        s2w = rigmod.scene_to_world(poses[0])
        rgb, depth, viewmats = [], [], []
        for s, e2s in zip(b.arc, poses):
            move_cars(street, s / street.ego_path.speed * TIME_CODES_PER_SECOND)
            out = render_views(street.prepared, self.rig.Ks, rigmod.camera_viewmats(self.rig, e2s), w, h,
                               spp=self.spp)
            rgb.append(out.rgb)
            depth.append(out.depth)
            viewmats.append(rigmod.camera_viewmats(self.rig, s2w @ e2s))
        order = [f * 6 + c for c in range(6) for f in (1, 2)] + list(range(6))
        idx = torch.tensor(order, device=self.device)
        return {"rgb": torch.cat(rgb).index_select(0, idx), "depth": torch.cat(depth).index_select(0, idx),
                "viewmats": torch.from_numpy(np.concatenate(viewmats)[order]).float().to(self.device),
                "Ks": self._Ks[[c for c in range(6) for _ in (1, 2)] + list(range(6))]}

    def pseudo_depths(self, depth: torch.Tensor, seed: int) -> dict:
        """Pseudo metric depth / confidence of the 6 inputs and the PCC reference of the 18 targets."""
        gen = torch.Generator(device=self.device).manual_seed(int(seed))
        metric, conf = pdt.pseudo_metric_depth(depth[12:], generator=gen)
        disparity = pdt.pseudo_relative_disparity(depth, generator=gen)
        if self.quantize:
            metric, conf, disparity = (x.half().float() for x in (metric, conf, disparity))
        return {"pseudo_depth": metric, "pseudo_conf": conf,
                "target_rel_depth": pdt.relative_depth_from_disparity(disparity)}

    def __getitem__(self, index: int) -> Sample:
        if self.device.type == "cuda" and torch.utils.data.get_worker_info() is not None:
            raise RuntimeError("OnlineStreets on CUDA renders in the training process: use num_workers=0")
        b = self.bin(index)
        r = self.raycast(b)
        images, depth = r["rgb"], r["depth"]
        pseudo = self.pseudo_depths(depth, b.seed)
        if self.quantize:
            images = torch.round(images.clamp(0, 1) * 255) / 255
            depth = depth.half().float()
        targets = Views(images=images, Ks=r["Ks"], viewmats=r["viewmats"], depths=depth, names=view_names())
        return Sample(key=b.key, inputs=targets.select(list(range(12, 18))), targets=targets,
                      novel=[True] * 12 + [False] * 6, **pseudo)


__all__ = ["Bin", "OnlineConfig", "OnlineStreets", "load_street", "move_cars", "open_online", "parse_resolution"]
