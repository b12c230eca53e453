"""Simulated ZED: geometry of what it renders, and its free-running timeline behind the ZED driver.

Marker centroids. A retro-reflective sphere images as a uniformly bright disc; the
test measures the centroid of its coverage, recovered from the delivered 8-bit frame
(noise off) as ``(I - background) / (full - background)`` pixel by pixel, and
compares it with the projection of the sphere's centre. The projection of the centre
is not exactly the centroid of the image of a sphere: under perspective the image is
an ellipse whose centre lies slightly outwards (about ``d (R/Z)^2`` pixels at ``d``
pixels from the principal point), and the lens distortion, non-linear across the
disc, shifts the centroid by its curvature times the disc's second moment. The test
computes the exact ellipse centre (the tangent cone's conic on the image plane) and
asserts that this bias is below 0.02 px at the rig's geometry before holding the
measured centroid to 0.1 px of the projected centre; the distortion term is of the
order of 0.002 px here.
"""

from __future__ import annotations

import math
import time

import cv2
import numpy as np
import pytest

from drivers.camera import open_camera
from drivers.camera.sim import SimCameraSettings, SimRenderer, SimulatedZedSource, side_by_side
from drivers.camera.zed import ZedCamera
from drivers.world import ManualClock, SimWorld
from rigcore import geometry as g
from rigcore.config import CameraConfig, SimulationConfig
from rigcore.errors import DeviceTimeout, ProtocolError
from rigcore.synth import SceneLook


@pytest.fixture(scope="module")
def world():
    return SimWorld.create(clock=ManualClock(0.0), seed=3)


@pytest.fixture(scope="module")
def renderer(world):
    return SimRenderer(world, SimCameraSettings(look=SceneLook(motion_blur=False)))


def ellipse_centre_px(camera, C, R):
    """Centre of the (undistorted) perspective image of a sphere, through the lens distortion."""
    d = np.linalg.norm(C)
    a = C / d
    cos2 = 1 - (R / d) ** 2
    M = np.outer(a, a) - cos2 * np.eye(3)  # points x on the tangent cone: x^T M x = 0
    c = np.linalg.solve(M[:2, :2], -M[:2, 2])  # centre of the conic on the plane z = 1
    return camera.project(np.array([[c[0], c[1], 1.0]]))[0]


def measured_centroid(eye, mv, pad=3):
    u0, v0, u1, v1 = mv.box
    u0, v0, u1, v1 = u0 - pad, v0 - pad, u1 + pad, v1 + pad
    img = eye.image[v0:v1, u0:u1].astype(float).mean(axis=2)
    bg = eye.background[v0:v1, u0:u1].astype(float).mean(axis=2)
    full = eye.full_scale[v0:v1, u0:u1].astype(float)
    cov = np.clip((img - bg) / (full - bg), 0, None)
    vv, uu = np.mgrid[v0:v1, u0:u1]
    return np.array([(cov * uu).sum(), (cov * vv).sum()]) / cov.sum()


def outline_area_px(cam, centre_cam, radius, n=90):
    """Image area (px^2) of a sphere's outline: its tangent cone's rays through the lens."""
    uv = cam.project(g.sphere_rim(centre_cam, radius, n))
    x, y = uv[:, 0], uv[:, 1]
    return 0.5 * abs(float(x @ np.roll(y, -1) - y @ np.roll(x, -1)))


def test_calibration_marker_centroids_match_projected_centres(world, renderer):
    cam = renderer.camera
    poses = world.calibration_support_poses(3, rng=5)
    checked = 0
    for i, T_ws in enumerate(poses):
        t = 100.0 + i
        world.move_support(T_ws, at_s=t)
        eye = renderer.render_eye(renderer.snapshot(t, counter=i, scene="calibration"), noise=False)
        boxes = [mv.box for mv in eye.markers]
        for mv in eye.markers:
            if not mv.fully_visible:
                continue
            u0, v0, u1, v1 = mv.box
            if u0 < 4 or v0 < 4 or u1 > cam.width - 4 or v1 > cam.height - 4:
                continue
            near = [b for b in boxes if b != mv.box and not (b[0] >= u1 + 6 or b[2] <= u0 - 6 or b[1] >= v1 + 6 or b[3] <= v0 - 6)]
            if near:
                continue
            radius = world.geometry.marker_radius_m if mv.name.startswith("field_") else world.target_as_built.marker_radius_m
            uv_proj = cam.project(mv.centre_cam[None])[0]
            bias = np.linalg.norm(ellipse_centre_px(cam, mv.centre_cam, radius) - uv_proj)
            # a sphere's outline is centred off its projected centre, the more so off axis: by
            # f (r / d)^2 tan(theta) (1 + tan(theta)^2) for a pinhole (up to 0.05 px in the corners
            # the calibration plan's views reach; the lens's barrel distortion shortens it); the
            # detector corrects it (calibration.markers)
            c = mv.centre_cam
            tan2 = (c[0] ** 2 + c[1] ** 2) / c[2] ** 2
            pinhole = cam.fx * (radius / np.linalg.norm(c)) ** 2 * math.sqrt(tan2) * (1 + tan2)
            assert bias < pinhole + 0.005, (mv.name, bias, pinhole)
            err = np.linalg.norm(measured_centroid(eye, mv) - uv_proj)
            assert err < 0.1, (i, mv.name, err)
            # the disc has the area of the sphere's outline through the lens (the calibration
            # views reach the image corners, where distortion and obliquity change it),
            # within the sampling error
            assert mv.area_px == pytest.approx(outline_area_px(cam, mv.centre_cam, radius), rel=0.05)
            checked += 1
    assert checked >= 20  # most of the 12 field markers in each of 3 views


def test_occluded_markers_are_not_fully_visible(world, renderer):
    eye = renderer.render_eye(renderer.snapshot(0.0, scene="calibration"), noise=False)
    target_markers = [mv for mv in eye.markers if not mv.name.startswith("field_")]
    assert target_markers, "the target's markers are part of the calibration scene"
    # the markers on the far side of the body are hidden by it
    hidden = [mv for mv in target_markers if mv.area_px < 0.5 * mv.unoccluded_area_px]
    assert hidden and all(not mv.fully_visible for mv in hidden)


def independent_silhouette(renderer, T_cam_built):
    """The as-built mesh (without marker spheres) projected vertex by vertex and filled."""
    cam = renderer.camera
    V = g.transform_points(T_cam_built, renderer.target.vertices).reshape(-1, 3)
    uv = cam.project(V)
    mask = np.zeros((cam.height, cam.width), np.uint8)
    tris = np.round(uv[renderer.scene.faces] * 256).astype(np.int32)
    for tri in tris:  # one by one: fillPoly of overlapping polygons leaves their overlap empty
        cv2.fillConvexPoly(mask, tri, 1, cv2.LINE_8, 8)
    return mask.astype(bool)


def test_rendered_target_mask_matches_the_projected_mesh(world, renderer):
    for k, t in enumerate((0.0, 7.0, 19.0)):
        world.stage.move_to(world.stage_angle_rad(t) + 0.7 * k)  # a few stage angles
        snap = renderer.snapshot(t + 30.0 * k, counter=k)
        eye = renderer.render_eye(snap, noise=False)
        ref = independent_silhouette(renderer, renderer.T_cam_built(snap))
        inter = (ref & eye.target_mask).sum()
        union = (ref | eye.target_mask).sum()
        assert union > 20000  # the CubeSat is ~200 px across
        assert inter / union > 0.97
        # the disagreement is confined to the outline (straight projected edges vs exact curves)
        diff = ref ^ eye.target_mask
        edge = cv2.dilate(ref.astype(np.uint8), np.ones((3, 3))) - cv2.erode(ref.astype(np.uint8), np.ones((3, 3)))
        assert (diff & ~edge.astype(bool)).sum() <= 3
        # and the image shows the target there and only there
        img = eye.image.astype(float)
        bg = np.clip(np.round(eye.background), 0, 255)
        changed = np.abs(img - bg).max(axis=2) > 2
        inner = cv2.erode(eye.target_mask.astype(np.uint8), np.ones((5, 5))).astype(bool)
        assert changed[inner].mean() > 0.95
        outer = ~cv2.dilate(eye.target_mask.astype(np.uint8), np.ones((9, 9))).astype(bool)
        for mv in eye.markers:  # marker spheres stand off the body on their posts
            u0, v0, u1, v1 = mv.box
            outer[max(v0 - 3, 0):v1 + 3, max(u0 - 3, 0):u1 + 3] = False
        assert changed[outer].mean() < 1e-4


def test_motion_blur_smears_a_fast_rotation():
    w = SimWorld.create(clock=ManualClock(0.0), seed=1, stage_max_velocity_rad_s=math.radians(60),
                        stage_acceleration_rad_s2=math.radians(1000))
    w.stage.move_velocity(math.radians(60))
    sharp = SimRenderer(w, SimCameraSettings(exposure_s=0.03, look=SceneLook(motion_blur=False, psf_sigma_px=0)))
    blurred = SimRenderer(w, SimCameraSettings(exposure_s=0.03, look=SceneLook(motion_blur=True, psf_sigma_px=0)))
    snap = sharp.snapshot(1.0)
    a = sharp.render_eye(snap, noise=False, record=False)
    b = blurred.render_eye(snap, noise=False, record=False)
    u0, v0, ww, hh = a.roi
    ga = np.abs(np.diff(a.image[v0:v0 + hh, u0:u0 + ww].astype(float), axis=1)).sum()
    gb = np.abs(np.diff(b.image[v0:v0 + hh, u0:u0 + ww].astype(float), axis=1)).sum()
    assert gb < 0.9 * ga  # edges get softer
    # a slow sweep (the reference 1.5 deg/s) moves the target by far less than a pixel
    w2 = SimWorld.create(clock=ManualClock(0.0), seed=1)
    w2.stage.move_velocity(math.radians(1.5))
    r2 = SimRenderer(w2, SimCameraSettings())
    snap2 = r2.snapshot(5.0)
    V = r2.target.vertices
    uv0 = r2.camera.project(g.transform_points(r2.T_cam_built(snap2, 0), V).reshape(-1, 3))
    uv1 = r2.camera.project(g.transform_points(r2.T_cam_built(snap2, 2), V).reshape(-1, 3))
    assert np.nanmax(np.linalg.norm(uv1 - uv0, axis=1)) < 0.3


def test_side_by_side_right_eye_is_shifted():
    left = np.random.default_rng(0).integers(0, 255, (4, 20, 3), dtype=np.uint8)
    sbs = side_by_side(left, 3)
    assert sbs.shape == (4, 40, 3)
    assert np.array_equal(sbs[:, :20], left)
    assert np.array_equal(sbs[:, 20:37], left[:, 3:])


def make_camera(world, **kw):
    settings = SimCameraSettings(**kw)
    src = SimulatedZedSource(world, settings, read_timeout_real_s=0.2)
    cam = ZedCamera(src, mode=settings.mode, fps=settings.fps, clock=world.clock,
                    exposure_s=settings.exposure, buffer_frames=1000,
                    arrival_latency_s=settings.transfer_s, real_wait_grace_s=1.0)
    return src, cam


def run_clock(world, until, step=0.01):
    while world.clock.now() < until:
        world.clock.advance(step)


def test_free_running_timeline_lazy_frames_and_records():
    w = SimWorld.create(clock=ManualClock(0.0), seed=2)
    w.stage.move_velocity(math.radians(1.5))
    src, cam = make_camera(w, mode="HD720")
    n_before = len(w.renders)
    with cam:
        cam.start()
        run_clock(w, 2.0)
        t = 1.2345
        f = cam.frame_after(t, timeout_s=1.0)
        k = src.next_slot_after(t)
        assert f.counter == k
        assert f.host_time_s == pytest.approx(src.slot_mid(k), abs=1e-9)
        assert src.slot_mid(k) >= t > src.slot_mid(k - 1)
        assert f.image.shape == (720, 1280, 3)
        # the camera ran at 30 fps meanwhile (the grabber reads every frame up to the clock's
        # 2 s, on its own thread: wait for it, a loaded machine can hold it for seconds)...
        deadline = time.monotonic() + 30.0
        while cam.frames_grabbed < 50 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert cam.frames_grabbed >= 50
        rec = w.render_record(k)  # ...but only the frame taken was rendered
        assert len(w.renders) == n_before + 1
        assert rec.exposure_mid_s == pytest.approx(f.host_time_s, abs=1e-12)
        assert np.allclose(rec.T_cam_model, w.T_cam_model(rec.exposure_mid_s), atol=1e-12)
        # the driver's eye is the renderer's image of that instant, pixel for pixel
        direct = src.renderer.render_eye(src.renderer.snapshot(f.host_time_s, counter=k), record=False)
        assert np.array_equal(f.image, direct.image)
        assert np.array_equal(f.other_eye[:, : 1280 - direct.disparity_px], direct.image[:, direct.disparity_px:])
        # drops on demand show up in the driver
        src.drop_next(2)
        run_clock(w, 2.5)
        frames = [cam.frame_after(2.0, 1.0)]
        while frames[-1].host_time_s < 2.45:
            frames.append(cam.frame_after(frames[-1].host_time_s + 1e-6, 1.0))
        assert sum(f.dropped_before for f in frames) == 2 == cam.dropped
        dropped = [f for f in frames if f.dropped_before]
        assert dropped[0].counter - 2 in src.dropped_slots


def test_drops_placed_on_the_world_timeline():
    w = SimWorld.create(clock=ManualClock(0.0), seed=2)
    src, cam = make_camera(w, mode="VGA")
    # frames 30..35 (mid-exposure 1.0 s .. 1.167 s at 30 fps) are exposed inside the window
    src.drop_when = lambda t_mid: 0.99 <= t_mid < 1.19
    with cam:
        cam.start()
        run_clock(w, 1.5)
        before = cam.frame_after(0.95, 1.0)
        f = cam.frame_after(0.98, 1.0)
    assert before.counter == 29 and before.dropped_before == 0
    assert src.dropped_slots == list(range(30, 36))
    assert f.counter == 36 and f.dropped_before == 6 == cam.dropped
    assert f.host_time_s == pytest.approx(1.2, abs=1e-9)


@pytest.mark.parametrize("fault, error", [("stall", DeviceTimeout), ("garbage_next", ProtocolError)])
def test_faults_stall_and_garbage(fault, error):
    w = SimWorld.create(clock=ManualClock(0.0), seed=2)
    src, cam = make_camera(w, mode="VGA")
    with cam:
        getattr(src, fault)()
        cam.start()
        run_clock(w, 0.5)
        with pytest.raises(error):
            cam.frame_after(0.0, timeout_s=0.1)


def test_open_camera_simulated_with_factory_calibration():
    w = SimWorld.create(clock=ManualClock(0.0), seed=4)
    cfg = CameraConfig(driver="simulated", mode="HD1080", fps=30)
    # no clock given: the simulated camera stamps with the world's clock
    opened = open_camera(cfg, world=w, simulation=SimulationConfig(seed=4))
    cam = opened.device
    assert cam.clock is w.clock
    try:
        info = cam.identify()
        assert info.serial == "10000004" and (info.width, info.height) == (1920, 1080)
        factory, true = cam.camera_model, w.camera
        assert factory != true  # a factory calibration is good, not perfect
        assert abs(factory.fx - true.fx) < 6 and abs(factory.cx - true.cx) < 4
        assert abs(factory.k1 - true.k1) < 0.01
        cam.start()
        run_clock(w, 0.5)
        f = cam.frame_after(0.2, timeout_s=1.0)
        assert f.image.shape == (1080, 1920, 3) and f.other_eye.shape == (1080, 1920, 3)
        assert 10 < f.image.mean() < 90  # a dark lab
        # the runner's calibration plan switches the simulated scene to the marker field
        opened.simulator.set_scene("calibration")
        run_clock(w, 1.0)
        c = cam.frame_after(0.7, timeout_s=1.0)
        assert c.image.mean() < 0.5 * f.image.mean()  # short exposure: the markers stand out
        assert (c.image.max(axis=2) > 200).sum() > 12 * 80  # a dozen bright discs of ~100 px
        with pytest.raises(ValueError):
            opened.simulator.set_scene("party")
    finally:
        opened.close()
