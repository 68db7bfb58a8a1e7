"""Tests for the nuScenes camera rig, its resolutions and the ego -> world-to-camera chain."""

from __future__ import annotations

import numpy as np
import pytest

from focusgs_warp.data.rig import (CALIBRATION, CAMERA_NAMES, adjacent_overlap, camera_viewmats, ego_to_scene,
                                   lidar_to_ego, nuscenes_rig, scene_to_world)


def test_intrinsics_rescaled_exactly():
    """fx, cx scale by W/1600 and fy, cy by H/900 (224x400 gives Omni-Scene's fy ~ 315.2)."""
    for res, (h, w) in (("224x400", (224, 400)), ("112x200", (112, 200))):
        rig = nuscenes_rig(res)
        assert (rig.height, rig.width) == (h, w) and rig.names == CAMERA_NAMES
        for K, name in zip(rig.Ks, CAMERA_NAMES):
            f, cx, cy = CALIBRATION[name][:3]
            np.testing.assert_allclose(K, [[f * w / 1600, 0, cx * w / 1600], [0, f * h / 900, cy * h / 900],
                                           [0, 0, 1]], rtol=1e-12)
    assert nuscenes_rig("224x400").Ks[0, 1, 1] == pytest.approx(315.2, abs=0.1)
    with pytest.raises(ValueError, match="resolution"):
        nuscenes_rig("100x100")


def test_camera_axes_in_the_sample_world():
    """At the key frame, world = LiDAR frame (x right, y forward, z up): each optical axis points where its
    name says, the image y axis points down, and the cameras sit about 1.5 m above the ground."""
    rig = nuscenes_rig("112x200")
    e2s = ego_to_scene([3.0, -7.0, 0.0], [0.0, 1.0, 0.0])
    vms = camera_viewmats(rig, scene_to_world(e2s) @ e2s)
    c2w = np.linalg.inv(vms)
    axis = {n: c2w[i, :3, 2] for i, n in enumerate(rig.names)}
    assert axis["CAM_FRONT"][1] > 0.99
    assert axis["CAM_BACK"][1] < -0.99
    assert axis["CAM_FRONT_LEFT"][0] < -0.7 and axis["CAM_FRONT_LEFT"][1] > 0.4
    assert axis["CAM_FRONT_RIGHT"][0] > 0.7 and axis["CAM_BACK_RIGHT"][0] > 0.8 and axis["CAM_BACK_LEFT"][0] < -0.8
    assert (c2w[:, 2, 1] < -0.99).all()  # camera +y (image down) is world -z
    np.testing.assert_allclose(c2w[:, 2, 3], [t[2] - 1.84 for *_, t, _ in CALIBRATION.values()], atol=1e-9)
    rot = c2w[:, :3, :3]
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-4)


def test_projection_of_a_known_point():
    """A point 20 m straight ahead at camera height projects to CAM_FRONT's principal point (within the
    small calibration tilt) and is behind CAM_BACK."""
    rig = nuscenes_rig("224x400")
    e2s = ego_to_scene([0.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    vms = camera_viewmats(rig, scene_to_world(e2s) @ e2s)
    cam_front = np.linalg.inv(vms[0])[:3, 3]
    p = np.append(cam_front + [0.0, 20.0, 0.0], 1.0)
    x = vms[0] @ p
    uv = (rig.Ks[0] @ x[:3])[:2] / x[2]
    assert x[2] == pytest.approx(20.0, rel=1e-3)
    np.testing.assert_allclose(uv, rig.Ks[0, :2, 2], atol=2.0)
    assert (vms[3] @ p)[2] < 0


def test_ego_motion_moves_cameras_along_the_path():
    """An ego 1.6 m further along a diagonal path moves every camera 1.6 m along that direction."""
    rig = nuscenes_rig("112x200")
    fwd = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    a, b = ego_to_scene([0, 0, 0], fwd), ego_to_scene(1.6 * fwd, fwd)
    ca = np.linalg.inv(camera_viewmats(rig, a))[:, :3, 3]
    cb = np.linalg.inv(camera_viewmats(rig, b))[:, :3, 3]
    np.testing.assert_allclose(cb - ca, np.broadcast_to(1.6 * fwd, ca.shape), atol=1e-12)
    np.testing.assert_allclose(lidar_to_ego()[:3, :3] @ [1, 0, 0], [0, -1, 0])  # lidar x = ego right
    with pytest.raises(ValueError, match="forward"):
        ego_to_scene([0, 0, 0], [0, 0, 1])


def test_adjacent_overlap_is_low():
    """Adjacent cameras overlap (no gaps); the mean adjacent horizontal overlap of scene content 20 m away
    is < 15 % (the reference calibration gives 12.5 %; 15.25 % at infinity, the pure-rotation upper
    bound, where BACK_LEFT / FRONT_LEFT reach 21 %), and parallax makes nearer content overlap less."""
    rig = nuscenes_rig("224x400")
    far = adjacent_overlap(rig)
    mid = adjacent_overlap(rig, depth=20.0)
    near = adjacent_overlap(rig, depth=10.0)
    assert len(far) == 6
    assert all(0.03 < v < 0.25 for v in far.values())
    assert np.mean(list(mid.values())) < 0.15
    assert np.mean(list(far.values())) < 0.16
    assert np.mean(list(near.values())) < np.mean(list(mid.values())) < np.mean(list(far.values()))
