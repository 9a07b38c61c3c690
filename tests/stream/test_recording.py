
import numpy as np
import pytest
import rerun as rr

from reloc.datasets import Intrinsics
from reloc.geometry import Pose, rotvec_to_quat
from reloc.stream import recording
from reloc.stream.recording import Recorder, Scene
from tests.recordings import read_back, verify


def scene() -> Scene:
    positions = np.array([[x, 0.0, 1.0] for x in np.linspace(0, 4, 9)])
    # cameras looking along +x with "up" = +z: OpenCV -y axis points to world +z
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    from reloc.geometry import rotmat_to_quat

    quats = np.array([rotmat_to_quat(R)] * len(positions))
    return Scene(positions, quats, Intrinsics(100.0, 100.0, 32.0, 24.0, 64, 48), extent=4.0, units="m")


def log_frames(rec: Recorder, n: int, start: int = 0, truth: bool = True) -> None:
    for i in range(start, start + n):
        true = Pose([0.1 * i, 0.0, 1.0], rotvec_to_quat([0.0, 0.0, 0.05 * i]))
        raw = Pose(true.position + 0.05, true.quaternion)
        errors = {"position/raw": 0.087, "rotation/raw": 1.0, "position/filtered": 0.05, "rotation/filtered": 0.5}
        rec.log_frame(i, i / 30, np.full((48, 64, 3), 3 * i, np.uint8), raw, true, true if truth else None,
                      errors if truth else {}, None)
        rec.log_latency(i, i / 30, {"model": 10.0, "total": 12.0})


def test_recording_has_the_documented_entities_and_one_row_per_frame(tmp_path):
    path = tmp_path / "out" / "r.rrd"
    rec = Recorder(path, scene(), has_truth=True)
    log_frames(rec, 5)
    rec.warn("skipped frame 5: cannot decode", 5, 5 / 30)
    log_frames(rec, 3, start=6)
    assert not path.exists()  # written as r.rrd.partial until closed
    assert rec.close() == path and path.is_file() and not (tmp_path / "out" / "r.rrd.partial").exists()
    verify(path)

    frames = read_back(path)
    expected_frames = [0, 1, 2, 3, 4, 6, 7, 8]
    assert sorted(frames["/world/camera/image"]) == expected_frames
    for entity in ("/errors/position/raw", "/errors/position/filtered", "/errors/rotation/raw",
                   "/errors/rotation/filtered", "/latency/model", "/latency/total", "/world/ground_truth_camera"):
        assert set(expected_frames) <= set(frames[entity]), entity
    for kind in ("raw", "filtered", "ground_truth"):  # one segment per frame after the first
        assert len([f for f in frames[f"/world/trajectory/{kind}"] if f >= 0]) == len(expected_frames) - 1
    assert frames["/world/train_cameras"] == [-1]  # static
    assert 5 in frames["/log"]


def test_refinement_is_logged_with_its_source_inliers_and_keypoints(tmp_path):
    from reloc.stream.refine import Refined

    path = tmp_path / "r.rrd"
    rec = Recorder(path, scene(), has_truth=False, refine=True)
    sources = ["map", "tracked", "posenet", "map", "projected"]
    for i, source in enumerate(sources):
        pose = Pose([0.1 * i, 0.0, 1.0], [1.0, 0, 0, 0])
        rec.log_frame(i, i / 30, np.zeros((48, 64, 3), np.uint8), pose, None, None, {}, None)
        keypoints = None if source == "posenet" else np.array([[10.0, 20.0], [30.0, 40.0]])
        failure = "pnp" if source == "posenet" else None  # the frame's map localisation failed
        rec.log_refinement(i, i / 30, Refined(pose, source, 0 if keypoints is None else 50, keypoints=keypoints,
                                              map_failure=failure), (48, 64, 3))
        rec.log_latency(i, i / 30, {"total": 12.0}, None if source == "posenet" else 100.0 * i)
    rec.close()
    verify(path)
    frames = read_back(path)
    assert sorted(f for f in frames["/refine/map_fix_age"] if f >= 0) == [0, 1, 3, 4]  # poses resting on the map
    assert len([f for f in frames["/world/trajectory/refined"] if f >= 0]) == len(sources) - 1
    assert sorted(f for f in frames["/refine/inliers/map"] if f >= 0) == [0, 3]
    assert [f for f in frames["/refine/inliers/tracked"] if f >= 0] == [1]
    assert [f for f in frames["/refine/inliers/projected"] if f >= 0] == [4]
    assert sorted(f for f in frames["/world/camera/image/keypoints"] if f >= 0) == [0, 1, 2, 3, 4]
    assert [f for f in frames["/log/map_failure"] if f >= 0] == [2]  # under log: in the warnings view


def test_frames_larger_than_the_limit_are_downscaled_and_jpeg_encoded(tmp_path):
    big = np.random.default_rng(0).integers(0, 255, (720, 1280, 3), dtype=np.uint8)
    small = recording.fit_long_side(big, 640)
    assert small.shape == (360, 640, 3)
    data = recording.jpeg(small, 75)
    assert data[:2] == b"\xff\xd8"  # JPEG start-of-image
    assert recording.fit_long_side(small, 640) is small
    assert recording.fit_long_side(big.transpose(1, 0, 2), 320).shape == (320, 180, 3)  # portrait: the height
    assert recording.fit_long_side(big, 0) is big


def test_pinhole_from_intrinsics_or_a_stated_default_field_of_view():
    k = recording.image_intrinsics(Intrinsics(400.0, 400.0, 320.0, 240.0, 640, 480), 320, 240)
    assert (k.fx, k.cx, k.width) == (200.0, 160.0, 320)
    d = recording.image_intrinsics(None, 200, 100)
    assert 2 * np.degrees(np.arctan(100 / d.fx)) == pytest.approx(recording.DEFAULT_HFOV_DEG)
    # the logged camera: K of the image it is shown with, its size, OpenCV axes and the frustum's depth
    p = recording.pinhole(Intrinsics(400.0, 410.0, 320.0, 250.0, 640, 480), 320, 240, 0.1)
    K = np.array(p.image_from_camera.as_arrow_array().to_pylist()[0]).reshape(3, 3).T  # stored column-major
    np.testing.assert_allclose(K, [[200.0, 0, 160], [0, 205, 125], [0, 0, 1]])
    assert p.resolution.as_arrow_array().to_pylist() == [[320.0, 240.0]]
    rdf = rr.Pinhole(focal_length=1.0, width=1, height=1, camera_xyz=rr.ViewCoordinates.RDF).camera_xyz
    assert p.camera_xyz.as_arrow_array().to_pylist() == rdf.as_arrow_array().to_pylist()
    assert p.image_plane_distance.as_arrow_array().to_pylist() == [pytest.approx(0.1)]
    K = np.array(recording.pinhole(None, 200, 100, 0.1).image_from_camera.as_arrow_array().to_pylist()[0])
    np.testing.assert_allclose(K.reshape(3, 3).T, [[d.fx, 0, 100], [0, d.fx, 50], [0, 0, 1]], rtol=1e-6)


def test_world_up_axis_follows_the_training_cameras():
    assert recording.up_axis(scene().train_quaternions) == rr.ViewCoordinates.RIGHT_HAND_Z_UP
    assert recording.up_axis(None) == rr.ViewCoordinates.RIGHT_HAND_Y_DOWN


def test_without_ground_truth_no_error_entities(tmp_path):
    rec = Recorder(tmp_path / "r.rrd", scene(), has_truth=False)
    log_frames(rec, 3, truth=False)
    rec.close()
    verify(tmp_path / "r.rrd")
    frames = read_back(tmp_path / "r.rrd")
    assert not any(e.startswith("/errors") for e in frames)
    assert not [f for f in frames.get("/world/trajectory/ground_truth", []) if f >= 0]
