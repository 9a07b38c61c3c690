"""Novel training views: the renderer on a plane with a known answer, and triangulated depth on real frames."""

import cv2
import numpy as np

from reloc.datasets import open_dataset
from reloc.geometry import Pose, quat_to_rotmat, rotvec_to_quat
from reloc.novel_views import (
    FILL,
    NovelViewConfig,
    NovelViews,
    dense_inverse_depth,
    intrinsics_matrix,
    render_view,
    shifted_pose,
    sparse_depths,
)
from reloc.preprocess import load_rgb

K = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])


def test_moving_sideways_in_front_of_a_plane_shifts_the_image_by_the_parallax():
    img = np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    depth = 10.0
    out = render_view(img, K, np.full((96, 128), 1 / depth), np.eye(3), [0.5, 0.0, 0.0])
    shift = int(100.0 * 0.5 / depth)  # 5 px: the camera moved right, so the plane moves left
    np.testing.assert_array_equal(out[:, :-shift - 1], img[:, shift:-1])
    assert (out[:, -shift + 1:] == FILL).all()  # never seen by the original camera


def test_dense_inverse_depth_is_exact_for_a_plane_and_filled_outside_the_points():
    uv = np.array([[10.0, 10], [100, 12], [20, 80], [110, 85], [60, 40]])
    inv = 0.1 + 0.001 * uv[:, 0]  # a plane tilted along x: inverse depth is affine in the pixel
    dense = dense_inverse_depth(uv, 1 / inv, (96, 128))
    assert abs(dense[40, 60] - (0.1 + 0.06)) < 1e-9
    assert np.isfinite(dense).all() and dense[0, 0] > 0


def test_shifted_pose_moves_along_the_camera_axes():
    pose = Pose([1.0, 2.0, 3.0], rotvec_to_quat([0, np.pi / 2, 0]))  # looking along world +x
    moved = shifted_pose(pose, [0, 0, 2.0])
    np.testing.assert_allclose(moved.position, [3.0, 2.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(moved.quaternion, pose.quaternion)


def test_rendered_view_from_a_neighbours_position_looks_more_like_the_neighbour(rooftop):
    frames = open_dataset(rooftop, "train").frames[40:46]
    k = open_dataset(rooftop, "train").intrinsics
    rgb = [load_rgb(f.image_path) for f in frames]
    gray = [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in rgb]
    poses = [f.pose for f in frames]
    depths = sparse_depths(gray, poses, k, NovelViewConfig(partners=2), quiet=True)
    assert all(len(d.depth) > 50 and (d.depth > 0).all() for d in depths)
    a, b = 0, 3  # render frame a as seen from frame b's pose
    R_a, R_b = quat_to_rotmat(poses[a].quaternion), quat_to_rotmat(poses[b].quaternion)
    inv = dense_inverse_depth(depths[a].uv, depths[a].depth, rgb[a].shape[:2])
    view = render_view(rgb[a], intrinsics_matrix(k.scaled_to(480, 270)),
                       inv, R_a.T @ R_b, R_a.T @ (poses[b].position - poses[a].position))
    seen = (view != FILL).any(2)
    err_rendered = np.abs(view.astype(float) - rgb[b])[seen].mean()
    err_unmoved = np.abs(rgb[a].astype(float) - rgb[b])[seen].mean()
    assert err_rendered < 0.8 * err_unmoved, (err_rendered, err_unmoved)


def test_novel_views_come_with_poses_near_their_frame(rooftop):
    data = open_dataset(rooftop, "train")
    frames = data.frames[40:44]
    rgb = [cv2.resize(load_rgb(f.image_path), (64, 64)) for f in frames]
    gray = [cv2.cvtColor(load_rgb(f.image_path), cv2.COLOR_RGB2GRAY) for f in frames]
    views = NovelViews.render(rgb, gray, [f.pose for f in frames], data.intrinsics, np.random.default_rng(0),
                              NovelViewConfig(views_per_frame=2, partners=2), quiet=True)
    assert views.count == 8 and views.images[0][0].shape == (64, 64, 3)
    spacing = np.median(np.linalg.norm(np.diff([f.pose.position for f in frames], axis=0), axis=1))
    for f, poses in zip(frames, views.poses, strict=True):
        for p in poses:
            assert 0 < np.linalg.norm(p.position - f.pose.position) <= 5 * spacing * np.sqrt(2.0625) + 1e-9
