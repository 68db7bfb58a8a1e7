"""RealEstate10K loader on a tiny chunk dataset written here in the pixelSplat / MVSplat format."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from focusgs_warp.data import re10k

RAW_H, RAW_W = 90, 160  # raw frames (RealEstate10K's 360x640, scaled by 1/4)
OUT = (32, 32)
POINT = np.array([0.3, -0.2, 4.0])  # a world point every frame sees


def _camera(scene: int, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """(normalised fx fy cx cy, w2c 4x4) of a frame: a moving camera looking near POINT, rolled."""
    fxyc = np.array([0.9 + 0.02 * frame, 1.55 + 0.01 * scene, 0.5 + 0.01 * frame, 0.48 - 0.01 * scene])
    centre = np.array([0.2 * frame - 0.3, 0.05 * scene, -0.1 * frame])
    aim = POINT + [0.25 * np.sin(frame + scene), 0.15 * np.cos(frame), 0.0]
    z = (aim - centre) / np.linalg.norm(aim - centre)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], axis=1) @ Rotation.from_euler("z", 0.1 * frame).as_matrix()
    w2c = np.eye(4)
    w2c[:3, :3] = R.T
    w2c[:3, 3] = -R.T @ centre
    return fxyc, w2c


def _raw_pixel(scene: int, frame: int, P=POINT) -> np.ndarray:
    """Pixel of P in the raw frame, from the written camera (numpy, independent of the loader)."""
    fxyc, w2c = _camera(scene, frame)
    x, y, z = w2c[:3, :3] @ P + w2c[:3, 3]
    return np.array([fxyc[0] * RAW_W * x / z + fxyc[2] * RAW_W, fxyc[1] * RAW_H * y / z + fxyc[3] * RAW_H])


def _frame(scene: int, frame: int) -> np.ndarray:
    """A dark RGB frame with a bright 9x9 square centred on POINT's pixel."""
    img = np.zeros((RAW_H, RAW_W, 3), np.uint8)
    img[..., 0], img[..., 1] = 30 + 10 * frame, 20 + 30 * scene
    u, v = _raw_pixel(scene, frame)
    yy, xx = np.mgrid[0:RAW_H, 0:RAW_W] + 0.5
    img[(abs(xx - u) < 4.5) & (abs(yy - v) < 4.5)] = 255
    return img


def _jpeg(img: np.ndarray) -> torch.Tensor:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 98])
    assert ok
    return torch.from_numpy(buf.reshape(-1).copy())


def _scene(scene: int, frames: int = 6) -> dict:
    cams = []
    for f in range(frames):
        fxyc, w2c = _camera(scene, f)
        cams.append(np.concatenate([fxyc, [0.0, 0.0], w2c[:3].reshape(-1)]))
    return {"key": f"{scene:016x}", "url": f"https://example.invalid/{scene}",
            "timestamps": torch.arange(frames, dtype=torch.int64) * 33366,
            "cameras": torch.tensor(np.array(cams), dtype=torch.float32),
            "images": [_jpeg(_frame(scene, f)) for f in range(frames)]}


def _write(root) -> dict:
    """Two chunks of one scene each, index.json, and an evaluation index with a null entry."""
    stage = root / "test"
    stage.mkdir(parents=True)
    index = {}
    for c in range(2):
        scene = _scene(c)
        torch.save([scene], stage / f"{c:06d}.torch")
        index[scene["key"]] = f"{c:06d}.torch"
    (stage / "index.json").write_text(json.dumps(index))
    evaluation = {f"{0:016x}": {"context": [0, 5], "target": [1, 3, 4]}, "ffffffffffffffff": None,
                  f"{1:016x}": {"context": [1, 4], "target": [2, 4, 3]}}
    (root / "evaluation_index.json").write_text(json.dumps(evaluation))
    return evaluation


@pytest.fixture
def dataset(tmp_path):
    _write(tmp_path)
    return re10k.Re10kDataset(tmp_path, evaluation_index=tmp_path / "evaluation_index.json", image_shape=OUT)


def _expected_out_pixel(scene: int, frame: int) -> np.ndarray:
    """pixelSplat's cover rule, written out: scale, round the size, centre-crop offset."""
    s = max(OUT[0] / RAW_H, OUT[1] / RAW_W)
    h_s, w_s = round(RAW_H * s), round(RAW_W * s)
    u, v = _raw_pixel(scene, frame)
    return np.array([u * w_s / RAW_W - (w_s - OUT[1]) // 2, v * h_s / RAW_H - (h_s - OUT[0]) // 2])


def _project(views, i, P=POINT) -> np.ndarray:
    cam = views.viewmats[i].double() @ torch.tensor([*P, 1.0], dtype=torch.float64, device=views.viewmats.device)
    pix = views.Ks[i].double() @ cam[:3]
    return (pix[:2] / pix[2]).cpu().numpy()


def test_samples_shapes_order_and_flags(dataset):
    """Null entries are skipped; context -> inputs, target -> targets in index order, novel flags."""
    assert len(dataset) == 2
    s = dataset[1]
    assert s.key == f"{1:016x}"
    assert s.inputs.images.shape == (2, *OUT, 3) and s.targets.images.shape == (3, *OUT, 3)
    assert s.inputs.images.dtype == torch.float32 and 0 <= s.inputs.images.min() <= s.inputs.images.max() <= 1
    assert s.targets.names == [f"{s.key}@{i}" for i in (2, 4, 3)]
    assert s.novel == [True, False, True]
    for i, f in enumerate((2, 4, 3)):
        assert np.allclose(s.targets.viewmats[i].numpy(), _camera(1, f)[1], atol=1e-6)
        # dark background colour survives decoding: red encodes the frame index, RGB order kept
        assert abs(float(s.targets.images[i, 0, 0, 0]) * 255 - (30 + 10 * f)) < 4
        assert abs(float(s.targets.images[i, 0, 0, 1]) * 255 - 50) < 4


def test_projection_matches_written_cameras(dataset, device):
    """The loader's Ks / viewmats project the world point where the written cameras put it."""
    for idx in range(len(dataset)):
        s = dataset[idx].to(device)
        scene = int(s.key, 16)
        frames = [int(n.split("@")[1]) for n in s.inputs.names + s.targets.names]
        views = [(s.inputs, i) for i in range(2)] + [(s.targets, i) for i in range(3)]
        for (v, i), f in zip(views, frames):
            assert np.allclose(_project(v, i), _expected_out_pixel(scene, f), atol=1e-3)


def test_projection_matches_image_content(dataset):
    """The projected point sits on the bright square's centroid in the cropped image."""
    s = dataset[0]
    for views in (s.inputs, s.targets):
        for i in range(views.count):
            bright = views.images[i].mean(dim=-1).numpy()
            w = np.clip(bright - 0.5, 0, None)
            yy, xx = np.mgrid[0:OUT[0], 0:OUT[1]] + 0.5
            centroid = np.array([(w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()])
            assert np.allclose(centroid, _project(views, i), atol=0.35), (i, centroid, _project(views, i))


@pytest.mark.parametrize("shape", [(90, 160), (45, 80), (30, 30), (100, 40), (180, 200)])
def test_cover_crop_shapes_and_principal_point(shape):
    """cover_crop gives the asked shape; a point at the raw centre maps to the crop centre +- offset."""
    image = np.zeros((RAW_H, RAW_W, 3), np.uint8)
    K = np.array([[50.0, 0, RAW_W / 2], [0, 50.0, RAW_H / 2], [0, 0, 1]])
    out, K2 = re10k.cover_crop(image, K, shape)
    assert out.shape == (*shape, 3)
    s = max(shape[0] / RAW_H, shape[1] / RAW_W)
    h_s, w_s = round(RAW_H * s), round(RAW_W * s)
    assert np.isclose(K2[0, 2], w_s / 2 - (w_s - shape[1]) // 2)
    assert np.isclose(K2[1, 2], h_s / 2 - (h_s - shape[0]) // 2)
    assert np.isclose(K2[0, 0], 50.0 * w_s / RAW_W) and np.isclose(K2[1, 1], 50.0 * h_s / RAW_H)


def test_chunk_roundtrip_fields(tmp_path):
    """read_chunk returns the scenes with their key, url, timestamps and cameras."""
    _write(tmp_path)
    (scene,) = re10k.read_chunk(tmp_path / "test" / "000001.torch")
    assert scene.key == f"{1:016x}" and scene.url.endswith("/1") and scene.count == 6
    assert scene.timestamps.dtype == torch.int64 and scene.cameras.shape == (6, 18)
    K, w2c = re10k.camera_matrices(scene.cameras[2], RAW_H, RAW_W)
    fxyc, expected = _camera(1, 2)
    assert np.allclose(K[[0, 1, 0, 1], [0, 1, 2, 2]], fxyc * [RAW_W, RAW_H, RAW_W, RAW_H], atol=1e-4)
    assert np.allclose(w2c, expected, atol=1e-6)


def _corrupt(tmp_path, case):
    stage = tmp_path / "test"
    chunk = stage / "000000.torch"
    if case == "chunk_missing":
        chunk.unlink()
    elif case == "chunk_corrupt":
        chunk.write_bytes(b"not a torch file at all")
    elif case == "jpeg_corrupt":
        scene = _scene(0)
        scene["images"][5] = torch.tensor([1, 2, 3, 4], dtype=torch.uint8)
        torch.save([scene], chunk)
    elif case == "cameras_shape":
        scene = _scene(0)
        scene["cameras"] = scene["cameras"][:, :12]
        torch.save([scene], chunk)
    elif case == "frame_range":
        ev = json.loads((tmp_path / "evaluation_index.json").read_text())
        ev[f"{0:016x}"]["target"] = [1, 6, 2]
        (tmp_path / "evaluation_index.json").write_text(json.dumps(ev))
    elif case == "not_in_chunk":
        torch.save([_scene(1)], chunk)
    return chunk


@pytest.mark.parametrize("case", ["chunk_missing", "chunk_corrupt", "jpeg_corrupt", "cameras_shape",
                                  "frame_range", "not_in_chunk"])
def test_bad_chunks_name_the_file(tmp_path, case):
    """Missing or corrupt chunks, bad JPEG bytes and bad indices raise errors naming the chunk."""
    _write(tmp_path)
    chunk = _corrupt(tmp_path, case)
    ds = re10k.Re10kDataset(tmp_path, evaluation_index=tmp_path / "evaluation_index.json", image_shape=OUT)
    err = FileNotFoundError if case == "chunk_missing" else ValueError
    with pytest.raises(err, match=str(chunk)):
        ds[0]


def test_bad_indexes_name_the_file(tmp_path):
    """index.json / evaluation index problems are reported with the file and the key."""
    _write(tmp_path)
    ev_path = tmp_path / "evaluation_index.json"
    ev = json.loads(ev_path.read_text())
    ev["0123456789abcdef"] = {"context": [0, 1], "target": [2]}
    with pytest.raises(ValueError, match="not indexed"):
        re10k.Re10kDataset(tmp_path, evaluation_index=ev, image_shape=OUT)
    assert len(re10k.Re10kDataset(tmp_path, evaluation_index=ev, image_shape=OUT, allow_missing=True)) == 2
    ev_path.write_text(json.dumps({"a": {"context": [0], "target": "x"}}))
    with pytest.raises(ValueError, match=f"{ev_path}.*'a'"):
        re10k.read_evaluation_index(ev_path)
    (tmp_path / "test" / "index.json").unlink()
    with pytest.raises(FileNotFoundError, match="index.json"):
        re10k.Re10kDataset(tmp_path, evaluation_index=ev, image_shape=OUT)
    with pytest.raises(ValueError, match="image_shape"):
        re10k.load_views(re10k.read_chunk(tmp_path / "test" / "000000.torch")[0], [0], image_shape=(0, 3))
