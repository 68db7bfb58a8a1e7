"""Scene assembly (focusgs_warp.viewer.scene) and the viewer camera (render.py), without a browser."""

import itertools

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from synthetic import RED, rig_cameras, synthetic_scene

from focusgs_warp.viewer.render import RenderMode, panel_size, render_frame, viewer_camera
from focusgs_warp.viewer.scene import (PART_COLORS, ColorBy, Part, ViewerScene, ViewState, covariances,
                                       frustum_layers, frustum_pose, initial_view, matrix_to_wxyz, scene_layers,
                                       vertical_fov, visible_gaussians)


def names(layers):
    return [layer.name for layer in layers]


@pytest.mark.parametrize("parts", [frozenset(c) for n in range(4) for c in itertools.combinations(list(Part)[:3], n)])
@pytest.mark.parametrize("extras", list(itertools.product([False, True], repeat=3)))
def test_layers_follow_every_toggle(parts, extras):
    """One splat node per part switched on and present; frusta, segments and queries by their toggles."""
    scene = synthetic_scene(with_volume=True)
    cams, segs, queries = extras
    layers = scene_layers(scene, ViewState(parts=parts, cameras=cams, segments=segs, queries=queries))
    expected = [f"/gaussians/{p.value}" for p in scene.parts if p in parts]
    expected += [f"/cameras/{i:02d}_CAM_{i}" for i in range(6)] if cams else []
    expected += ["/segments"] if segs else []
    expected += ["/queries"] if queries else []
    assert names(layers) == expected
    for layer in layers:
        if layer.kind == "splats":
            n = scene.parts[Part(layer.name.rsplit("/", 1)[1])].count
            assert layer.data["centers"].shape == (n, 3) and layer.data["covariances"].shape == (n, 3, 3)
            assert layer.data["rgbs"].shape == (n, 3) and layer.data["opacities"].shape == (n, 1)


def test_absent_parts_and_inputs_add_nothing():
    g = synthetic_scene().parts[Part.BASE]
    scene = ViewerScene(parts={Part.OTHER: g})  # a PLY: no cameras, segments or queries
    assert names(scene_layers(scene, ViewState())) == ["/gaussians/gaussians"]
    assert scene_layers(scene, ViewState(parts=frozenset({Part.BASE, Part.COMPLETION}))) == []
    assert visible_gaussians(scene, ViewState(parts=frozenset())) is None


def test_colour_by_changes_only_the_colours_and_the_variant():
    scene = synthetic_scene()
    by = {c: scene_layers(scene, ViewState(color_by=c, cameras=False, segments=False, queries=False)) for c in ColorBy}
    rgb, part, opac = (by[c][1] for c in (ColorBy.RGB, ColorBy.PART, ColorBy.OPACITY))  # the G_comp node
    assert {rgb.variant, part.variant, opac.variant} == {"RGB", "part", "opacity"}
    np.testing.assert_allclose(rgb.data["rgbs"], np.tile(RED, (len(rgb.data["rgbs"]), 1)), atol=1e-6)
    np.testing.assert_allclose(part.data["rgbs"][0] * 255, PART_COLORS[Part.COMPLETION], atol=1e-3)
    np.testing.assert_array_equal(rgb.data["centers"], opac.data["centers"])
    # opacity colouring is monotone in opacity (viridis: dark purple at 0 -> yellow at 1, green rises)
    g = scene.parts[Part.BASE]
    g.opacities[:] = torch.linspace(0.01, 0.99, g.count)
    layer = scene_layers(scene, ViewState(parts=frozenset({Part.BASE}), color_by=ColorBy.OPACITY, cameras=False))[0]
    assert np.all(np.diff(layer.data["rgbs"][:, 1]) >= 0) and layer.data["rgbs"][-1, 1] > layer.data["rgbs"][0, 1] + 0.5


def test_covariances_match_scipy_rotations():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(50, 4, generator=g).double().numpy()
    s = torch.rand(50, 3, generator=g).double().numpy() + 0.1
    rot = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()  # scipy is xyzw
    expected = rot @ (s[:, :, None] ** 2 * np.eye(3)) @ rot.transpose(0, 2, 1)
    np.testing.assert_allclose(covariances(q, s), expected, atol=1e-12)


def test_frustum_poses_match_the_cameras():
    """A frustum's wxyz/position maps camera points to where the viewmat's inverse puts them."""
    import viser.transforms as vtf

    cams = rig_cameras()
    layers = frustum_layers(cams, None)
    g = torch.Generator().manual_seed(1)
    pts_cam = torch.randn(20, 3, generator=g).double().numpy() + np.array([0, 0, 5.0])
    for i, layer in enumerate(layers):
        w2c = cams.viewmats[i].double().numpy()
        wxyz, position = layer.data["wxyz"], layer.data["position"]
        # viser's own transform of the node (independent quaternion code)
        world = vtf.SE3.from_rotation_and_translation(vtf.SO3(wxyz), position).apply(pts_cam)
        back = (w2c[:3, :3] @ world.T).T + w2c[:3, 3]
        np.testing.assert_allclose(back, pts_cam, atol=1e-5)  # float32 viewmats
        np.testing.assert_allclose(layer.data["fov"], 2 * np.arctan(16 / 51.2), atol=1e-12)
        assert layer.data["aspect"] == 2.0 and layer.data["image"] is None
    # looking along +y: the camera's z axis is world +y, its y axis (down) world -z
    wxyz, _ = frustum_pose(cams.viewmats[0].double().numpy())
    np.testing.assert_allclose(vtf.SO3(wxyz).as_matrix()[:, 2], [0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(vtf.SO3(wxyz).as_matrix()[:, 1], [0, 0, -1], atol=1e-6)


def test_frustum_images_are_the_input_images():
    scene = synthetic_scene()
    layers = frustum_layers(scene.cameras, scene.images)
    np.testing.assert_array_equal(layers[2].data["image"], (scene.images[2].numpy() * 255).round().astype(np.uint8))


@pytest.mark.parametrize("seed", range(5))
def test_matrix_to_wxyz_round_trips(seed):
    rot = Rotation.random(random_state=seed).as_matrix()
    q = matrix_to_wxyz(rot)
    np.testing.assert_allclose(Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix(), rot, atol=1e-12)
    assert q[0] >= 0


def test_viewer_camera_inverts_the_frustum_pose():
    """Browser camera (wxyz, position, fov) -> viewmat, K: back to the input camera for a centred K."""
    cams = rig_cameras()
    for i in range(cams.count):
        w2c, K = cams.viewmats[i].double().numpy(), cams.Ks[i].double().numpy()
        wxyz, position = frustum_pose(w2c)
        viewmat, K2 = viewer_camera(wxyz, position, vertical_fov(K, cams.height), cams.width, cams.height)
        np.testing.assert_allclose(viewmat, w2c, atol=1e-6)
        np.testing.assert_allclose(K2[1, 1], K[1, 1], rtol=1e-9)
        np.testing.assert_allclose(K2[:2, 2], K[:2, 2])
    assert panel_size(2.0, 320) == (320, 160) and panel_size(0.5, 320) == (160, 320)


def test_render_frame_puts_a_gaussian_ahead_at_the_centre(device):
    """Through the browser camera: a Gaussian on the optical axis lands in the middle of the panel."""
    from focusgs_warp.model.gaussians import Gaussians

    wxyz, position = frustum_pose(rig_cameras().viewmats[0].double().numpy())  # at (0, 0, 1.5) looking along +y
    viewmat, K = viewer_camera(wxyz, position, np.radians(60), 64, 48)
    g = Gaussians(means=torch.tensor([[0.0, 5.0, 1.5]]), quats=torch.tensor([[1.0, 0, 0, 0]]),
                  scales=torch.full((1, 3), 0.1), opacities=torch.tensor([0.95]), colors=torch.tensor([[1.0, 0, 0]]))
    frames = {m: render_frame(g.to(device), viewmat, K, 64, 48, m, device=device) for m in RenderMode}
    img = frames[RenderMode.RGB].image
    assert img.shape == (48, 64, 3) and img[24, 32, 0] > 150 and img[24, 32, 1] < 30
    assert img[2, 2].max() == 0 and frames[RenderMode.RGB].count == 1 and frames[RenderMode.RGB].milliseconds > 0
    assert frames[RenderMode.ALPHA].image[24, 32, 0] > 150 and frames[RenderMode.ALPHA].image[2, 2, 0] == 0
    assert frames[RenderMode.DEPTH].image[24, 32].max() > 0 and frames[RenderMode.DEPTH].image[2, 2].max() == 0
    assert render_frame(None, viewmat, K, 64, 48, RenderMode.RGB, device=device).image.max() == 0


def test_initial_view_looks_from_behind_and_above_the_rig():
    position, look_at = initial_view(synthetic_scene())
    assert position[1] < 0 < look_at[1] and position[2] > 5.0  # behind (-y), above, looking forward (+y)
    position, look_at = initial_view(ViewerScene(parts=synthetic_scene().parts))
    assert position[2] > look_at[2]


def test_scene_checks_shapes():
    scene = synthetic_scene()
    with pytest.raises(ValueError, match="parts"):
        ViewerScene(parts={})
    with pytest.raises(ValueError, match="images"):
        ViewerScene(parts=scene.parts, cameras=scene.cameras, images=scene.images[:2])
    with pytest.raises(ValueError, match="segments"):
        ViewerScene(parts=scene.parts, segments=torch.zeros(4, 3))
    with pytest.raises(ValueError, match="queries"):
        ViewerScene(parts=scene.parts, queries=torch.zeros(4, 2))


def test_render_frame_puts_the_sky_behind_the_gaussians(device):
    """RGB: a pixel no Gaussian covers shows the sky along its own ray (ray from K and the camera's pose,
    computed here by hand); the covered centre gets it with weight 1 - alpha; depth and alpha ignore it."""
    from focusgs_warp.model.gaussians import Gaussians
    from focusgs_warp.model.sky import Sky

    coeffs = torch.zeros(4, 3)
    coeffs[2, 0], coeffs[3, 1], coeffs[1, 2] = 4.0, 4.0, 4.0  # pre-sigmoid colour ~ (z, x, y) of the direction
    sky = Sky(coeffs=coeffs, degree=1)
    wxyz, position = frustum_pose(rig_cameras().viewmats[0].double().numpy())
    viewmat, K = viewer_camera(wxyz, position, np.radians(60), 64, 48)
    g = Gaussians(means=torch.tensor([[0.0, 5.0, 1.5]]), quats=torch.tensor([[1.0, 0, 0, 0]]),
                  scales=torch.full((1, 3), 0.1), opacities=torch.tensor([0.95]), colors=torch.tensor([[1.0, 0, 0]]))
    frames = {m: render_frame(g.to(device), viewmat, K, 64, 48, m, device=device, sky=sky) for m in RenderMode}
    plain = {m: render_frame(g.to(device), viewmat, K, 64, 48, m, device=device) for m in RenderMode}
    c2w = np.linalg.inv(viewmat)
    u, v = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    d = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ c2w[:3, :3].T
    behind = sky.colour(torch.tensor(d / np.linalg.norm(d, axis=-1, keepdims=True), dtype=torch.float32)).numpy()
    alpha = frames[RenderMode.ALPHA].image[..., :1] / 255.0
    assert alpha.max() > 0.5 and (alpha == 0).mean() > 0.9  # covered centre, uncovered rest
    want = np.clip(plain[RenderMode.RGB].image / 255.0 + (1.0 - alpha) * behind, 0, 1)
    np.testing.assert_allclose(frames[RenderMode.RGB].image / 255.0, want, atol=2.5 / 255)
    for m in (RenderMode.DEPTH, RenderMode.ALPHA):
        assert np.array_equal(frames[m].image, plain[m].image)
    empty = render_frame(None, viewmat, K, 64, 48, RenderMode.RGB, device=device, sky=sky)
    assert empty.count == 0 and np.array_equal(empty.image[2, 2], frames[RenderMode.RGB].image[2, 2])
