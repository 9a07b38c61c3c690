"""The hard synthetic labelling inputs (reloc/synth_orbit.py): the generator only, not the labeller."""

import av
import cv2
import numpy as np

from reloc.geometry import Pose, quat_multiply, quat_to_rotmat, rotvec_to_quat
from reloc.synthetic import orbit as synth_orbit
from reloc.synthetic import scene as synth

K = synth.intrinsics(160, 120)


def turned(pose: Pose, degrees: float) -> Pose:
    """The pose turned about the world z axis (the object's axis)."""
    q = rotvec_to_quat(np.array([0.0, 0.0, np.radians(degrees)]))
    return Pose(quat_to_rotmat(q) @ pose.position, quat_multiply(q, pose.quaternion))


def sift_matches(a: np.ndarray, b: np.ndarray) -> int:
    sift = cv2.SIFT_create()
    (_, da), (_, db) = (sift.detectAndCompute(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY), None) for x in (a, b))
    pairs = cv2.BFMatcher().knnMatch(da, db, k=2)
    return sum(1 for m, n in pairs if m.distance < 0.8 * n.distance)


def test_orbit_cameras_circle_the_object_and_look_at_it():
    poses = synth_orbit.orbit_poses(36, seed=3)
    for pose in poses:
        to_target = synth_orbit.TARGET - pose.position
        forward = pose.rotation[:, 2]
        off_axis = np.linalg.norm(to_target - forward * (to_target @ forward))
        assert off_axis < 0.2  # the hand-held aim stays on the object
        assert abs(np.hypot(*pose.position[:2]) - synth_orbit.ORBIT_RADIUS) < 0.1
        assert abs(pose.position[2] - synth_orbit.ORBIT_HEIGHT) < 0.1
        assert abs(pose.rotation[2, 0]) < 1e-9  # no roll: the camera's x axis stays horizontal
    angles = np.unwrap([np.arctan2(p.position[1], p.position[0]) for p in poses])
    assert np.allclose(np.diff(angles), np.radians(10))  # one turn, counter-clockwise, evenly in time
    assert synth_orbit.orbit_poses(36, seed=3)[5].position.tolist() == poses[5].position.tolist()


def test_orbit_without_wobble_is_an_exact_circle_looking_at_the_target():
    poses = synth_orbit.orbit_poses(8, radius=2.0, height=1.0, turns=0.5, wobble=0.0)
    for pose in poses:
        assert np.isclose(np.hypot(*pose.position[:2]), 2.0) and np.isclose(pose.position[2], 1.0)
        to_target = synth_orbit.TARGET - pose.position
        assert np.allclose(pose.rotation[:, 2], to_target / np.linalg.norm(to_target))
    angles = np.degrees(np.unwrap([np.arctan2(p.position[1], p.position[0]) for p in poses]))
    assert np.allclose(angles, np.arange(8) * 22.5)  # half a turn


def test_views_a_quarter_turn_apart_differ_only_in_the_far_walls_while_neighbours_overlap():
    pose = synth_orbit.orbit_poses(36, seed=1)[4]
    symmetric = synth_orbit.symmetric_part()
    near = synth.render(symmetric, pose, K)
    assert np.array_equal(near, synth.render(symmetric, turned(pose, 90), K))  # boxes and floor: four-fold
    scene = symmetric + synth_orbit.far_walls()  # = build_orbit_scene(), built once
    view, quarter = synth.render(scene, pose, K), synth.render(scene, turned(pose, 90), K)
    differs = (view != quarter).any(2)
    sky = (near == 0).all(2)  # where only the walls are seen
    assert differs.any() and not (differs & ~sky).any()
    assert 0.1 < differs.mean() < 0.4  # the cue is there, but most of the image is the same
    neighbour = synth.render(scene, turned(pose, 10), K)
    assert sift_matches(view, neighbour) >= 40  # SfM can work locally (68 matches; 21 at 45 degrees)
    eighth = synth.render(scene, turned(pose, 45), K)
    assert np.abs(view.astype(int) - eighth).mean() > 10  # ...and the views do change around the orbit


def test_four_fold_textures_survive_quarter_turns():
    quadrant = np.random.default_rng(0).integers(0, 256, (5, 5, 3), dtype=np.uint8)
    texture = synth_orbit.four_fold(quadrant)
    assert texture.shape == (10, 10, 3)
    assert np.array_equal(np.rot90(texture), texture)
    assert np.array_equal(texture[:5, :5], quadrant)


def test_ring_of_stills_is_written_in_ring_order_with_irregular_gaps(tmp_path):
    truth = synth_orbit.write_ring_of_stills(tmp_path, n=12, size=(48, 36))
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == list(truth) == [f"photo_{i:03d}.jpg" for i in range(12)]
    assert cv2.imread(str(tmp_path / names[0])).shape == (36, 48, 3)
    angles = np.unwrap([np.arctan2(p.position[1], p.position[0]) for p in truth.values()])
    gaps = np.degrees(np.diff(angles))
    assert (gaps > 0).all() and angles[-1] - angles[0] < 2 * np.pi  # once around, in name order
    assert gaps.max() > 1.5 * gaps.min()  # a person walking, not a turntable
    assert np.ptp([np.hypot(*p.position[:2]) for p in truth.values()]) > 0.1


def test_orbit_video_has_one_truth_pose_per_frame(tmp_path):
    video = tmp_path / "orbit.mp4"
    poses = synth_orbit.write_orbit_video(video, 6, size=(64, 48))
    with av.open(str(video)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == len(poses) == 6
    assert frames[0].shape == (48, 64, 3)
    assert poses[0].position.tolist() == synth_orbit.orbit_poses(6)[0].position.tolist()
