"""nuScenes loaders on tiny datasets written here in Omni-Scene's bin layout and the devkit layout."""

from __future__ import annotations

import json
import pickle

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from focusgs_warp.data import nuscenes as nu
from focusgs_warp.data import omniscene as om

H, W = 12, 20  # stored image size of the tiny datasets
CAMS = nu.CAMERAS
# nuScenes rig (sensor -> ego, quaternions w x y z), from the reference notes.
RIG_Q = {
    "CAM_FRONT": (0.49980, -0.50303, 0.49978, -0.49737),
    "CAM_FRONT_RIGHT": (0.20603, -0.20269, 0.68245, -0.67136),
    "CAM_FRONT_LEFT": (0.67573, -0.67363, 0.21214, -0.21123),
    "CAM_BACK": (0.50379, -0.49740, -0.49419, 0.50455),
    "CAM_BACK_LEFT": (0.69242, -0.70316, -0.11648, 0.11203),
    "CAM_BACK_RIGHT": (0.12281, -0.13240, -0.70043, 0.69050),
    "LIDAR_TOP": (0.70780, -0.00649, 0.01065, -0.70631),
}
RIG_T = {
    "CAM_FRONT": (1.701, 0.016, 1.511), "CAM_FRONT_RIGHT": (1.551, -0.493, 1.496),
    "CAM_FRONT_LEFT": (1.524, 0.495, 1.509), "CAM_BACK": (0.028, 0.003, 1.579),
    "CAM_BACK_LEFT": (1.036, 0.485, 1.591), "CAM_BACK_RIGHT": (1.015, -0.481, 1.562),
    "LIDAR_TOP": (0.944, 0.0, 1.840),
}


def _T(q_wxyz, t) -> np.ndarray:
    """4x4 from a (w, x, y, z) quaternion via scipy (scalar-last), independent of the loader."""
    T = np.eye(4)
    w, x, y, z = q_wxyz
    T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    T[:3, 3] = t
    return T


def _K(c: int) -> np.ndarray:
    return np.array([[16.0 + c, 0, W / 2 + 0.3 * c], [0, 15.0 + c, H / 2 - 0.2 * c], [0, 0, 1]])


def _color(c: int, f: int) -> tuple[int, int, int]:
    return 200, 50 + 20 * c, 10 + 40 * f


def _write_jpg(path, rgb) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.empty((H, W, 3), np.uint8)
    img[:] = rgb
    assert cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 100])


# ---------------------------------------------------------------------------------------------
# Omni-Scene bin layout


def _lidar_from_cam(cam: str, frame: int) -> np.ndarray:
    """Camera -> LiDAR(frame 0) pose: the ego drives 1.6 m back (frame 1) / ahead (frame 2), turning."""
    ego_lidar = _T(RIG_Q["LIDAR_TOP"], RIG_T["LIDAR_TOP"])
    motion = np.eye(4)
    motion[:3, :3] = Rotation.from_euler("z", [0.0, -0.05, 0.07][frame]).as_matrix()
    motion[:3, 3] = [0.1 * frame, [0.0, -1.6, 1.6][frame], 0.0]  # lidar y = forward
    return motion @ np.linalg.inv(ego_lidar) @ _T(RIG_Q[cam], RIG_T[cam])


def _write_bins(root, tokens=("sceneA_bin000", "sceneB_bin001")):
    """A tiny Omni-Scene layout; returns {token: {(cam, frame): arrays written}}."""
    rng = np.random.default_rng(0)
    (root / om.BIN_VERSION / "bin_infos_3.2m").mkdir(parents=True)
    for split in ("train", "val"):
        (root / om.BIN_VERSION / f"bins_{split}_3.2m.json").write_text(json.dumps({"bins": list(tokens)}))
    written = {}
    for token in tokens:
        info, written[token] = {"sensor_info": {}}, {}
        for c, cam in enumerate(CAMS + ("LIDAR_TOP",)):
            records = []
            for f in range(3):
                folder = "samples" if f == 0 else "sweeps"
                stem = f"n015__{cam}__{token}_{f}"
                c2w = _lidar_from_cam(cam, f)
                records.append({"data_path": f"/datasets/nuScenes/{folder}/{cam}/{stem}.jpg",
                                "sensor2lidar_rotation": c2w[:3, :3].astype(np.float32),
                                "sensor2lidar_translation": c2w[:3, 3].astype(np.float32),
                                "sensor2lidar_transform": c2w.astype(np.float32)})
                if cam == "LIDAR_TOP":
                    continue
                arrays = {"c2w": c2w, "K": _K(c), "dpt": rng.uniform(2, 40, (H, W)).astype(np.float32),
                          "conf": rng.uniform(0, 1, (H, W)).astype(np.float32),
                          "disp": rng.uniform(0.1, 9, (H, W)).astype(np.float32)}
                written[token][(c, f)] = arrays
                _write_jpg(root / f"{folder}_small" / cam / f"{stem}.jpg", _color(c, f))
                param = root / f"{folder}_param_small" / cam / f"{stem}.json"
                param.parent.mkdir(parents=True, exist_ok=True)
                param.write_text(json.dumps({"camera_intrinsic": arrays["K"].tolist()}))
                for sub, name, key in (("dptm", f"{stem}_dpt.npy", "dpt"), ("dptm", f"{stem}_conf.npy", "conf"),
                                       ("dpt", f"{stem}.npy", "disp")):
                    path = root / f"{folder}_{sub}_small" / cam / name
                    path.parent.mkdir(parents=True, exist_ok=True)
                    np.save(path, arrays[key])
            info["sensor_info"][cam] = records
        with open(root / om.BIN_VERSION / "bin_infos_3.2m" / f"{token}.pkl", "wb") as fh:
            pickle.dump(info, fh)
    return written


@pytest.fixture
def bins(tmp_path):
    return tmp_path, _write_bins(tmp_path)


def _project(sample_views, P: np.ndarray):
    """Pixel (u, v) and camera z of world point P [3] in every view, with the loader's cameras."""
    Pw = torch.tensor([*P, 1.0], dtype=torch.float64, device=sample_views.viewmats.device)
    cam = (sample_views.viewmats.double() @ Pw)[:, :3]
    pix = (sample_views.Ks.double() @ cam[..., None])[..., 0]
    return (pix[:, :2] / pix[:, 2:]).cpu().numpy(), cam[:, 2].cpu().numpy()


def test_bin_shapes_order_and_colours(bins):
    """A bin gives 6 inputs and 18 targets of the stored size, in Omni-Scene's order, RGB colours."""
    root, written = bins
    s = om.load_bin(root, "sceneA_bin000")
    assert s.inputs.images.shape == (6, H, W, 3) and s.targets.images.shape == (18, H, W, 3)
    assert s.inputs.images.dtype == torch.float32
    order = [(c, f) for c in range(6) for f in (1, 2)] + [(c, 0) for c in range(6)]
    assert s.targets.names == [f"{CAMS[c]}@{f}" for c, f in order]
    assert s.inputs.names == [f"{cam}@0" for cam in CAMS]
    assert s.novel == [True] * 12 + [False] * 6
    for i, (c, f) in enumerate(order):
        mean = s.targets.images[i].mean(dim=(0, 1)).numpy()
        assert np.allclose(mean, np.array(_color(c, f)) / 255.0, atol=3 / 255), (i, c, f)
        assert np.allclose(s.targets.Ks[i].numpy(), _K(c), atol=1e-5)
    assert torch.equal(s.inputs.images, s.targets.images[12:])
    assert s.pseudo_depth.shape == (6, H, W) and s.target_rel_depth.shape == (18, H, W)
    for c in range(6):
        assert np.allclose(s.pseudo_depth[c].numpy(), written["sceneA_bin000"][(c, 0)]["dpt"])
        assert np.allclose(s.pseudo_conf[c].numpy(), written["sceneA_bin000"][(c, 0)]["conf"])


def test_bin_projection(bins, device):
    """A point back-projected with the written calibration projects to its pixel and depth."""
    root, written = bins
    s = om.load_bin(root, "sceneB_bin001").to(device)
    order = [(c, f) for c in range(6) for f in (1, 2)] + [(c, 0) for c in range(6)]
    for i, (c, f) in enumerate(order):
        arrays = written["sceneB_bin001"][(c, f)]
        uv, d = np.array([3.7, 8.2]), 6.5
        p_cam = d * np.linalg.inv(arrays["K"]) @ np.array([*uv, 1.0])
        P = arrays["c2w"][:3, :3] @ p_cam + arrays["c2w"][:3, 3]
        pix, z = _project(s.targets.select([i]), P)
        assert np.allclose(pix[0], uv, atol=1e-3) and np.isclose(z[0], d, atol=1e-4)


def test_bin_world_frame_orientation(bins):
    """World = LiDAR frame of frame 0: a point 20 m ahead (+y) is in front of FRONT and behind BACK."""
    root, _ = bins
    s = om.load_bin(root, "sceneA_bin000")
    pix, z = _project(s.inputs, np.array([0.0, 20.0, 1.5]))
    assert z[0] > 15 and z[3] < -15  # CAM_FRONT sees it, CAM_BACK faces away
    assert abs(pix[0, 0] - _K(0)[0, 2]) < 2.0  # near the FRONT image's centre column
    c2w = torch.linalg.inv(s.targets.viewmats.double())
    front1, front2 = c2w[0, :3, 3], c2w[1, :3, 3]  # CAM_FRONT at frame 1 (behind) and 2 (ahead)
    # 3.2 m of travel along +y; the small yaws move the camera (0.8 m ahead of the LiDAR) by < 5 cm
    assert front2[1] - front1[1] == pytest.approx(3.2, abs=0.05)


def test_bin_rel_depth_matches_numpy(bins):
    """Targets' relative depth follows Omni-Scene's disparity post-processing exactly."""
    root, written = bins
    s = om.load_bin(root, "sceneA_bin000")
    order = [(c, f) for c in range(6) for f in (1, 2)] + [(c, 0) for c in range(6)]
    for i, (c, f) in enumerate(order):
        disp = written["sceneA_bin000"][(c, f)]["disp"].astype(np.float64)
        ratio = min(disp.max() / (disp.min() + 0.001), 50.0)
        depth = 1.0 / np.maximum(disp, disp.max() / ratio)
        expected = (depth - depth.min()) / (depth.max() - depth.min())
        assert np.allclose(s.target_rel_depth[i].numpy(), expected, atol=1e-5)


def test_relative_depth_clamps_far_at_50x():
    """Disparities below max/50 are clamped: the far end sits at 50x the nearest depth."""
    disp = np.array([[10.0, 5.0, 0.1, 0.01]], dtype=np.float32)
    out = om.relative_depth_from_disparity(disp)
    depth = np.array([0.1, 0.2, 5.0, 5.0])  # 1 / max(disp, 10 / 50)
    assert np.allclose(out[0], (depth - 0.1) / 4.9, atol=1e-6)
    with pytest.raises(ValueError, match="constant"):
        om.relative_depth_from_disparity(np.full((2, 2), 3.0))
    with pytest.raises(ValueError, match="my_disp.*>= 0"):
        om.relative_depth_from_disparity(np.array([[1.0, -0.5]]), name="my_disp")


def test_bin_resize_rescales_intrinsics(bins):
    """Resizing to half size halves images and Ks, so points still project to (u/2, v/2)."""
    root, written = bins
    s = om.load_bin(root, "sceneA_bin000", resolution=(H // 2, W // 2))
    assert s.targets.images.shape == (18, H // 2, W // 2, 3)
    assert s.pseudo_depth.shape == (6, H // 2, W // 2) and s.target_rel_depth.shape == (18, H // 2, W // 2)
    arrays = written["sceneA_bin000"][(2, 0)]
    uv, d = np.array([5.0, 3.0]), 9.0
    P = arrays["c2w"][:3, :3] @ (d * np.linalg.inv(arrays["K"]) @ np.array([*uv, 1.0])) + arrays["c2w"][:3, 3]
    pix, z = _project(s.inputs.select([2]), P)
    assert np.allclose(pix[0], uv / 2, atol=1e-3) and np.isclose(z[0], d, atol=1e-4)
    assert s.target_rel_depth.min() >= 0 and s.target_rel_depth.max() <= 1


def test_bin_dataset_and_splits(tmp_path):
    """The Dataset reads a split; val/mini-test follow Omni-Scene's slicing of the val list."""
    _write_bins(tmp_path)
    ds = om.OmniSceneBins(tmp_path, split="train", pseudo_depth=False, rel_depth=False)
    assert len(ds) == 2 and ds[1].key == "sceneB_bin001" and ds[1].pseudo_depth is None
    tokens = [f"b{i:03d}" for i in range(30)]
    (tmp_path / om.BIN_VERSION / "bins_val_3.2m.json").write_text(json.dumps({"bins": tokens}))
    assert om.read_bin_tokens(tmp_path, "val") == ["b000"]
    assert om.read_bin_tokens(tmp_path, "mini-test") == ["b000", "b014", "b028"]
    assert om.read_bin_tokens(tmp_path, "test") == tokens


def test_bin_asset_paths_any_prefix():
    """Paths re-root after the last samples/ or sweeps/ component, whatever the prefix."""
    p = om.bin_asset_paths("/data", "/mnt/samples/nuScenes/sweeps/CAM_BACK/x__CAM_BACK__1.jpg")
    assert str(p.image) == "/data/sweeps_small/CAM_BACK/x__CAM_BACK__1.jpg"
    assert str(p.intrinsics) == "/data/sweeps_param_small/CAM_BACK/x__CAM_BACK__1.json"
    assert str(p.metric_conf) == "/data/sweeps_dptm_small/CAM_BACK/x__CAM_BACK__1_conf.npy"
    assert str(p.rel_disparity) == "/data/sweeps_dpt_small/CAM_BACK/x__CAM_BACK__1.npy"
    with pytest.raises(ValueError, match="no samples/ or sweeps/"):
        om.bin_asset_paths("/data", "/elsewhere/CAM_BACK/x.jpg")


def _stem(token, cam, f):
    return f"n015__{cam}__{token}_{f}"


@pytest.mark.parametrize("case", ["pkl_missing", "pkl_corrupt", "image_missing", "image_corrupt",
                                  "param_missing", "param_corrupt", "disp_missing", "disp_shape",
                                  "bins_corrupt", "pose_missing"])
def test_bin_errors_name_the_file(tmp_path, case):
    """Missing or corrupt files raise errors that name the file."""
    _write_bins(tmp_path)
    tok, stem = "sceneA_bin000", _stem("sceneA_bin000", "CAM_BACK", 1)
    pkl = tmp_path / om.BIN_VERSION / "bin_infos_3.2m" / f"{tok}.pkl"
    files = {
        "pkl_missing": pkl, "pkl_corrupt": pkl, "image_missing": tmp_path / "sweeps_small/CAM_BACK" / f"{stem}.jpg",
        "image_corrupt": tmp_path / "sweeps_small/CAM_BACK" / f"{stem}.jpg",
        "param_missing": tmp_path / "sweeps_param_small/CAM_BACK" / f"{stem}.json",
        "param_corrupt": tmp_path / "sweeps_param_small/CAM_BACK" / f"{stem}.json",
        "disp_missing": tmp_path / "sweeps_dpt_small/CAM_BACK" / f"{stem}.npy",
        "disp_shape": tmp_path / "sweeps_dpt_small/CAM_BACK" / f"{stem}.npy",
        "bins_corrupt": tmp_path / om.BIN_VERSION / "bins_train_3.2m.json", "pose_missing": pkl,
    }
    path = files[case]
    if case.endswith("missing") and case != "pose_missing":
        path.unlink()
        err = FileNotFoundError
    elif case == "disp_shape":
        np.save(path, np.ones((H, W + 1), np.float32))
        err = ValueError
    elif case == "pose_missing":
        info = pickle.loads(path.read_bytes())
        for key in ("sensor2lidar_transform", "sensor2lidar_rotation"):
            del info["sensor_info"]["CAM_BACK"][1][key]
        path.write_bytes(pickle.dumps(info))
        err = ValueError
    else:
        path.write_bytes(b"\x00garbage{" * 3)
        err = ValueError
    with pytest.raises(err, match=str(path).replace("\\", "\\\\")):
        if case == "bins_corrupt":
            om.OmniSceneBins(tmp_path, split="train")
        else:
            om.load_bin(tmp_path, tok)


def test_bin_rejects_bad_resolution(bins):
    """resolution must be None or two positive ints."""
    with pytest.raises(ValueError, match="resolution"):
        om.load_bin(bins[0], "sceneA_bin000", resolution=(0, 4))


# ---------------------------------------------------------------------------------------------
# devkit layout


def _ego_pose(i: int) -> tuple[list, list]:
    """Global ego pose at camera tick i (~12 Hz): driving along a gentle curve far from the origin."""
    yaw = 0.3 + 0.02 * i
    q = Rotation.from_euler("z", yaw).as_quat()  # x y z w
    return [q[3], q[0], q[1], q[2]], [400.0 + 0.7 * i * np.cos(yaw), 1100.0 + 0.7 * i * np.sin(yaw), 0.0]


def _write_devkit(root, version="v1.0-mini", n_scenes=2, n_samples=3):
    """A tiny devkit layout: 6 cams + LIDAR_TOP, key frames every 2nd camera tick (a sweep between)."""
    tables = {name: [] for name in nu.TABLES}
    tables["log"].append({"token": "log0", "logfile": "n015", "vehicle": "v", "date_captured": "d",
                          "location": "singapore-onenorth"})
    (root / "maps").mkdir(parents=True)
    cv2.imwrite(str(root / "maps" / "m.png"), np.full((4, 4), 128, np.uint8))
    tables["map"].append({"token": "map0", "log_tokens": ["log0"], "category": "semantic_prior",
                          "filename": "maps/m.png"})
    for s, ch in enumerate(CAMS + ("LIDAR_TOP",)):
        cam = ch.startswith("CAM")
        tables["sensor"].append({"token": f"sensor_{ch}", "channel": ch, "modality": "camera" if cam else "lidar"})
        tables["calibrated_sensor"].append({"token": f"cs_{ch}", "sensor_token": f"sensor_{ch}",
                                            "translation": list(RIG_T[ch]), "rotation": list(RIG_Q[ch]),
                                            "camera_intrinsic": _K(s).tolist() if cam else []})
    for sc in range(n_scenes):
        samples = [f"s{sc}_{k}" for k in range(n_samples)]
        tables["scene"].append({"token": f"scene{sc}", "name": f"scene-{sc:04d}", "description": "",
                                "log_token": "log0", "nbr_samples": n_samples,
                                "first_sample_token": samples[0], "last_sample_token": samples[-1]})
        for k, tok in enumerate(samples):
            tables["sample"].append({"token": tok, "timestamp": 10**6 * (sc * 100 + k), "scene_token": f"scene{sc}",
                                     "prev": samples[k - 1] if k else "",
                                     "next": samples[k + 1] if k + 1 < n_samples else ""})
        for ch in CAMS + ("LIDAR_TOP",):
            ticks = range(2 * n_samples - 1) if ch != "LIDAR_TOP" else range(0, 2 * n_samples - 1, 2)
            sds = [f"sd_{ch}_{sc}_{i}" for i in ticks]
            for j, (i, sd) in enumerate(zip(ticks, sds)):
                key = i % 2 == 0
                folder = "samples" if key else "sweeps"
                fname = f"{folder}/{ch}/n015__{ch}__{sc}_{i}.{'jpg' if ch != 'LIDAR_TOP' else 'pcd.bin'}"
                q, t = _ego_pose(50 * sc + i)
                tables["ego_pose"].append({"token": sd, "translation": t, "rotation": q, "timestamp": i})
                tables["sample_data"].append({
                    "token": sd, "sample_token": samples[i // 2], "ego_pose_token": sd,
                    "calibrated_sensor_token": f"cs_{ch}", "filename": fname,
                    "fileformat": fname.split(".", 1)[1], "width": W, "height": H, "timestamp": i,
                    "is_key_frame": key, "prev": sds[j - 1] if j else "",
                    "next": sds[j + 1] if j + 1 < len(sds) else ""})
                if ch != "LIDAR_TOP":
                    _write_jpg(root / fname, _color(CAMS.index(ch), i % 3))
    (root / version).mkdir()
    for name, records in tables.items():
        (root / version / f"{name}.json").write_text(json.dumps(records))
    return tables


@pytest.fixture
def devkit(tmp_path):
    tables = _write_devkit(tmp_path)
    return nu.NuScenesTables(tmp_path, version="v1.0-mini"), tables


def _global_from(tables, sd_token):
    sd = next(r for r in tables["sample_data"] if r["token"] == sd_token)
    cs = next(r for r in tables["calibrated_sensor"] if r["token"] == sd["calibrated_sensor_token"])
    ego = next(r for r in tables["ego_pose"] if r["token"] == sd["ego_pose_token"])
    return _T(ego["rotation"], ego["translation"]) @ _T(cs["rotation"], cs["translation"])


def test_devkit_shapes_order_and_valid_tokens(devkit):
    """A key frame gives 6 inputs and 18 targets (prev, next per camera, then the inputs)."""
    nusc, _ = devkit
    assert nu.key_frame_tokens(nusc) == ["s0_1", "s1_1"]
    s = nu.sample_from_nuscenes(nusc, "s0_1", resolution=None)
    assert s.inputs.images.shape == (6, H, W, 3) and s.targets.images.shape == (18, H, W, 3)
    assert s.targets.names[:3] == ["CAM_FRONT@-1", "CAM_FRONT@+1", "CAM_FRONT_RIGHT@-1"]
    assert s.targets.names[12:] == [f"{c}@0" for c in CAMS] and s.novel == [True] * 12 + [False] * 6
    # camera ticks: key frame s0_1 is tick 2; sample steps land on ticks 0 and 4, colour index tick % 3
    for i, (c, tick) in enumerate([(c, t) for c in range(6) for t in (0, 4)] + [(c, 2) for c in range(6)]):
        mean = s.targets.images[i].mean(dim=(0, 1)).numpy()
        assert np.allclose(mean, np.array(_color(c, tick % 3)) / 255.0, atol=3 / 255), i
    sw = nu.sample_from_nuscenes(nusc, "s1_1", step="sweep", offsets=(1,), resolution=(H // 2, W // 2))
    assert sw.targets.images.shape == (12, H // 2, W // 2, 3)
    assert np.allclose(sw.targets.images[0].mean(dim=(0, 1)).numpy(), np.array(_color(0, 0)) / 255, atol=3 / 255)
    assert len(nu.NuScenesKeyFrames(nusc, resolution=None)) == 2
    with pytest.raises(ValueError, match="scene boundary"):
        nu.sample_from_nuscenes(nusc, "s0_0", resolution=None)


@pytest.mark.parametrize("step", ["sample", "sweep"])
def test_devkit_projection(devkit, device, step):
    """A global point lands where the written calibration and ego poses say, in every view."""
    nusc, tables = devkit
    s = nu.sample_from_nuscenes(nusc, "s1_1", step=step, resolution=(H // 2, W // 2)).to(device)
    world_from_global = np.linalg.inv(_global_from(tables, "sd_LIDAR_TOP_1_2"))
    ticks = (0, 4) if step == "sample" else (1, 3)
    order = [(c, t) for c in range(6) for t in ticks] + [(c, 2) for c in range(6)]
    for i, (c, tick) in enumerate(order):
        global_from_cam = _global_from(tables, f"sd_{CAMS[c]}_1_{tick}")
        uv, d = np.array([4.0, 7.5]), 11.0  # full-resolution pixel
        p_cam = d * np.linalg.inv(_K(c)) @ np.array([*uv, 1.0])
        P = (world_from_global @ global_from_cam @ np.array([*p_cam, 1.0]))[:3]
        pix, z = _project(s.targets.select([i]), P)
        assert np.allclose(pix[0], uv / 2, atol=1e-3) and np.isclose(z[0], d, atol=1e-3), i


def test_devkit_world_frames(devkit):
    """In the LiDAR world CAM_FRONT looks along +y; in the ego world along +x (both z up)."""
    nusc, _ = devkit
    for world, axis in (("lidar", 1), ("ego", 0)):
        s = nu.sample_from_nuscenes(nusc, "s0_1", world=world, resolution=None)
        forward = torch.linalg.inv(s.inputs.viewmats[0].double())[:3, 2]
        assert forward[axis] > 0.99, (world, forward)


def test_quat_wxyz_matches_scipy():
    """quat_wxyz_to_matrix agrees with scipy for random (unnormalised) quaternions."""
    q = np.random.default_rng(1).normal(size=(5, 4))
    for qi in q:
        expected = Rotation.from_quat([qi[1], qi[2], qi[3], qi[0]]).as_matrix()
        assert np.allclose(nu.quat_wxyz_to_matrix(qi), expected, atol=1e-12)


@pytest.mark.parametrize("case", ["table_missing", "table_corrupt", "image_missing", "folder_missing"])
def test_devkit_errors_name_the_file(tmp_path, case):
    """Missing or corrupt devkit files raise errors that name the file."""
    _write_devkit(tmp_path)
    path = {"table_missing": tmp_path / "v1.0-mini" / "ego_pose.json",
            "table_corrupt": tmp_path / "v1.0-mini" / "sample_data.json",
            "image_missing": tmp_path / "sweeps" / "CAM_BACK" / "n015__CAM_BACK__0_3.jpg",
            "folder_missing": tmp_path / "v9"}[case]
    if case == "table_corrupt":
        path.write_text("[{not json")
    elif case != "folder_missing":
        path.unlink()
    err = ValueError if case == "table_corrupt" else FileNotFoundError
    with pytest.raises(err, match=str(path)):
        nusc = nu.NuScenesTables(tmp_path, version=path.name if case == "folder_missing" else "v1.0-mini")
        nu.sample_from_nuscenes(nusc, "s0_1", step="sweep", resolution=None)


def test_devkit_and_bin_layouts_agree(tmp_path):
    """A bin written from the devkit tables (as Omni-Scene's converter does) loads to the same views."""
    tables = _write_devkit(tmp_path)
    token = "scene0_bin001"
    by_token = {r["token"]: r for r in tables["sample_data"]}
    lidar_from_global = np.linalg.inv(_global_from(tables, "sd_LIDAR_TOP_0_2"))
    info = {"sensor_info": {}}
    for c, cam in enumerate(CAMS):
        info["sensor_info"][cam] = []
        for tick in (2, 0, 4):  # centre, first, last
            sd = by_token[f"sd_{cam}_0_{tick}"]
            c2w = lidar_from_global @ _global_from(tables, sd["token"])
            info["sensor_info"][cam].append({"data_path": f"/datasets/nuScenes/{sd['filename']}",
                                             "sensor2lidar_transform": c2w})
            paths = om.bin_asset_paths(tmp_path, sd["filename"])
            for p in (paths.image, paths.intrinsics, paths.metric_depth, paths.rel_disparity):
                p.parent.mkdir(parents=True, exist_ok=True)
            paths.image.write_bytes((tmp_path / sd["filename"]).read_bytes())
            paths.intrinsics.write_text(json.dumps({"camera_intrinsic": _K(c).tolist()}))
    folder = tmp_path / om.BIN_VERSION / "bin_infos_3.2m"
    folder.mkdir(parents=True)
    (folder / f"{token}.pkl").write_bytes(pickle.dumps(info))
    a = om.load_bin(tmp_path, token, pseudo_depth=False, rel_depth=False)
    b = nu.sample_from_nuscenes(nu.NuScenesTables(tmp_path, version="v1.0-mini"), "s0_1", resolution=None)
    assert torch.allclose(a.targets.viewmats, b.targets.viewmats, atol=1e-4)
    assert torch.allclose(a.targets.Ks, b.targets.Ks) and torch.equal(a.targets.images, b.targets.images)
    assert a.novel == b.novel


def test_devkit_object_gives_same_sample(tmp_path):
    """With nuscenes-devkit installed, its NuScenes object reads the tiny layout to the same Sample."""
    pytest.importorskip("nuscenes.nuscenes")
    _write_devkit(tmp_path)
    dk = nu.open_nuscenes(tmp_path, version="v1.0-mini", devkit=True)
    mine = nu.open_nuscenes(tmp_path, version="v1.0-mini")
    assert nu.key_frame_tokens(dk) == nu.key_frame_tokens(mine)
    a = nu.sample_from_nuscenes(dk, "s1_1", step="sweep", resolution=None)
    b = nu.sample_from_nuscenes(mine, "s1_1", step="sweep", resolution=None)
    assert torch.allclose(a.targets.viewmats, b.targets.viewmats, atol=1e-6)
    assert torch.equal(a.targets.images, b.targets.images) and a.targets.names == b.targets.names
