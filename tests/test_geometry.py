"""Every pose convention: known values and round trips."""

import numpy as np
import pytest

from reloc.geometry import (
    Pose,
    average_quaternions,
    pose_from_cambridge,
    pose_from_nerfstudio,
    pose_from_sevenscenes,
    pose_from_world_to_camera,
    pose_to_cambridge,
    pose_to_colmap,
    pose_to_nerfstudio,
    pose_to_tum,
    position_error,
    quat_multiply,
    quat_to_rotmat,
    quat_to_rotvec,
    quat_wxyz_to_xyzw,
    rotation_error_deg,
    rotmat_to_quat,
    rotvec_to_quat,
    umeyama_sim3,
)

RNG = np.random.default_rng(0)
# 90 degrees about +z, (w, x, y, z)
Q_Z90 = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])


def random_pose(rng=RNG) -> Pose:
    return Pose(rng.normal(size=3) * 5, rng.normal(size=4))


def test_quaternion_known_values():
    R = quat_to_rotmat(Q_Z90)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # x axis -> y axis
    np.testing.assert_allclose(rotmat_to_quat(R), Q_Z90, atol=1e-12)
    np.testing.assert_allclose(quat_multiply(Q_Z90, Q_Z90), [0, 0, 0, 1], atol=1e-12)  # 180 about z
    np.testing.assert_allclose(quat_wxyz_to_xyzw(Q_Z90), [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])


@pytest.mark.parametrize("seed", range(5))
def test_rotmat_and_rotvec_round_trips(seed):
    q = Pose(np.zeros(3), np.random.default_rng(seed).normal(size=4)).quaternion
    q = q if q[0] >= 0 else -q
    np.testing.assert_allclose(rotmat_to_quat(quat_to_rotmat(q)), q, atol=1e-10)
    np.testing.assert_allclose(rotvec_to_quat(quat_to_rotvec(q)), q, atol=1e-10)


def test_sevenscenes_is_camera_to_world_opencv():
    T = np.eye(4)
    T[:3, :3] = quat_to_rotmat(Q_Z90)
    T[:3, 3] = [1, 2, 3]
    pose = pose_from_sevenscenes(T)
    np.testing.assert_allclose(pose.position, [1, 2, 3])
    np.testing.assert_allclose(pose.quaternion, Q_Z90, atol=1e-12)
    np.testing.assert_allclose(pose.camera_to_world(), T, atol=1e-12)


def test_nerfstudio_flips_y_and_z_axes():
    # An OpenGL camera at the origin looking down world -z with y up is an OpenCV camera whose
    # forward (+z) axis is world -z and down (+y) axis is world -y.
    pose = pose_from_nerfstudio(np.eye(4))
    np.testing.assert_allclose(pose.rotation @ [0, 0, 1], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(pose.rotation @ [0, 1, 0], [0, -1, 0], atol=1e-12)
    T = pose_to_nerfstudio(random_pose())
    np.testing.assert_allclose(pose_to_nerfstudio(pose_from_nerfstudio(T)), T, atol=1e-10)


def test_colmap_world_to_camera_known_value_and_round_trip():
    # Camera at C = (0, 0, -5) looking along +z with identity rotation: t = -R C = (0, 0, 5).
    pose = pose_from_world_to_camera(np.eye(3), [0, 0, 5])
    np.testing.assert_allclose(pose.position, [0, 0, -5])
    p = random_pose()
    q, t = pose_to_colmap(p)
    back = pose_from_world_to_camera(quat_to_rotmat(q), t)
    assert position_error(back, p) < 1e-10 and rotation_error_deg(back, p) < 1e-6
    R_wc, t2 = p.world_to_camera()
    # A world point maps to the same camera point through both conventions.
    X = np.array([0.3, -1.0, 2.0])
    np.testing.assert_allclose(quat_to_rotmat(q) @ X + t, R_wc @ X + t2, atol=1e-10)


def test_cambridge_centre_and_world_to_camera_quaternion():
    # VisualSFM writes the centre C and the world-to-camera rotation; t = -R_wc C.
    C = np.array([10.0, -2.0, 3.0])
    pose = pose_from_cambridge(C, Q_Z90)
    np.testing.assert_allclose(pose.position, C)
    R_wc, t = pose.world_to_camera()
    np.testing.assert_allclose(R_wc, quat_to_rotmat(Q_Z90), atol=1e-12)
    np.testing.assert_allclose(t, -quat_to_rotmat(Q_Z90) @ C, atol=1e-12)
    c, q = pose_to_cambridge(pose)
    np.testing.assert_allclose(c, C)
    np.testing.assert_allclose(q, Q_Z90, atol=1e-12)


def test_tum_row_order():
    row = pose_to_tum(Pose([1, 2, 3], Q_Z90))
    np.testing.assert_allclose(row, [1, 2, 3, 0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])


def test_errors_are_sign_invariant_and_in_degrees():
    a = Pose([0, 0, 0], Q_Z90)
    assert rotation_error_deg(a, Pose([0, 0, 0], -Q_Z90)) == pytest.approx(0, abs=1e-5)
    assert rotation_error_deg(a, Pose([0, 0, 0], [1, 0, 0, 0])) == pytest.approx(90)
    assert position_error(a, Pose([3, 4, 0], Q_Z90)) == pytest.approx(5)


def test_average_quaternions_ignores_sign():
    q1 = rotvec_to_quat([0, 0, 0.2])
    q2 = rotvec_to_quat([0, 0, -0.2])
    mean = average_quaternions(np.stack([q1, -q2]))  # naive summation would give nonsense
    assert rotation_error_deg(Pose([0, 0, 0], mean), Pose([0, 0, 0], [1, 0, 0, 0])) < 1e-6


def test_umeyama_recovers_similarity():
    src = RNG.normal(size=(20, 3))
    R = quat_to_rotmat(RNG.normal(size=4))
    dst = 2.5 * src @ R.T + [1, -2, 3]
    sim = umeyama_sim3(src, dst)
    assert sim.scale == pytest.approx(2.5)
    np.testing.assert_allclose(sim.apply_points(src), dst, atol=1e-9)
