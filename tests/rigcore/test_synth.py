"""The one image synthesizer: each look key changes what it says, seeded, checked inputs.

Images at half the ZED's 1080p resolution (960 x 540, the same optics scaled) keep the
tests short; the target then spans about 100 px at 1.63 m.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rigcore import geometry as g
from rigcore.config import RigConfig, SimulationConfig, from_dict
from rigcore.errors import ConfigError
from rigcore.optics import zed_hd1080_nominal
from rigcore.synth import SceneLook, SceneRenderer, SceneView, render_target_image
from rigcore.target import as_built, load_target

CAM = zed_hd1080_nominal().scaled(960, 540)


@pytest.fixture(scope="module")
def built():
    return as_built(load_target("cubesat_2u"), 3)


def facing(n_cam: np.ndarray, n_model=(1.0, 0.0, 0.0), range_m: float = 1.63) -> np.ndarray:
    """``T_cam_model`` with the model's ``n_model`` turned onto ``n_cam``, centre on the axis."""
    a = np.asarray(n_model, float) / np.linalg.norm(n_model)
    b = np.asarray(n_cam, float) / np.linalg.norm(n_cam)
    axis = np.cross(a, b)
    ang = math.atan2(np.linalg.norm(axis), float(a @ b))
    R = g.from_rotvec(axis / max(np.linalg.norm(axis), 1e-12) * ang)[:3, :3]
    return g.make_transform(R, [0.0, 0.0, range_m])


def quiet(**kw) -> SceneLook:
    return SceneLook(pixel_noise_dn=0.0, shot_noise_gain=0.0, **kw)


def target_pixels(built, T, look, seed=0):
    r = SceneRenderer(CAM, built, look, seed)
    img = r.render(SceneView(np.eye(4), (T,)), noise=False)
    return img.image.astype(float), img.target_mask, img.background


def test_backgrounds_curtain_dark_wall_bright_clutter_busy(built):
    T = facing((0.3, 0.0, -1.0))
    stats = {}
    for bg in ("clutter", "curtain", "wall"):
        img, mask, _ = target_pixels(built, T, quiet(background=bg))
        grey = img.mean(axis=2)[~mask]
        edges = np.abs(np.diff(img.mean(axis=2), axis=1))
        stats[bg] = (float(np.median(grey)), float((edges > 8).mean()))
    assert stats["curtain"][0] < 12  # black velvet: a few DN
    assert stats["wall"][0] > 100  # a bright wall
    assert 12 < stats["clutter"][0] < 60
    # the cluttered lab has many more strong edges than the curtain
    assert stats["clutter"][1] > 5 * stats["curtain"][1]


def test_exposure_scales_the_signal_in_stops(built):
    T = facing((0.3, 0.0, -1.0))
    _, _, bg0 = target_pixels(built, T, quiet(background="curtain"))
    _, _, bg1 = target_pixels(built, T, quiet(background="curtain", exposure_ev=1.0))
    _, _, bgm = target_pixels(built, T, quiet(background="curtain", exposure_ev=-1.0))
    assert np.median(bg1 / np.maximum(bg0, 1e-6)) == pytest.approx(2.0, rel=1e-4)
    assert np.median(bgm / np.maximum(bg0, 1e-6)) == pytest.approx(0.5, rel=1e-4)
    over, mask, _ = target_pixels(built, T, quiet(exposure_ev=3.0))
    assert (over[mask] >= 255).mean() > 0.2  # over-exposed: the target saturates


def test_dim_is_darker_and_lamp_power_brightens(built):
    T = facing((0.3, 0.0, -1.0))
    lamp, mask, _ = target_pixels(built, T, quiet())
    dim, _, _ = target_pixels(built, T, quiet(lighting="dim"))
    strong, _, _ = target_pixels(built, T, quiet(lamp_power=2.0))
    m_lamp, m_dim, m_strong = (float(x[mask].mean()) for x in (lamp, dim, strong))
    assert m_dim < 0.5 * m_lamp
    assert 1.3 * m_lamp < m_strong < 2.05 * m_lamp


def test_lamp_direction_lights_the_side_it_comes_from(built):
    # long axis vertical; the +x panel faces right of the camera, the +y panel its left
    c = math.sqrt(0.5)
    R = np.column_stack([[c, 0.0, -c], [-c, 0.0, -c], [0.0, 1.0, 0.0]])
    T = g.make_transform(R, [0.0, 0.0, 1.63])
    r = SceneRenderer(CAM, built, quiet(lamp_azimuth_deg=70.0, lamp_elevation_deg=0.0))
    right = r.render(SceneView(np.eye(4), (T,)), noise=False)
    r = SceneRenderer(CAM, built, quiet(lamp_azimuth_deg=-70.0, lamp_elevation_deg=0.0))
    left = r.render(SceneView(np.eye(4), (T,)), noise=False)
    u = np.nonzero(right.target_mask)[1]
    mid = np.median(u)
    img_r, img_l = right.image.mean(axis=2), left.image.mean(axis=2)
    m = right.target_mask
    cols = np.arange(CAM.width)[None, :].repeat(CAM.height, axis=0)
    r_side = m & (cols > mid + 5)
    l_side = m & (cols < mid - 5)
    assert img_r[r_side].mean() > img_r[l_side].mean() + 10
    assert img_l[l_side].mean() > img_l[r_side].mean() + 10


def test_sun_glints_on_a_panel_that_mirrors_it_into_the_camera(built):
    az, el = math.radians(30.0), math.radians(10.0)  # the sun's own direction
    d = np.array([math.sin(az) * math.cos(el), -math.sin(el), -math.cos(az) * math.cos(el)])
    h = d + np.array([0.0, 0.0, -1.0])
    mirror = facing(h)
    away = facing(g.rot_y(math.radians(20.0))[:3, :3] @ h)
    sat = {}
    for name, T in (("mirror", mirror), ("away", away)):
        img, mask, _ = target_pixels(built, T, quiet(lighting="sun", background="curtain"))
        sat[name] = int(((img.max(axis=2) >= 254) & mask).sum())
    lamp, mask, _ = target_pixels(built, mirror, quiet(background="curtain"))
    assert sat["mirror"] > 800  # the panel (~40 x 100 px here) flashes
    assert sat["away"] < 0.1 * sat["mirror"]
    assert int(((lamp.max(axis=2) >= 254) & mask).sum()) < sat["mirror"]


def test_seeded_and_one_pose_image_helper(built):
    T = facing((0.3, 0.0, -1.0))
    a = render_target_image(built, T, CAM, SceneLook(), seed=5)
    b = render_target_image(built, T, CAM, SceneLook(), seed=5)
    c = render_target_image(built, T, CAM, SceneLook(), seed=6)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    grey = render_target_image(built, T, CAM, seed=5, color=False)
    assert grey.shape == (540, 960) and grey.dtype == np.uint8
    with pytest.raises(ValueError, match="T_cam_model"):
        render_target_image(built, np.eye(3), CAM)



def test_frames_reuse_buffers_without_sharing_them_and_noise_follows_its_formula(built):
    # renders compose and noise the frame in buffers kept between frames: each frame is
    # still the same as rendered alone, an image handed out never changes afterwards, and
    # the in-place noise is the formula img + sign * field * sqrt(max(img, 0) k + r^2)
    import cv2

    T1, T2 = facing((0.3, 0.0, -1.0)), facing((-0.2, 0.1, -1.0))
    look = SceneLook()
    r = SceneRenderer(CAM, built, look, 7)
    v1 = SceneView(np.eye(4), (T1,), counter=3)
    v2 = SceneView(np.eye(4), (T2,), counter=4)
    a = r.render(v1).image
    a_kept = a.copy()
    b = r.render(v2).image
    quiet_b = r.render(v2, noise=False).image
    again = r.render(v1).image
    assert np.array_equal(a, a_kept) and np.array_equal(again, a)
    assert np.array_equal(b, SceneRenderer(CAM, built, look, 7).render(v2).image)
    assert not np.array_equal(b, quiet_b)
    # the reference: the clean frame in float, noised out of place (counters 3 and 4 draw
    # the two signs of the noise window)
    clean = SceneRenderer(CAM, built, look, 7)
    signs = set()
    for view, got in ((v1, a), (v2, b)):
        img = clean.background(np.eye(4)).copy()
        roi, colour, alpha = clean._target_layer(view, 1.0)[:3]
        u0, v0, w, h = roi
        colour = cv2.GaussianBlur(colour, (0, 0), look.psf_sigma_px)
        alpha = cv2.GaussianBlur(alpha, (0, 0), look.psf_sigma_px)
        sl = (slice(v0, v0 + h), slice(u0, u0 + w))
        img[sl] = img[sl] * (1 - alpha[:, :, None]) + colour * clean._vignette[sl]
        field, sign = clean._noise_field(view.counter)
        signs.add(sign)
        sigma = cv2.sqrt(np.maximum(img, 0) * np.float32(look.shot_noise_gain)
                         + np.float32(look.pixel_noise_dn ** 2))
        ref = cv2.add(img, cv2.multiply(field if sign > 0 else -field, sigma))
        ref = (np.clip(ref, 0, 255) + np.float32(0.5)).astype(np.uint8)
        assert np.array_equal(got, ref)
    assert signs == {1.0, -1.0}


@pytest.mark.parametrize("kw, match", [
    ({"lighting": "moon"}, "lighting"), ({"background": "sky"}, "background"),
    ({"exposure_ev": 9.0}, "exposure_ev"), ({"lamp_power": -1.0}, "lamp_power"),
    ({"lamp_azimuth_deg": 120.0}, "lamp_azimuth_deg"), ({"clutter": 2.0}, "clutter"),
])
def test_look_rejects_what_it_cannot_draw(kw, match):
    with pytest.raises(ValueError, match=match):
        SceneLook(**kw)


def test_simulation_keys_are_validated_with_their_path():
    with pytest.raises(ConfigError, match="simulation.lighting"):
        from_dict(RigConfig, {"simulation": {"lighting": "moon"}})
    with pytest.raises(ConfigError, match="simulation.camera_elevation_deg"):
        from_dict(RigConfig, {"simulation": {"camera_elevation_deg": 80}})
    cfg = from_dict(RigConfig, {"simulation": {"lighting": "sun", "background": "curtain",
                                               "exposure_ev": -1, "lamp_power": None}})
    assert cfg.simulation == SimulationConfig(lighting="sun", background="curtain", exposure_ev=-1.0)


def test_camera_elevation_looks_down_at_the_target():
    from drivers.world import ManualClock, SimWorld

    for el in (0.0, 20.0):
        w = SimWorld.from_config(RigConfig(simulation=SimulationConfig(camera_elevation_deg=el,
                                                                       target_distance_mm=2500.0)),
                                 clock=ManualClock())
        T_wc = w.T_world_cam(0.0)
        z = T_wc[:3, 2]  # optical axis in the world (z up)
        assert math.degrees(math.asin(-z[2])) == pytest.approx(el, abs=1e-9)
        centre = (w.geometry.T_world_stage @ w.geometry.T_platter_target)[:3, 3]
        assert np.linalg.norm(centre - T_wc[:3, 3]) == pytest.approx(2.5, abs=1e-9)
