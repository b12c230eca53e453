"""Intrinsics from chessboard and ChArUco images rendered through a known distorted camera."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.intrinsics import BoardSpec, calibrate_intrinsics, find_board
from calibration.synthetic import board_texture
from rigcore import geometry as g
from rigcore.optics import CameraModel
from rigcore.synth import render_plane_image

TRUE = CameraModel(fx=610.0, fy=606.0, cx=403.2, cy=296.7, width=800, height=600,
                   k1=-0.21, k2=0.06, p1=4e-4, p2=-3e-4)
PX_PER_M = 3000.0


def _views(board: BoardSpec, n: int, rng: int) -> list[np.ndarray]:
    """Board images 0.45-0.6 m away, tilted up to 35 deg, placed over the whole image.

    The board's centre is put at the image centre, then at its corners and edges in
    turn, so that the distortion is seen where it is largest.
    """
    r = np.random.default_rng(rng)
    tex, origin = board_texture(board, PX_PER_M)
    if board.kind == "chessboard":
        centre = np.array([(board.columns - 1) * board.square_m / 2, (board.rows - 1) * board.square_m / 2, 0])
    else:
        centre = np.array([board.columns * board.square_m / 2, board.rows * board.square_m / 2, 0])
    W, H = TRUE.size
    spots = [(0.5, 0.5), (0.28, 0.3), (0.72, 0.3), (0.28, 0.7), (0.72, 0.7), (0.5, 0.28),
             (0.5, 0.72), (0.27, 0.5), (0.73, 0.5)]
    images = []
    for k in range(n):
        tilt = np.radians(r.uniform(-35, 35, 2)) if k else np.zeros(2)
        eye = centre + g.transform_points(g.rot_y(tilt[0]) @ g.rot_x(tilt[1]), [0, 0, -r.uniform(0.45, 0.6)])
        T_look = g.rot_z(np.radians(r.uniform(-20, 20))) @ g.look_at(eye, centre, up_w=(0, -1, 0))
        fu, fv = spots[k % len(spots)]
        ray = TRUE.bearing([[fu * W, fv * H]])[0]
        R, _ = Rotation.align_vectors([ray], [[0.0, 0.0, 1.0]])
        T_cam_board = g.make_transform(R.as_matrix(), np.zeros(3)) @ T_look
        images.append(render_plane_image(TRUE, T_cam_board, tex, origin, PX_PER_M, rng=r))
    return images


@pytest.fixture(scope="module")
def chessboard_images():
    return _views(BoardSpec("chessboard", 9, 6, 0.025), 9, rng=1)


def _check_recovered(cam: CameraModel):
    """Tolerances of Zhang's method on 8-9 views with corners good to ~0.05 px.

    fx, fy and the principal point are correlated with the poses and k3 (OpenCV's
    own standard deviations here: about 0.5 px each, and per-view corner biases of a
    few hundredths of a pixel make the true error a few times that).
    """
    assert cam.size == TRUE.size
    assert cam.fx == pytest.approx(TRUE.fx, rel=6e-3)
    assert cam.fy == pytest.approx(TRUE.fy, rel=6e-3)
    assert abs(cam.cx - TRUE.cx) < 2.5 and abs(cam.cy - TRUE.cy) < 2.5
    # the whole model, distortion included, over the field the boards covered (up to 12 % of
    # the width from the borders; beyond it a fit extrapolates): the true ray of a pixel
    # projects back within 2.5 px (ignoring the distortion would be off by ~15 px there)
    fu, fv = np.meshgrid(np.linspace(0.12, 0.88, 9), np.linspace(0.12, 0.88, 7))
    uv = np.column_stack([fu.ravel() * TRUE.width, fv.ravel() * TRUE.height])
    err = np.linalg.norm(cam.project(TRUE.bearing(uv)) - uv, axis=1)
    assert err.max() < 2.5, err.max()
    undistorted = np.linalg.norm(TRUE.without_distortion().project(TRUE.bearing(uv)) - uv, axis=1)
    assert undistorted.max() > 5 * err.max()


def test_chessboard_recovers_the_camera(chessboard_images):
    res = calibrate_intrinsics(chessboard_images, BoardSpec("chessboard", 9, 6, 0.025))
    assert res.success, res.problems
    assert res.used == list(range(len(chessboard_images)))
    assert res.rms_px < 0.3 and max(res.per_image_rms_px) < 0.5
    _check_recovered(res.camera)


def test_charuco_recovers_the_camera():
    board = BoardSpec("charuco", 7, 5, 0.03, 0.022, "DICT_5X5_100")
    images = _views(board, 8, rng=2)
    res = calibrate_intrinsics(images, board)
    assert res.success, res.problems
    assert res.rms_px < 0.5
    _check_recovered(res.camera)


def test_board_not_found_and_bad_input(chessboard_images):
    board = BoardSpec("chessboard", 9, 6, 0.025)
    blank = np.full((600, 800), 90, np.uint8)
    assert find_board(blank, board) is None
    # a wrong board size finds nothing: too few images, said plainly
    res = calibrate_intrinsics(chessboard_images[:3], BoardSpec("chessboard", 8, 5, 0.025))
    assert not res.success and res.camera is None
    assert "found in 0 of 3 images" in res.problems[0]
    # images without the board are left out with a note
    res = calibrate_intrinsics(chessboard_images[:6] + [blank], board)
    assert res.success and res.used == list(range(6))
    assert any("not found in images [6]" in p for p in res.problems)
    assert not calibrate_intrinsics([], board).success
    mixed = calibrate_intrinsics([blank, np.zeros((480, 640), np.uint8)], board)
    assert not mixed.success and "different sizes" in mixed.problems[0]
    with pytest.raises(ValueError):
        BoardSpec("circles")
    with pytest.raises(ValueError):
        BoardSpec("charuco", 5, 5, 0.02, 0.03)
    assert board.object_points()[1, 0] == pytest.approx(0.025)


def test_an_unknown_aruco_dictionary_is_refused_with_the_valid_names():
    from calibration.intrinsics import aruco_dictionaries

    names = aruco_dictionaries()
    assert "DICT_5X5_100" in names and all(n.startswith("DICT_") for n in names)
    with pytest.raises(ValueError, match="unknown ArUco dictionary 'NOPE'.*DICT_5X5_100"):
        BoardSpec("charuco", 7, 5, 0.03, 0.022, "NOPE")
    # a chessboard has no markers: its dictionary is not looked at
    BoardSpec("chessboard", 9, 6, 0.025, dictionary="NOPE")
