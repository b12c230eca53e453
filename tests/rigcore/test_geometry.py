"""Properties of rigcore.geometry: transforms, quaternions, interpolation and the paper's metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from rigcore import geometry as g

SETTINGS = settings(max_examples=60, deadline=None)

seeds = st.integers(0, 2**32 - 1)


def random_T(seed: int, scale: float = 2.0) -> np.ndarray:
    r = np.random.default_rng(seed)
    return g.make_transform(Rotation.random(random_state=r).as_matrix(), r.uniform(-scale, scale, 3))


def axis_angle(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float)
    return Rotation.from_rotvec(a / np.linalg.norm(a) * angle).as_matrix()


# --------------------------------------------------------------------------- transforms


@SETTINGS
@given(a=seeds, b=seeds, c=seeds)
def test_compose_and_invert_round_trip(a, b, c):
    A, B, C = random_T(a), random_T(b), random_T(c)
    np.testing.assert_allclose(g.compose(A, g.invert(A)), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(g.compose(g.invert(A), A), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(g.invert(g.invert(A)), A, atol=1e-12)
    np.testing.assert_allclose(g.compose(A, B, C), A @ B @ C, atol=1e-12)
    np.testing.assert_allclose(g.invert(g.compose(A, B)), g.compose(g.invert(B), g.invert(A)), atol=1e-12)
    np.testing.assert_allclose(g.invert(A), np.linalg.inv(A), atol=1e-12)
    p = np.random.default_rng(a).normal(size=(5, 3))
    np.testing.assert_allclose(g.transform_points(g.compose(A, B), p),
                               g.transform_points(A, g.transform_points(B, p)), atol=1e-12)


def test_invert_and_compose_work_on_stacks_and_check_input():
    Ts = np.stack([random_T(k) for k in range(4)])
    np.testing.assert_allclose(g.compose(Ts, g.invert(Ts)), np.tile(np.eye(4), (4, 1, 1)), atol=1e-12)
    np.testing.assert_array_equal(g.compose(), np.eye(4))
    with pytest.raises(ValueError, match="4, 4"):
        g.invert(np.eye(3))
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        g.compose(np.eye(4), bad)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        g.transform_points(np.eye(4), np.zeros((2, 2)))


def test_transform_points_single_point_and_convention():
    # p_a = T_a_b @ p_b: a frame b shifted by +1 m along x of a, turned 90 deg about z
    T_a_b = g.make_transform(axis_angle([0, 0, 1], math.pi / 2), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(g.transform_points(T_a_b, [1.0, 0.0, 0.0]), [1.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(g.rot_x(math.pi / 2)[:3, :3] @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(g.rot_y(math.pi / 2)[:3, :3] @ [0, 0, 1], [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(g.rot_z(math.pi / 2)[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_array_equal(g.translation([1, 2, 3])[:3, 3], [1, 2, 3])


# --------------------------------------------------------------------------- quaternions



def test_axis_rotations_are_scipys_bit_for_bit():
    # the simulated world's stage angle goes through rot_z for every mocap datagram and
    # exposure: the recorded data keep their bits only if it equals scipy's conversion
    # exactly (signed zeros included), not just to rounding
    rng = np.random.default_rng(11)
    angles = [*rng.uniform(-50, 50, 3000), *rng.normal(0, 1e-3, 500),
              0.0, -0.0, math.pi, -math.pi, 2 * math.pi, 1e-300, -1e-300, math.inf, math.nan]
    for axis, rot in enumerate((g.rot_x, g.rot_y, g.rot_z)):
        for a in angles:
            with np.errstate(invalid="ignore"):
                T = np.eye(4)
                T[:3, :3] = Rotation.from_euler("xyz"[axis], a).as_matrix()
                assert rot(a).tobytes() == T.tobytes(), ("xyz"[axis], a)


@SETTINGS
@given(seed=seeds)
def test_quaternion_round_trip(seed):
    T = random_T(seed)
    t, q = g.to_quat_xyzw(T)
    assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
    np.testing.assert_allclose(g.from_quat_xyzw(q, t), T, atol=1e-12)
    np.testing.assert_allclose(g.from_quat_xyzw(-q, t), T, atol=1e-12)  # q and -q: same rotation
    np.testing.assert_allclose(g.from_quat_xyzw(3.0 * q, t), T, atol=1e-12)  # normalised on input
    rv, t2 = g.to_rotvec(T)
    np.testing.assert_allclose(g.from_rotvec(rv, t2), T, atol=1e-12)


def test_quaternion_order_is_xyzw():
    a = 0.7
    q = [0.0, 0.0, math.sin(a / 2), math.cos(a / 2)]
    np.testing.assert_allclose(g.from_quat_xyzw(q), g.rot_z(a), atol=1e-15)
    t, q2 = g.to_quat_xyzw(g.rot_z(a))
    np.testing.assert_allclose(q2, q, atol=1e-15)
    stack = g.from_quat_xyzw(np.array([q, [0, 0, 0, 1.0]]), np.zeros((2, 3)))
    np.testing.assert_allclose(stack[1], np.eye(4))
    with pytest.raises(ValueError, match="zero norm"):
        g.from_quat_xyzw([0, 0, 0, 0])
    with pytest.raises(ValueError, match="finite"):
        g.from_quat_xyzw([0, 0, np.nan, 1])


def test_look_at_builds_an_optical_frame():
    eye, target = np.array([1.63, 0.2, 0.1]), np.array([0.0, 0.0, 0.0])
    T_cam_world = g.look_at(eye, target, up_w=(0, 0, 1))
    np.testing.assert_allclose(g.transform_points(T_cam_world, eye), 0, atol=1e-12)
    p = g.transform_points(T_cam_world, target)
    np.testing.assert_allclose(p[:2], 0, atol=1e-12)
    assert p[2] == pytest.approx(np.linalg.norm(target - eye))
    above = g.transform_points(T_cam_world, target + [0, 0, 0.1])
    assert above[1] < 0  # world up appears upwards in the image (negative v)
    R = T_cam_world[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    straight_down = g.look_at([0, 0, 2], [0, 0, 0])  # along the up direction: still a rotation
    assert np.linalg.det(straight_down[:3, :3]) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        g.look_at(eye, eye)


# --------------------------------------------------------------------------- interpolation


def two_poses(angle: float = 1.2):
    T0 = g.make_transform(np.eye(3), [0.0, 0.0, 1.0])
    T1 = g.make_transform(axis_angle([0, 0, 1], angle), [1.0, 2.0, 3.0])
    return np.array([10.0, 11.0]), np.stack([T0, T1])


@SETTINGS
@given(s=st.floats(0.0, 1.0), angle=st.floats(0.01, 3.1))
def test_interpolation_endpoints_and_fractions(s, angle):
    t, T = two_poses(angle)
    out, ok = g.interpolate_poses(t, T, [10.0, 11.0, 10.0 + s])
    assert ok.all()
    np.testing.assert_allclose(out[0], T[0], atol=1e-12)
    np.testing.assert_allclose(out[1], T[1], atol=1e-12)
    np.testing.assert_allclose(out[2][:3, 3], (1 - s) * T[0][:3, 3] + s * T[1][:3, 3], atol=1e-12)
    # SLERP: the rotation turns by the fraction s of the angle, about the same axis
    np.testing.assert_allclose(out[2][:3, :3], axis_angle([0, 0, 1], s * angle), atol=1e-9)


def test_interpolation_midpoint_of_a_general_pair():
    T0, T1 = random_T(1), random_T(2)
    out, ok = g.interpolate_poses([0.0, 2.0], np.stack([T0, T1]), 1.0)
    assert ok.all()
    e0 = g.rotation_error_rad(out[0], T0)
    e1 = g.rotation_error_rad(out[0], T1)
    assert e0 == pytest.approx(e1, abs=1e-9)
    assert e0 + e1 == pytest.approx(g.rotation_error_rad(T0, T1), abs=1e-9)
    np.testing.assert_allclose(out[0][:3, 3], (T0[:3, 3] + T1[:3, 3]) / 2, atol=1e-12)


def test_extrapolation_bound():
    t, T = two_poses()
    q = [10.0 - 0.02, 10.0 - 0.06, 11.0 + 0.049, 11.0 + 0.051]
    out, ok = g.interpolate_poses(t, T, q, max_extrapolation_s=0.05)
    assert list(ok) == [True, False, True, False]
    np.testing.assert_allclose(out[0], T[0])  # the end pose is held
    np.testing.assert_allclose(out[2], T[1])
    np.testing.assert_array_equal(out[1], np.eye(4))
    _, ok0 = g.interpolate_poses(t, T, [9.999, 11.001])
    assert not ok0.any()  # no extrapolation by default


def test_gap_bound():
    times = np.array([0.0, 0.01, 0.02, 0.5, 0.51])
    T = np.stack([random_T(k, 0.1) for k in range(5)])
    q = [0.015, 0.2, 0.5, 0.505, 0.02]
    out, ok = g.interpolate_poses(times, T, q, max_gap_s=0.05)
    assert list(ok) == [True, False, True, True, True]  # exact hits are valid across the gap
    np.testing.assert_allclose(out[2], T[3], atol=1e-12)
    np.testing.assert_array_equal(out[1], np.eye(4))


def test_interpolation_misuse_and_degenerate_inputs():
    t, T = two_poses()
    with pytest.raises(ValueError, match="strictly increasing"):
        g.interpolate_poses([1.0, 1.0], T, 1.0)
    with pytest.raises(ValueError, match="times for"):
        g.interpolate_poses([1.0], T, 1.0)
    with pytest.raises(ValueError):
        g.interpolate_poses(t, T, 1.0, max_extrapolation_s=-1)
    out, ok = g.interpolate_poses([], np.zeros((0, 4, 4)), [1.0])
    assert not ok.any()
    out, ok = g.interpolate_poses([5.0], T[:1], [5.0, 5.01], max_extrapolation_s=0.005)
    assert list(ok) == [True, False]
    _, ok = g.interpolate_poses(t, T, [np.nan])
    assert not ok.any()


def test_interpolate_scalar_with_the_same_bounds():
    v, ok = g.interpolate_scalar([0.0, 1.0, 2.0], [0.0, 10.0, 0.0], [0.5, 1.5, 2.05, 3.0],
                                 max_extrapolation_s=0.1)
    np.testing.assert_allclose(v[:3], [5.0, 5.0, 0.0])
    assert list(ok) == [True, True, True, False] and np.isnan(v[3])
    v, ok = g.interpolate_scalar([], [], [1.0])
    assert not ok.any() and np.isnan(v).all()


# --------------------------------------------------------------------------- metrics


@SETTINGS
@given(a=seeds, b=seeds)
def test_rotation_error_equals_the_arccos_formula(a, b):
    R, Rs = random_T(a)[:3, :3], random_T(b)[:3, :3]
    cosine = np.clip((np.trace(R.T @ Rs) - 1) / 2, -1, 1)
    expected = math.acos(cosine)
    if 1e-3 < expected < math.pi - 1e-3:  # where arccos itself is well conditioned
        assert g.rotation_error_rad(R, Rs) == pytest.approx(expected, abs=1e-10)
    assert g.rotation_error_rad(R, Rs) == pytest.approx(g.rotation_error_rad(Rs, R), abs=1e-12)
    assert g.rotation_error_rad(R, R) == pytest.approx(0.0, abs=1e-12)
    # the angle of the relative rotation (scipy's magnitude) is the same quantity
    assert g.rotation_error_rad(R, Rs) == pytest.approx(
        Rotation.from_matrix(R.T @ Rs).magnitude(), abs=1e-7)


@pytest.mark.parametrize("angle", [1e-12, 1e-9, 1e-6, 1e-3, 0.5, 2.0, math.pi - 1e-3,
                                   math.pi - 1e-6, math.pi])
def test_rotation_error_is_accurate_near_0_and_pi(angle):
    axis = [0.3, -0.5, 0.8]
    R0 = random_T(9)[:3, :3]
    R1 = R0 @ axis_angle(axis, angle)
    e = g.rotation_error_rad(R1, R0)
    # near 0 the arccos form would lose half the digits: the error keeps a relative accuracy
    assert e == pytest.approx(angle, rel=1e-6, abs=1e-15)
    assert 0.0 <= e <= math.pi


def test_rotation_error_is_safe_for_slightly_non_orthonormal_input_and_stacks():
    R = axis_angle([1, 0, 0], math.pi) * (1 + 1e-9)
    e = g.rotation_error_rad(R, np.eye(3))
    assert np.isfinite(e) and e == pytest.approx(math.pi, abs=1e-4)
    assert g.rotation_error_rad(np.eye(3) * (1 + 1e-12), np.eye(3)) < 1e-9
    Rs = np.stack([g.rot_z(a) for a in (0.1, 0.2)])
    np.testing.assert_allclose(g.rotation_error_rad(Rs, np.eye(4)), [0.1, 0.2], atol=1e-12)
    assert g.position_error([1.0, 2.0, 2.0], [0.0, 0.0, 0.0]) == pytest.approx(3.0)
    np.testing.assert_allclose(g.position_error(np.zeros((2, 3)), [[3, 4, 0], [0, 0, 1]]), [5, 1])


def test_speed_score_hand_computed_cases():
    T_true = g.make_transform(np.eye(3), [0.0, 0.0, 10.0])
    # position only: |t - t*| / |t*| = 1 / 10
    assert g.speed_score(g.make_transform(np.eye(3), [0.0, 0.0, 11.0]), T_true) == pytest.approx(0.1)
    # orientation only: 90 deg about z -> 2 acos(cos 45 deg) = pi / 2
    T_rot = g.make_transform(axis_angle([0, 0, 1], math.pi / 2), [0.0, 0.0, 10.0])
    assert g.speed_score(T_rot, T_true) == pytest.approx(math.pi / 2)
    # both: 3-4-5 offset on a 10 m range plus 60 deg about x -> 0.5 + pi / 3
    T_both = g.make_transform(axis_angle([1, 0, 0], math.pi / 3), [3.0, 4.0, 10.0])
    assert g.speed_score(T_both, T_true) == pytest.approx(0.5 + math.pi / 3)
    assert g.speed_score(T_true, T_true) == pytest.approx(0.0, abs=1e-7)
    with pytest.raises(ValueError, match="zero"):
        g.speed_score(T_true, np.eye(4))


def test_mean_rotation_of_symmetric_pair_is_the_middle():
    Rs = [g.rot_z(0.3) @ g.rot_x(0.2), g.rot_z(0.3) @ g.rot_x(-0.2)]
    np.testing.assert_allclose(g.mean_rotation(Rs), g.rot_z(0.3)[:3, :3], atol=1e-12)


def test_sphere_rim_rays_are_tangent_to_the_sphere():
    C, R = np.array([0.3, -0.2, 1.5]), 0.05
    rays = g.sphere_rim(C, R, 16)
    assert rays.shape == (16, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    # each ray passes the centre at exactly the radius (tangent), at the same angle to the axis
    dist = np.linalg.norm(np.cross(rays, C), axis=1)
    np.testing.assert_allclose(dist, R, atol=1e-12)
    assert g.sphere_rim(C, 2.0) is None
    axes = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    cones = g.cone_rays(axes, np.array([0.1, 0.2]), 8)
    np.testing.assert_allclose(np.arccos(np.einsum("knj,kj->kn", cones, axes)),
                               [[0.1] * 8, [0.2] * 8], atol=1e-9)


def test_robust_mean_pose_of_a_static_body():
    """White jitter averages as 1/sqrt(n); a glitch is dropped; serial correlation is counted."""
    T0 = g.from_rotvec([0.3, 0.2, -1.0], [1.0, 2.0, 3.0])
    sr, sp, n = math.radians(0.03), 1e-4, 200
    r = np.random.default_rng(4)
    S = np.stack([g.compose(g.translation(r.normal(0, sp, 3)), T0, g.from_rotvec(r.normal(0, sr, 3)))
                  for _ in range(n)])
    S[17] = T0 @ g.from_rotvec([0.0, 0.0, 0.1])  # a tracking glitch, 6 deg off
    m = g.robust_mean_pose(S)
    assert (m.n_samples, m.n_used) == (n, n - 1)
    # n samples: the spread is known to ~1/sqrt(2n) = 5 %, the mean to sigma/sqrt(n)
    assert np.allclose(m.rotation_std_rad, sr, rtol=0.25) and np.allclose(m.position_std_m, sp, rtol=0.25)
    assert m.rotation_sem_rad == pytest.approx(sr / math.sqrt(n), rel=0.25)
    assert g.rotation_error_rad(m.T, T0) < 4 * math.sqrt(3) * sr / math.sqrt(n)
    assert np.linalg.norm(m.T[:3, 3] - T0[:3, 3]) < 4 * math.sqrt(3) * sp / math.sqrt(n)
    # AR(1) jitter with rho = 0.8: about n (1 - rho) / (1 + rho) = n / 9 independent samples
    e = np.zeros((2000, 3))
    for k in range(1, len(e)):
        e[k] = 0.8 * e[k - 1] + r.normal(0, sr, 3)
    m2 = g.robust_mean_pose(np.stack([T0 @ g.from_rotvec(v) for v in e]))
    assert m2.n_effective == pytest.approx(2000 / 9, rel=0.3)
    one = g.robust_mean_pose(S[:1])
    assert np.allclose(one.T, S[0]) and one.rotation_sem_rad == 0.0
    with pytest.raises(ValueError):
        g.robust_mean_pose(np.zeros((0, 4, 4)))
