"""Map building, map localisation, tracking and the refiner, on a textured plane rendered exactly
(a homography per camera), so every pose and every 3D point is known."""

from __future__ import annotations

import hashlib
import json
import time

import cv2
import numpy as np
import pytest

from reloc.datasets import Dataset, Frame, Intrinsics
from reloc.datasets.lens import Camera
from reloc.geometry import Pose, position_error, rotation_error_deg, rotmat_to_quat
from reloc.stream.local_features import (
    OPENCV_CONTRAST_THRESHOLD,
    LocalFeatureExtractor,
    LocalFeatures,
    match,
    nearest_by_cosine,
    unit_rows,
)
from reloc.stream.map_store import Map, MapConfig, MapError, build_map, is_current_map
from reloc.stream.refine import (
    ConstantVelocity,
    RefineConfig,
    Refiner,
    Tracker,
    solve_pnp,
    with_estimated_focal,
)

W, H = 320, 240
K = Intrinsics(260.0, 260.0, 160.0, 120.0, W, H)
PLANE_Z = 5.0  # the textured plane z = 5 (world), cameras near the origin looking along +z
TEXTURE_PX_PER_UNIT = 120.0


def texture(seed: int = 0) -> np.ndarray:
    """Blobs at several scales plus shapes: plenty of SIFT keypoints, none repeated."""
    rng = np.random.default_rng(seed)
    img = np.zeros((1200, 1200), np.float32)
    for cells in (12, 40, 120):
        img += cv2.resize(rng.random((cells, cells)).astype(np.float32), (1200, 1200), interpolation=cv2.INTER_CUBIC)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    for _ in range(150):
        x, y = (int(v) for v in rng.integers(0, 1200, 2))
        cv2.circle(img, (x, y), int(rng.integers(4, 20)), int(rng.integers(0, 255)), -1)
    return img


def camera_pose(x: float, y: float = 0.0, yaw_deg: float = 0.0) -> Pose:
    a = np.radians(yaw_deg)
    R_cw = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return Pose(np.array([x, y, 0.0]), rotmat_to_quat(R_cw))


def render(tex: np.ndarray, pose: Pose, intrinsics: Intrinsics = K) -> np.ndarray:
    """The plane seen by ``pose``: texture -> image homography K [r1 r2 r3*z + t] A."""
    R, t = pose.world_to_camera()
    plane_to_image = intrinsics.matrix() @ np.column_stack([R[:, 0], R[:, 1], R[:, 2] * PLANE_Z + t])
    half = tex.shape[0] / 2
    s = TEXTURE_PX_PER_UNIT
    texture_to_plane = np.array([[1 / s, 0, -half / s], [0, 1 / s, -half / s], [0, 0, 1]])
    size = (intrinsics.width, intrinsics.height)
    grey = cv2.warpPerspective(tex, plane_to_image @ texture_to_plane, size, flags=cv2.INTER_LINEAR)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2RGB)


@pytest.fixture(scope="module")
def plane_map(tmp_path_factory) -> Map:
    """A map of 8 views along x, triangulated at their known poses."""
    return map_of_views(tmp_path_factory.mktemp("plane"), texture())


def map_of_views(folder, tex: np.ndarray, config: MapConfig | None = None,
                 cameras: tuple[Intrinsics, ...] = (K,)) -> Map:
    """8 views of ``tex`` along x (through ``cameras`` in turn), written to ``folder`` and triangulated at
    their known poses."""
    folder.mkdir(parents=True, exist_ok=True)
    frames = []
    for i, x in enumerate(np.linspace(-0.8, 0.8, 8)):
        pose, intrinsics = camera_pose(x, 0.1 * np.sin(i), 3 * np.cos(i)), cameras[i % len(cameras)]
        path = folder / f"view_{i:02d}.png"
        cv2.imwrite(str(path), cv2.cvtColor(render(tex, pose, intrinsics), cv2.COLOR_RGB2BGR))
        frames.append(Frame(path, pose, path.name, intrinsics))
    retrieval = np.eye(8, 16, dtype=np.float32)  # retrieval by image index (each image its own direction)
    return build_map(Dataset(folder, "synthetic", "train", frames), retrieval, config or MapConfig(),
                     model_sha256="0" * 64)


def test_features_match_a_shifted_view_to_itself():
    tex = texture(1)
    a, b = render(tex, camera_pose(0.0)), render(tex, camera_pose(0.05))
    extract = LocalFeatureExtractor(500)
    fa, fb = extract(a), extract(b)
    m = match(fa.descriptors, fb.descriptors)
    assert len(m) > 100
    shift = np.median(fb.xy[m[:, 1]] - fa.xy[m[:, 0]], axis=0)
    assert shift[0] == pytest.approx(-260 * 0.05 / PLANE_Z, abs=0.5)  # the plane moves left by f*dx/z px
    assert abs(shift[1]) < 0.5


def test_nearest_by_cosine_ranks_by_direction_not_length():
    db = np.array([[1.0, 0, 0], [0, 10.0, 0], [0.7, 0.7, 0]])
    assert nearest_by_cosine(np.array([0.0, 1.0, 0.1]), db, 2).tolist() == [1, 2]
    assert nearest_by_cosine(np.array([[2.0, 0.1, 0], [0, 0, 1.0]]), db, 1).shape == (2, 1)


def test_map_points_lie_on_the_plane(plane_map):
    assert len(plane_map.points3D) > 300
    z = plane_map.points3D[:, 2]
    assert np.median(np.abs(z - PLANE_Z)) < 0.01
    assert np.mean(np.abs(z - PLANE_Z) < 0.05) > 0.95


def test_map_save_load_round_trip_and_refusals(plane_map, tmp_path):
    model = tmp_path / "model.pt"
    model.write_bytes(b"a model")
    plane_map.info["model_sha256"] = hashlib.sha256(b"a model").hexdigest()
    folder = plane_map.save(tmp_path / "map")
    loaded = Map.load(folder, model)
    assert loaded.names == plane_map.names
    np.testing.assert_array_equal(loaded.points3D, plane_map.points3D)
    np.testing.assert_array_equal(loaded.offsets, plane_map.offsets)
    np.testing.assert_array_equal(loaded.keypoints, plane_map.keypoints)
    np.testing.assert_array_equal(loaded.image(2), plane_map.image(2))
    assert loaded.camera.intrinsics == plane_map.camera.intrinsics

    other = tmp_path / "other.pt"
    other.write_bytes(b"another model")
    with pytest.raises(MapError, match="built for another model"):
        Map.load(folder, other)
    with pytest.raises(MapError, match="no map in"):
        Map.load(tmp_path / "nowhere")
    meta = json.loads((folder / "map.json").read_text())
    (folder / "map.json").write_text(json.dumps({**meta, "version": 1}))  # an older reloc's map
    with pytest.raises(MapError, match="rebuild it with python -m reloc.map DATASET --model MODEL"):
        Map.load(folder)
    assert not is_current_map(folder)
    (folder / "map.json").write_text(json.dumps(meta))
    assert is_current_map(folder)
    (folder / "map.npz").write_bytes(b"not a zip")
    with pytest.raises(MapError, match="cannot be read"):
        Map.load(folder)


def test_the_map_keeps_each_observation_where_its_point_projects_in_its_image(plane_map):
    """The stored pixels and images are what tracking by projection starts from: each observation's pixel
    is within the triangulation's bound of its point's projection, and the stored image is the view."""
    for i in (0, 5):
        rows = plane_map.rows(i)
        R, t = Pose(plane_map.positions[i], plane_map.quaternions[i]).world_to_camera()
        xyz = plane_map.points3D[plane_map.point_index[rows]]
        projected = cv2.projectPoints(xyz, cv2.Rodrigues(R)[0], t, K.matrix(), None)[0].reshape(-1, 2)
        assert np.median(np.linalg.norm(projected - plane_map.keypoints[rows], axis=1)) < 1.0
        view = cv2.cvtColor(render(texture(), Pose(plane_map.positions[i], plane_map.quaternions[i])),
                            cv2.COLOR_RGB2GRAY)
        assert np.mean(np.abs(plane_map.image(i).astype(float) - view)) < 2.0  # JPEG's loss only


def test_frames_are_tracked_against_the_map_by_projection_without_drift(plane_map):
    """After one map localisation every frame is tracked against the nearest map images by projection
    (no SIFT, no chain of frame-to-frame tracks): 20 frames, steps of ~20 px and 1°, each within 0.01 u
    and 0.1° of the truth; frame-to-frame tracking of the same frames goes back to the map each time the
    track turns 10° or ages 10 frames."""
    tex = texture()
    poses = [camera_pose(-0.6 + 0.06 * k, 0.02 * np.sin(k), -8 + 0.8 * k) for k in range(20)]
    feature = np.eye(1, 16, 3, dtype=np.float32)[0]
    runs = {}
    for images in (RefineConfig().project_images, 0):
        refiner = Refiner(plane_map, extent=10.0, config=RefineConfig(project_images=images))
        outs = [refiner.step(render(tex, p), Pose(p.position + 0.5, p.quaternion), feature, k == 0, K)
                for k, p in enumerate(poses)]
        runs[images] = [o.source for o in outs]
        assert all(position_error(o.pose, p) < 0.01 and rotation_error_deg(o.pose, p) < 0.1
                   for o, p in zip(outs, poses))
    assert runs[RefineConfig().project_images] == ["map"] + ["projected"] * 19
    assert runs[0].count("map") >= 2 and "projected" not in runs[0]


def test_a_map_image_that_cannot_be_decoded_is_named_in_one_error(plane_map):
    """Tracking by projection decodes map images as it needs them: bytes that are no JPEG (a broken build)
    end in a MapError naming the image and the command that rebuilds the map, not a traceback."""
    from dataclasses import replace

    broken = replace(plane_map, images=[np.frombuffer(b"not a jpeg" * 20, np.uint8)] * len(plane_map.images))
    with pytest.raises(MapError, match=r"map image view_00\.png cannot be decoded.*python -m reloc\.map"):
        broken.image(0)


def test_map_with_inconsistent_arrays_is_refused(plane_map, tmp_path):
    folder = plane_map.save(tmp_path / "map")
    meta = json.loads((folder / "map.json").read_text())
    meta["names"] = meta["names"][:-1]
    (folder / "map.json").write_text(json.dumps(meta))
    with pytest.raises(MapError, match="inconsistent"):
        Map.load(folder)


def test_pnp_recovers_a_known_pose_from_noisy_correspondences_with_outliers():
    rng = np.random.default_rng(0)
    truth = camera_pose(0.3, -0.2, 10.0)
    xyz = np.c_[rng.uniform(-2, 2, (200, 2)), rng.uniform(4, 8, 200)]
    R, t = truth.world_to_camera()
    xy = cv2.projectPoints(xyz, cv2.Rodrigues(R)[0], t, K.matrix(), None)[0].reshape(-1, 2)
    xy += rng.normal(0, 0.5, xy.shape)
    xy[:40] = rng.uniform(0, W, (40, 2))  # 20 % outliers
    solution = solve_pnp(xy, xyz, Camera(K), RefineConfig())
    assert solution is not None
    assert position_error(solution.pose, truth) < 0.02
    assert rotation_error_deg(solution.pose, truth) < 0.2
    assert np.sum(solution.inliers < 40) <= 1  # a random outlier may land within the threshold by chance
    assert np.all(np.linalg.eigvalsh(solution.position_cov) > 0)


def test_a_zoomed_camera_is_localised_with_its_own_focal_length():
    """Points seen through a lens 1.4x longer than the map's: PnP with the map's focal length explains few
    of them; estimating the focal length too recovers the lens and the pose. With the right lens it is not
    taken (no gain)."""
    rng = np.random.default_rng(1)
    truth = camera_pose(0.3, -0.2, 10.0)
    xyz = np.c_[rng.uniform(-2, 2, (300, 2)), rng.uniform(4, 9, 300)]
    R, t = truth.world_to_camera()
    zoomed = Intrinsics(K.fx * 1.4, K.fy * 1.4, K.cx, K.cy, W, H)
    xy = cv2.projectPoints(xyz, cv2.Rodrigues(R)[0], t, zoomed.matrix(), None)[0].reshape(-1, 2)
    xy += rng.normal(0, 0.5, xy.shape)
    xy[:60] = rng.uniform(0, W, (60, 2))  # 20 % outliers
    config = RefineConfig()
    fixed = solve_pnp(xy, xyz, Camera(K), config)
    found = with_estimated_focal(xy, xyz, Camera(K), config, fixed)
    assert found is not None and found.camera.intrinsics.fx == pytest.approx(zoomed.fx, rel=0.02)
    assert found.camera.intrinsics.cx == K.cx  # only the focal length is estimated
    assert position_error(found.pose, truth) < 0.05 and rotation_error_deg(found.pose, truth) < 0.3
    assert fixed is None or len(found.inliers) >= config.lens_gain * len(fixed.inliers)
    right = solve_pnp(xy, xyz, Camera(zoomed), config)
    assert with_estimated_focal(xy, xyz, Camera(zoomed), config, right) is None


def test_tracking_keeps_the_pose_through_shifted_frames(plane_map):
    tex = texture()
    refiner = Refiner(plane_map, extent=10.0, config=RefineConfig(project_images=0))  # from the last frame
    poses = [camera_pose(-0.3 + 0.02 * k, 0.0, 0.5 * k) for k in range(6)]
    feature = np.eye(1, 16, 3, dtype=np.float32)[0]  # retrieves map image 3
    sources = []
    for k, truth in enumerate(poses):
        posenet = Pose(truth.position + 0.5, truth.quaternion)  # PoseNet half a unit off
        out = refiner.step(render(tex, truth), posenet, feature, new_segment=k == 0, intrinsics=K)
        sources.append(out.source)
        assert position_error(out.pose, truth) < 0.02, (k, out.source)
        assert rotation_error_deg(out.pose, truth) < 0.3
        assert out.inliers >= RefineConfig().min_inliers
    assert sources[0] == "map" and "tracked" in sources[1:]


def test_tracker_gives_up_on_a_blank_frame(plane_map):
    tex = texture()
    refiner = Refiner(plane_map, extent=10.0, config=RefineConfig(latency_frames=0))
    feature = np.eye(1, 16, 3, dtype=np.float32)[0]
    refiner.step(render(tex, camera_pose(0.0)), camera_pose(0.0), feature, True, K)
    assert refiner.tracker.active
    blank = np.full((H, W, 3), 128, np.uint8)
    posenet = camera_pose(0.4, 0.1, 7.0)
    out = refiner.step(blank, posenet, feature, False, K)
    assert out.source == "posenet" and out.pose is posenet  # no match: PoseNet's pose, untouched
    assert not refiner.tracker.active


def test_a_frame_of_another_size_is_localised_not_tracked(plane_map):
    """Photo folders mix sizes (a held-out capture had widths 741-750): Lucas-Kanade cannot follow points
    between images of two sizes, so the tracker lets go and the frame goes to the map."""
    refiner = Refiner(plane_map, extent=10.0, config=RefineConfig(project_images=0))  # from the last frame
    feature = np.eye(1, 16, 3, dtype=np.float32)[0]
    refiner.step(render(texture(), camera_pose(0.0)), camera_pose(0.0), feature, True, K)
    assert refiner.tracker.active
    wider = Intrinsics(K.fx, K.fy, K.cx + 8, K.cy, W + 16, H)
    truth = camera_pose(0.02)
    out = refiner.step(render(texture(), truth, wider), camera_pose(0.3), feature, False, wider)
    assert out.source == "map" and position_error(out.pose, truth) < 0.02


def test_delayed_map_localisation_gives_the_same_poses_every_run(plane_map):
    """With a worker thread the map's answer is taken up a fixed number of frames later: the poses do not
    depend on how fast the worker was."""
    tex = texture()
    poses = [camera_pose(-0.2 + 0.01 * k, 0.0, 0.3 * k) for k in range(8)]
    feature = np.eye(1, 16, 3, dtype=np.float32)[0]

    def run() -> list[tuple[str, np.ndarray]]:
        refiner = Refiner(plane_map, extent=10.0, config=RefineConfig(latency_frames=2))
        try:
            return [(o.source, o.pose.position) for o in
                    (refiner.step(render(tex, p), Pose(p.position + 0.5, p.quaternion), feature, k == 0, K)
                     for k, p in enumerate(poses))]
        finally:
            refiner.close()

    first, second = run(), run()
    assert [s for s, _ in first] == [s for s, _ in second]
    assert [s for s, _ in first][:2] == ["posenet", "posenet"] and first[2][0] == "map"
    for (_, a), (_, b), truth in zip(first, second, poses):
        np.testing.assert_array_equal(a, b)
    assert all(position_error(Pose(a, p.quaternion), p) < 0.02 for (s, a), p in zip(first, poses) if s != "posenet")


def test_tracker_alone_follows_points_with_their_3d_positions(plane_map):
    tex = texture()
    truth0, truth1 = camera_pose(0.0), camera_pose(0.03, 0.0, 0.5)
    refiner = Refiner(plane_map, extent=10.0, config=RefineConfig(latency_frames=0))
    image0 = cv2.cvtColor(render(tex, truth0), cv2.COLOR_RGB2GRAY)
    solution, xy, xyz = refiner.localizer.localize(image0, Camera(K), np.eye(1, 16, 4, dtype=np.float32)[0])
    tracker = Tracker(RefineConfig())
    tracker.start(image0, xy, xyz, solution)
    moved = tracker.track(cv2.cvtColor(render(tex, truth1), cv2.COLOR_RGB2GRAY), Camera(K))
    assert moved is not None and position_error(moved.pose, truth1) < 0.01


def test_a_step_longer_than_lucas_kanade_reaches_is_followed_from_the_predicted_pose(plane_map):
    """The camera moves ~63 px a frame (rooftop's test frames move ~47 px): Lucas-Kanade from where the
    points were loses them; started at their projections at the pose the constant-velocity model predicts
    from the two frames before, it follows them to within 0.01 u."""
    tex = texture()
    poses = [camera_pose(-0.3 + 0.3 * k, 0.0, -4 + 10 * k) for k in range(3)]
    grey_views = [cv2.cvtColor(render(tex, p), cv2.COLOR_RGB2GRAY) for p in poses]
    localizer = Refiner(plane_map, extent=10.0).localizer
    motion = ConstantVelocity()
    for k in (0, 1):
        solution, xy, xyz = localizer.localize(grey_views[k], Camera(K), np.eye(1, 16, 3 + k, dtype=np.float32)[0])
        motion.update(solution)
    followed = {}
    for predicted in (None, motion.predict()):
        tracker = Tracker(RefineConfig())
        tracker.start(grey_views[1], xy, xyz, solution)
        followed[predicted is not None] = tracker.track(grey_views[2], Camera(K), predicted)
    assert followed[False] is None  # too far for the window and its pyramid
    assert followed[True] is not None and position_error(followed[True].pose, poses[2]) < 0.01
    assert rotation_error_deg(followed[True].pose, poses[2]) < 0.1
    motion.update(None)  # a frame without a geometric pose breaks the chain: no prediction
    assert motion.predict() is None


def test_a_frame_seen_through_another_lens_is_refused_not_placed_far_away(plane_map):
    """Zoomed 1.5x but localised with the map's focal length, PnP explains the frame by a camera much closer
    to the plane than any map camera: refused, so PoseNet's pose is kept instead of a wrong one."""
    tex, truth = texture(), camera_pose(0.0)
    zoomed = render(tex, truth, Intrinsics(K.fx * 1.5, K.fy * 1.5, K.cx, K.cy, W, H))
    refiner = Refiner(plane_map, extent=10.0, config=RefineConfig(latency_frames=0))
    feature = np.eye(1, 16, 3, dtype=np.float32)[0]
    out = refiner.step(zoomed, truth, feature, True, K)
    assert out.source == "posenet"
    assert refiner.step(render(tex, truth), truth, feature, True, K).source == "map"  # the right lens works


def test_a_live_refiner_never_waits_for_the_map_and_hands_its_answer_back_late(plane_map, monkeypatch):
    """Live, map localisation (slowed here to 0.2 s) runs in the worker: the frames meanwhile keep
    PoseNet's pose; the first frame that finds the answer done takes the worker's track over (pose of
    the current frame) and hands the answer back for its own frame's time."""
    tex = texture()
    poses = [camera_pose(-0.2 + 0.002 * k, 0.0, 0.05 * k) for k in range(300)]  # until the answer comes
    feature = np.eye(1, 16, 3, dtype=np.float32)[0]
    refiner = Refiner(plane_map, extent=10.0, config=RefineConfig(live=True))
    localize = refiner.map_localize

    def slow_localize(*args, **kwargs):
        time.sleep(0.2)
        return localize(*args, **kwargs)

    monkeypatch.setattr(refiner, "map_localize", slow_localize)
    outs = []
    try:
        for k, p in enumerate(poses):
            outs.append(refiner.step(render(tex, p), Pose(p.position + 0.5, p.quaternion), feature, k == 0, K,
                                     time_s=k / 30))
            if k == 0:
                assert refiner.job is not None and not refiner.job.result.done()  # returned without waiting
            if "map" in (o.source for o in outs[:-3]):
                break
            time.sleep(1 / 30)
    finally:
        refiner.close()
    sources = [o.source for o in outs]
    first = sources.index("map")
    assert first > 0 and set(sources[:first]) == {"posenet"}
    late = outs[first].late
    assert late is not None and late.time_s == 0.0  # the answer for frame 0, to fuse at frame 0's time
    assert position_error(late.pose.pose, poses[0]) < 0.02 and late.pose.noise.trusted
    for out, truth in zip(outs[first:], poses[first:]):
        assert out.source in ("map", "projected", "tracked") and position_error(out.pose, truth) < 0.02
    assert outs[first].fix_time_s == 0.0  # the first pose rests on frame 0's answer


def test_a_frame_far_from_any_prediction_is_localised_by_seeded_projection_without_sift(plane_map, monkeypatch):
    """A frame 0.3 u and 12 degrees from the pose it is searched near (beyond what projection from that
    pose reaches) is found by the map points seeded through an ORB homography, as precisely as the map
    gives (0.01 u, 0.1 degrees), without a SIFT detection; with seeding off, SIFT does it."""
    truth = camera_pose(0.25, 0.05, 6.0)
    near = camera_pose(-0.05, 0.0, -6.0)
    image = cv2.cvtColor(render(texture(), truth), cv2.COLOR_RGB2GRAY)
    feature = np.eye(1, 16, 3, dtype=np.float32)[0]
    refiner = Refiner(plane_map, extent=10.0, config=RefineConfig())
    xy, xyz = refiner.projector.follow(image, Camera(K), *near_pose(near))
    assert solve_pnp(xy, xyz, Camera(K), refiner.projection_pnp, near_pose(near)) is None  # out of its reach
    calls = []
    monkeypatch.setattr(refiner.localizer, "localize", lambda *a, **k: calls.append(a) or (None, None, None))
    solution, xy, xyz = refiner.map_localize(image, Camera(K), feature, near, None)
    assert not calls and solution is not None
    assert position_error(solution.pose, truth) < 0.01 and rotation_error_deg(solution.pose, truth) < 0.1
    assert len(xy) == len(xyz) == len(solution.inliers) >= RefineConfig().min_inliers

    sift_only = Refiner(plane_map, extent=10.0, config=RefineConfig(seed_images=0))
    solution, _, _ = sift_only.map_localize(image, Camera(K), feature, near, None)
    assert solution is not None and position_error(solution.pose, truth) < 0.01


def test_a_frame_larger_than_the_map_images_is_matched_at_their_size(plane_map):
    """A 640x480 frame of a map of 320x240 images is tracked and localised at 320x240 (the map holds no
    finer detail: a phone's 1080p frame need not be matched at 640 px), with its lens scaled to that
    size, and its pose is as precise as a frame of the map's own size."""
    big = Intrinsics(520.0, 520.0, 320.0, 240.0, 2 * W, 2 * H)
    truth = camera_pose(0.1, 0.02, 2.0)
    rgb = render(texture(), truth, big)
    refiner = Refiner(plane_map, extent=10.0, config=RefineConfig())
    image, camera = refiner.localizer.working_view(rgb, Camera(big))
    assert image.shape == (H, W) and camera.intrinsics.fx == pytest.approx(K.fx)
    out = refiner.step(rgb, Pose(truth.position + 0.3, truth.quaternion), np.eye(1, 16, 3, dtype=np.float32)[0],
                       True, big)
    assert out.source == "map" and position_error(out.pose, truth) < 0.01 and rotation_error_deg(out.pose, truth) < 0.1
    assert np.all(out.keypoints < [2 * W, 2 * H]) and out.keypoints.max() > W  # reported in the frame's pixels


def near_pose(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    R, t = pose.world_to_camera()
    return cv2.Rodrigues(R)[0], t.reshape(3, 1)


def test_a_failed_map_localisation_names_its_cause(plane_map):
    """Blank frame: too few keypoints; another place: too few matches (or no PnP pose); the refiner counts
    the causes for the summary."""
    refiner = Refiner(plane_map, extent=10.0, config=RefineConfig())
    localizer, feature = refiner.localizer, np.eye(1, 16, 3, dtype=np.float32)[0]
    blank = np.full((H, W), 128, np.uint8)
    assert localizer.localize(blank, Camera(K), feature)[0] is None
    assert localizer.last_failure == "few keypoints"
    elsewhere = cv2.cvtColor(render(texture(seed=5), camera_pose(0.0)), cv2.COLOR_RGB2GRAY)
    assert localizer.localize(elsewhere, Camera(K), feature)[0] is None
    assert localizer.last_failure in ("few matches", "pnp")
    here = cv2.cvtColor(render(texture(), camera_pose(0.0)), cv2.COLOR_RGB2GRAY)
    assert localizer.localize(here, Camera(K), feature)[0] is not None and localizer.last_failure is None

    out = refiner.step(np.full((H, W, 3), 128, np.uint8), camera_pose(0.0), feature, True, K)
    assert out.source == "posenet" and refiner.failures == {"few keypoints": 1}
    assert out.map_failure == "few keypoints"  # the frame says why, for the recording
    assert refiner.step(render(texture(), camera_pose(0.0)), camera_pose(0.0), feature, True, K).map_failure is None


def test_a_low_contrast_scene_is_mapped_and_localised(tmp_path):
    """The texture squeezed into 30 grey levels (a flat, dim surface): with OpenCV's default SIFT contrast
    threshold the map and the query find too few keypoints and nothing is localised; with the map's
    default threshold (stored in the map, so queries detect as the map did) the view is localised."""
    flat = (113 + texture() / 255.0 * 30).astype(np.uint8)
    here = camera_pose(0.1)
    query = cv2.cvtColor(render(flat, here), cv2.COLOR_RGB2GRAY)
    feature = np.eye(1, 16, 4, dtype=np.float32)[0]

    opencv_default = MapConfig(contrast_threshold=OPENCV_CONTRAST_THRESHOLD)
    before = Refiner(map_of_views(tmp_path / "before", flat, opencv_default), 10.0).localizer
    assert before.localize(query, Camera(K), feature)[0] is None and before.last_failure == "few keypoints"

    flat_map = map_of_views(tmp_path / "after", flat)
    assert flat_map.info["config"]["contrast_threshold"] < OPENCV_CONTRAST_THRESHOLD
    after = Refiner(flat_map, 10.0).localizer
    solution = after.localize(query, Camera(K), feature)[0]
    assert solution is not None and position_error(solution.pose, here) < 0.02


def test_photos_through_cameras_of_their_own_are_mapped_and_localised_with_them(tmp_path):
    """A photo folder whose images have their own sizes and focal lengths (COLMAP: one camera per image):
    each is triangulated with its own camera, and a query with its own intrinsics is localised with them
    (one shared camera put the points off the plane and the poses 0.2-2 units off on a real capture)."""
    other = Intrinsics(300.0, 300.0, 168.0, 120.0, W + 16, H)
    photos = map_of_views(tmp_path, texture(), cameras=(K, other))
    z = photos.points3D[:, 2]
    assert len(z) > 300 and np.median(np.abs(z - PLANE_Z)) < 0.01
    refiner = Refiner(photos, extent=10.0, config=RefineConfig(latency_frames=0))
    truth = camera_pose(0.1)
    out = refiner.step(render(texture(), truth, other), camera_pose(0.3), np.eye(1, 16, 4, dtype=np.float32)[0],
                       True, other)
    assert out.source == "map" and position_error(out.pose, truth) < 0.02


def test_a_frame_of_look_alike_features_is_localised_by_search_around_projections(plane_map):
    """A repeated texture (a tiled floor): most of the frame's descriptors are as close to another map
    point as to their own, so the ratio test keeps too few matches for a pose ("few matches"). The few it
    keeps give a tentative pose; around their projections the look-alikes are elsewhere, so each point
    finds its own keypoint and the frame is localised."""
    truth = camera_pose(0.05, 0.0, 1.0)
    rows = plane_map.rows(3)
    points, first = np.unique(plane_map.point_index[rows], return_index=True)
    rows = rows[first]
    R, t = truth.world_to_camera()
    xy = cv2.projectPoints(plane_map.points3D[points], cv2.Rodrigues(R)[0], t, K.matrix(), None)[0].reshape(-1, 2)
    inside = (xy[:, 0] > 0) & (xy[:, 0] < W) & (xy[:, 1] > 0) & (xy[:, 1] < H)
    xy, rows = xy[inside].astype(np.float32), rows[inside]
    own = plane_map.descriptors[rows].astype(np.float32)
    look_alike = unit_rows(own + np.roll(own, 1, axis=0))  # halfway to another point's descriptor
    clear = 20  # enough for a tentative pose, too few for a trusted one
    frame = LocalFeatures(xy, np.r_[own[:clear], look_alike[clear:]])
    assert len(frame) > 100
    feature = np.eye(1, 16, 3, dtype=np.float32)[0]
    image = np.zeros((H, W), np.uint8)  # not looked at: the frame's features are given

    strict = Refiner(plane_map, 10.0, RefineConfig(tentative_inliers=30)).localizer
    strict.extract = lambda _: frame
    assert strict.localize(image, Camera(K), feature)[0] is None and strict.last_failure == "few matches"
    localizer = Refiner(plane_map, 10.0).localizer
    localizer.extract = lambda _: frame
    solution = localizer.localize(image, Camera(K), feature)[0]
    assert solution is not None and len(solution.inliers) > 3 * clear
    assert position_error(solution.pose, truth) < 0.01 and rotation_error_deg(solution.pose, truth) < 0.1


def test_a_track_that_turns_away_from_its_map_fix_goes_back_to_the_map(plane_map):
    """The camera turns 4° a frame: tracked while within 10° of its map fix, then localised against the map
    again (points followed across a large change of viewpoint drift); with the rule off it stays tracked."""
    tex = texture()
    feature = np.eye(1, 16, 3, dtype=np.float32)[0]
    poses = [camera_pose(0.01 * k, 0.0, 4.0 * k) for k in range(4)]
    sources = {}
    for turn in (float("inf"), RefineConfig().track_turn_deg):
        refiner = Refiner(plane_map, extent=10.0, config=RefineConfig(track_turn_deg=turn, project_images=0))
        outs = [refiner.step(render(tex, p), p, feature, k == 0, K) for k, p in enumerate(poses)]
        sources[turn] = [o.source for o in outs]
        assert all(position_error(o.pose, p) < 0.02 for o, p in zip(outs, poses))
    assert sources == {float("inf"): ["map", "tracked", "tracked", "tracked"],
                       RefineConfig().track_turn_deg: ["map", "tracked", "tracked", "map"]}


def test_a_live_answer_is_carried_by_projection_across_steps_lucas_kanade_cannot_follow(plane_map, monkeypatch):
    """Live, the camera turns 12 degrees a frame (~55 px, beyond Lucas-Kanade's reach from where the points
    were) while the map localisation of frame 0 is under way: the worker carries its answer through the
    frames that came meanwhile by projection from the constant-velocity prediction, and the frame that
    takes it over is placed as precisely as the map gives."""
    import threading

    tex = texture()
    poses = [camera_pose(-0.2 + 0.04 * k, 0.0, -18.0 + 12.0 * k) for k in range(5)]
    feature = np.eye(1, 16, 3, dtype=np.float32)[0]
    refiner = Refiner(plane_map, extent=10.0, config=RefineConfig(live=True))
    localize, go = refiner.map_localize, threading.Event()

    def held_localize(*args, **kwargs):
        go.wait(30)  # the answer comes once frames 1-3 have arrived
        return localize(*args, **kwargs)

    monkeypatch.setattr(refiner, "map_localize", held_localize)
    outs = []
    try:
        for k, p in enumerate(poses):
            if k == 4:
                go.set()
                refiner.job.result.result(timeout=60)  # done before frame 4 arrives
            outs.append(refiner.step(render(tex, p), Pose(p.position + 0.5, p.quaternion), feature, k == 0, K,
                                     time_s=k / 30))
    finally:
        refiner.close()
    assert [o.source for o in outs] == ["posenet"] * 4 + ["map"]
    assert outs[4].late is not None and outs[4].late.time_s == 0.0
    assert position_error(outs[4].pose, poses[4]) < 0.02 and rotation_error_deg(outs[4].pose, poses[4]) < 0.2


def test_a_new_segment_abandons_the_last_segments_map_job_so_its_own_is_not_queued_behind(plane_map, monkeypatch):
    """Live, a gap in the stream (a new segment) while the worker localises the last segment's frame: that
    job stops at its next step (no SIFT after its ORB seeding failed, no carry), so the worker turns to the
    new segment's frame, and only that frame is matched by SIFT."""
    import threading

    tex = texture()
    feature = np.eye(1, 16, 3, dtype=np.float32)[0]
    refiner = Refiner(plane_map, extent=10.0, config=RefineConfig(live=True))
    seeding, go = threading.Event(), threading.Event()

    def held_seeding_that_fails(*args, **kwargs):
        seeding.set()
        go.wait(30)
        return None, np.zeros((0, 2)), np.zeros((0, 3))

    sift = []
    localize = refiner.localizer.localize
    monkeypatch.setattr(refiner, "seeded", held_seeding_that_fails)
    monkeypatch.setattr(refiner.localizer, "localize", lambda image, *a, **k: sift.append(image) or localize(image, *a, **k))
    poses = [camera_pose(-0.2, 0.0, 0.0), camera_pose(0.1, 0.0, 5.0)]
    try:
        refiner.step(render(tex, poses[0]), poses[0], feature, True, K, time_s=0.0)
        old = refiner.job
        assert seeding.wait(30)  # the worker is on the old segment's frame
        refiner.step(render(tex, poses[1]), poses[1], feature, True, K, time_s=10.0)  # after a gap
        assert old.stale.is_set() and refiner.job is not old
        go.set()
        assert old.result.result(timeout=30) is None
        answer = refiner.job.result.result(timeout=60)
    finally:
        refiner.close()
    assert len(sift) == 1 and answer is not None
    image, _ = refiner.localizer.working_view(render(tex, poses[1]), Camera(K))
    assert np.array_equal(sift[0], image)  # the new segment's frame only
    assert position_error(answer.fix.pose, poses[1]) < 0.02

