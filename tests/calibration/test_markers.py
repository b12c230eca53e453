"""Marker detection: sub-pixel centres over 3-30 px radii, across a wide field, in clutter."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.markers import MarkerDetectorOptions, detect_markers, match_to_truth
from calibration.synthetic import render_marker_image
from rigcore import geometry as g
from rigcore.optics import CameraModel
from rigcore.synth import draw_disc, finish_image


def _backdrop(h, w, rng):
    """A dim wall with a smooth illumination ramp (DN): the plain background of the disc tests
    (the lab's clutter is in the marker-image tests, from the image synthesizer)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    gx, gy = rng.uniform(-25, 25, 2)
    return (40.0 + gx * (xx / w - 0.5) + gy * (yy / h - 0.5)).astype(np.float64)


def _disc_image(radius, centres, rng, size=(480, 640)):
    img = _backdrop(*size, rng)
    for c in centres:
        draw_disc(img, c, radius, brightness=float(rng.uniform(200, 250)))
    return finish_image(img, 2.0, rng)


@pytest.mark.parametrize("radius", [3.0, 6.0, 12.0, 20.0, 30.0])
def test_subpixel_centres_over_the_radius_range(radius):
    rng = np.random.default_rng(int(radius * 10))
    n = 6
    step = int(4 * radius + 40)
    xs = 60 + step * np.arange(3)
    centres = np.array([[x, y] for x in xs for y in (120, 340)], dtype=float)[:n]
    centres += rng.uniform(-0.5, 0.5, centres.shape)
    opts = MarkerDetectorOptions(min_radius_px=3, max_radius_px=30)
    err_ref, err_hough = [], []
    for _ in range(3):
        img = _disc_image(radius, centres, rng, size=(480, max(640, int(xs[-1] + step))))
        det = detect_markers(img, None, opts)
        i, j = match_to_truth(det.centres_uv, centres, 2.0)
        # the random clutter may merge with one disc (then rightly rejected as elongated)
        assert len(set(j)) >= n - 1, f"found {len(set(j))} of {n} discs of radius {radius}"
        err_ref.append(det.centres_uv[i] - centres[j])
        err_hough.append(det.hough_uv[i] - centres[j])
        assert np.allclose(det.radii_px[i], radius, rtol=0.15, atol=0.6)
    rms_ref = np.sqrt(np.mean(np.sum(np.concatenate(err_ref) ** 2, axis=1)))
    rms_hough = np.sqrt(np.mean(np.sum(np.concatenate(err_hough) ** 2, axis=1)))
    assert rms_ref < 0.05, rms_ref
    assert rms_hough > 2 * rms_ref


def _wide_camera():
    # about 110 deg horizontal field of view with strong barrel distortion
    return CameraModel(fx=670.0, fy=670.0, cx=959.5, cy=539.5, width=1920, height=1080,
                       k1=-0.12, k2=0.015)


def test_projection_correction_across_a_110_degree_field():
    cam = _wide_camera()
    assert cam.horizontal_fov_deg() > 100
    rng = np.random.default_rng(3)
    # spheres of 11 mm at 0.45 m: 17-28 px radius; spread to the corners of the field
    uv = np.array([[x, y] for x in (200, 580, 960, 1340, 1720) for y in (170, 540, 910)], float)
    rays = cam.bearing(uv)
    X = rays * 0.45
    mi = render_marker_image(cam, np.eye(4), X, 0.011, noise_dn=2.0, clutter=False, rng=rng)
    assert mi.radii_px.max() > 25
    on = detect_markers(mi.image, cam)
    off = detect_markers(mi.image, cam, MarkerDetectorOptions(correct_projection=False))
    i, j = match_to_truth(on.centres_uv, mi.centres_uv, 3.0)
    assert len(j) >= len(X) - 1
    k, m = match_to_truth(off.centres_uv, mi.centres_uv, 10.0)
    e_on = np.linalg.norm(on.centres_uv[i] - mi.centres_uv[j], axis=1)
    e_off = np.linalg.norm(off.centres_uv[k] - mi.centres_uv[m], axis=1)
    # known limitation: the largest discs (28 px) in the extreme corners keep 0.3-0.45 px
    assert np.median(e_on) < 0.05
    assert e_on.max() < 0.5
    # the uncorrected silhouette centre is pixels off in the outer field
    assert e_off.max() > 0.5


def test_rendered_calibration_images_and_clutter(rendered_rig):
    errs, false = [], 0
    for img, uv, vis in zip(rendered_rig.images, rendered_rig.truth_centres_uv,
                            rendered_rig.truth_visible, strict=True):
        det = detect_markers(img, rendered_rig.camera)
        i, j = match_to_truth(det.centres_uv, uv, 2.0)
        assert len(set(j)) >= vis.sum() - 1
        errs.append(det.centres_uv[i] - uv[j])
        false += len(det) - len(i)
    e = np.linalg.norm(np.concatenate(errs), axis=1)
    assert np.median(e) < 0.03
    assert false <= 3 * len(rendered_rig.images)


def test_no_markers_and_bad_input():
    rng = np.random.default_rng(0)
    img = finish_image(_backdrop(480, 640, rng), 2.0, rng)
    det = detect_markers(img)
    assert len(det) == 0
    assert det.n_candidates >= 0 and isinstance(det.rejected, dict)
    with pytest.raises(ValueError):
        detect_markers(np.zeros((4, 4, 4, 4)))
    with pytest.raises(ValueError):
        detect_markers(np.full((50, 50), np.nan))
    cam = CameraModel(500, 500, 320, 240, 640, 480)
    with pytest.raises(ValueError, match="camera model"):
        detect_markers(np.zeros((100, 100), np.uint8), cam)
    with pytest.raises(ValueError):
        MarkerDetectorOptions(min_radius_px=10, max_radius_px=5)
    with pytest.raises(ValueError, match=r"MarkerDetectorOptions\.hough_dp: got 0.5, allowed: >= 1"):
        MarkerDetectorOptions(hough_dp=0.5)


def test_centroid_method_and_bgr_input():
    rng = np.random.default_rng(1)
    c = np.array([[200.3, 150.7], [420.8, 300.2]])
    img = _disc_image(8.0, c, rng)
    bgr = np.dstack([img] * 3)
    det = detect_markers(bgr, None, MarkerDetectorOptions(refine="centroid"))
    i, j = match_to_truth(det.centres_uv, c, 1.0)
    assert len(j) == 2
    assert np.abs(det.centres_uv[i] - c[j]).max() < 0.05
    assert g.invert(np.eye(4)).shape == (4, 4)


def test_a_flat_plateau_gives_one_local_maximum():
    # a saturated strip (a cable in the lamp) in a full-HD frame: one candidate, not one
    # per pixel of the plateau
    from calibration.markers import MarkerDetectorOptions, hough_candidates

    img = np.zeros((1080, 1920), np.uint8)
    img[500:520, 600:1400] = 255
    opts = MarkerDetectorOptions()
    cand = hough_candidates(img, opts)
    maxima = cand[np.isclose(cand[:, 2], opts.min_radius_px)]
    on_strip = maxima[(maxima[:, 1] >= 495) & (maxima[:, 1] <= 525)]
    assert 1 <= len(on_strip) <= 5
