"""Readers on the shared real data, on fixtures written here, and on bad input."""

import json
import shutil

import numpy as np
import pytest

from reloc.datasets import DatasetError, detect_format, open_dataset, parse_dataset_spec
from reloc.geometry import (
    Pose,
    pose_errors,
    pose_from_nerfstudio,
    pose_to_cambridge,
)


def test_validation_is_whole_blocks_of_training_frames_never_trained_on(rooftop):
    listed = [f.name for f in open_dataset(rooftop, "trainval").frames]
    train, val = ([f.name for f in open_dataset(rooftop, s).frames] for s in ("train", "val"))
    assert (len(train), len(val)) == (192, 40) and sorted(train + val) == sorted(listed)
    # every 5th block of 10 training frames: four blocks of consecutive frames, as the test blocks are
    blocks = [val[i:i + 10] for i in range(0, 40, 10)]
    assert blocks[0] == listed[40:50] and all(b == listed[listed.index(b[0]):listed.index(b[0]) + 10] for b in blocks)
    assert open_dataset(rooftop, "val").split == "val"


def test_too_few_training_frames_hold_out_no_validation(tmp_path):
    from reloc.datasets import MissingSplitError
    from reloc.synthetic import scene as synth

    scene = synth.write_demo_dataset(tmp_path / "scene", step=8, size=(64, 48))
    n = len(open_dataset(scene, "trainval"))
    assert n < 50 and len(open_dataset(scene, "train")) == n
    with pytest.raises(MissingSplitError, match="too few to hold out a validation split"):
        open_dataset(scene, "val")


def test_rooftop_nerfstudio_split_and_intrinsics(rooftop):
    train, test = open_dataset(rooftop, "trainval"), open_dataset(rooftop, "test")
    assert (train.format, len(train), len(test)) == ("nerfstudio", 232, 70)
    assert {f.name for f in train.frames}.isdisjoint(f.name for f in test.frames)
    assert test.frames[0].name == "images/frame_00031.png"  # sorted in video order
    intr = train.intrinsics
    assert (intr.width, intr.height) == (480, 270)
    assert intr.fx == pytest.approx(1676.08 * 0.25, rel=1e-4)  # given for 1920x1080, images are 1/4
    meta = json.loads((rooftop / "transforms.json").read_text())
    entry = next(e for e in meta["frames"] if e["file_path"] == test.frames[0].name)
    expected = pose_from_nerfstudio(np.array(entry["transform_matrix"]))
    pos, rot = pose_errors([test.frames[0].pose], [expected])
    assert pos[0] < 1e-9 and rot[0] < 1e-6


def test_rooftop_cameras_look_forward_along_the_walk(rooftop):
    # Sanity check of the OpenGL->OpenCV flip on real data: a handheld walk mostly moves forward,
    # so the camera's +z (OpenCV forward) axis points along the direction of travel.
    frames = open_dataset(rooftop, "all").frames
    dots = []
    for a, b in zip(frames[:-1], frames[1:]):
        step = b.pose.position - a.pose.position
        if np.linalg.norm(step) > 1e-6:
            dots.append(np.dot(a.pose.rotation[:, 2], step / np.linalg.norm(step)))
    assert np.median(dots) > 0.3


def test_sevenscenes_reader(sevenscenes):
    train = open_dataset(sevenscenes, "train")
    test = open_dataset(sevenscenes, "test")
    assert train.format == "7scenes" and len(train) == 6 and len(test) == 6
    f = train.frames[0]
    assert f.name.startswith("seq-02/") and f.image_path.suffix == ".jpg"
    T = np.loadtxt(f.image_path.with_name(f.name.split("/")[1] + ".pose.txt"))
    np.testing.assert_allclose(f.pose.position, T[:3, 3])
    np.testing.assert_allclose(f.pose.rotation, T[:3, :3], atol=1e-4)  # files are orthonormal to ~5e-5
    assert train.units == "m"


def _poses(n, seed=1):
    rng = np.random.default_rng(seed)
    return [Pose(rng.normal(size=3), rng.normal(size=4)) for _ in range(n)]


@pytest.fixture
def cambridge_scene(tmp_path, make_image):
    poses = _poses(4)
    lines = ["Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z W P Q R]", ""]
    for i, pose in enumerate(poses):
        name = f"seq1/frame{i:05d}.png"
        make_image(tmp_path / name, i)
        c, q = pose_to_cambridge(pose)
        lines.append(f"{name} {' '.join(f'{v:.10f}' for v in (*c, *q))}")
    (tmp_path / "dataset_train.txt").write_text("\n".join(lines[:5] + lines[6:]) + "\n")
    (tmp_path / "dataset_test.txt").write_text("\n".join(lines[:3] + lines[5:6]) + "\n")
    return tmp_path, poses


def test_cambridge_reader(cambridge_scene):
    root, poses = cambridge_scene
    train = open_dataset(root, "train")
    assert train.format == "cambridge" and len(train) == 3 and train.units == "m"
    pos, rot = pose_errors([f.pose for f in train.frames], [poses[0], poses[1], poses[3]])
    assert pos.max() < 1e-8 and rot.max() < 1e-5
    # The file holds the world-to-camera quaternion: check one world point against t = -R C.
    R_wc, t = train.frames[0].pose.world_to_camera()
    X = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(R_wc @ X + t, R_wc @ (X - poses[0].position), atol=1e-8)


def test_cambridge_malformed_line_names_file_and_line(cambridge_scene):
    root, _ = cambridge_scene
    path = root / "dataset_train.txt"
    lines = path.read_text().splitlines()
    lines[4] = "seq1/frame00001.png 1.0 2.0 three"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"dataset_train.txt:5"):
        open_dataset(root, "train")


def test_cambridge_missing_image(cambridge_scene):
    root, _ = cambridge_scene
    (root / "seq1" / "frame00000.png").unlink()
    with pytest.raises(DatasetError, match="image not found.*frame00000.png"):
        open_dataset(root, "train")


# The COLMAP dataset folders of these tests: images im0.png... at the poses, one 64x48 camera, train im0/im2,
# test im1.
SPLITS = {"train": ["im0.png", "im2.png"], "test": ["im1.png"]}


def test_colmap_reader_with_pycolmap_fixture(tmp_path, make_colmap_model):
    poses = _poses(3, seed=4)
    make_colmap_model(tmp_path, poses, params=(50.0, 51.0, 32.0, 24.0), **SPLITS)
    assert detect_format(tmp_path) == "colmap"
    train = open_dataset(tmp_path, "train")
    assert [f.name for f in train.frames] == ["im0.png", "im2.png"]
    pos, rot = pose_errors([f.pose for f in train.frames], [poses[0], poses[2]])
    assert pos.max() < 1e-6 and rot.max() < 1e-4
    assert train.intrinsics.fx == pytest.approx(50.0) and train.intrinsics.fy == pytest.approx(51.0)
    assert len(open_dataset(tmp_path, "all")) == 3

    (tmp_path / "sparse" / "images.txt").write_text("# broken\n1 nonsense\n")
    with pytest.raises(DatasetError, match="cannot read COLMAP model"):
        open_dataset(tmp_path, "train")


def test_the_map_sees_a_colmap_datasets_lens(tmp_path, make_colmap_model):
    """reloc.label writes an OPENCV lens; the map triangulates and localises with its distortion."""
    from reloc.datasets import DatasetError
    from reloc.datasets.lens import dataset_camera

    lens = (50.0, 51.0, 32.0, 24.0, 0.09, -0.19, 0.002, -0.001)
    make_colmap_model(tmp_path / "opencv", _poses(3, seed=4), camera_model="OPENCV", params=lens, **SPLITS)
    np.testing.assert_allclose(dataset_camera(open_dataset(tmp_path / "opencv", "train")).distortion, lens[4:])
    make_colmap_model(tmp_path / "fisheye", _poses(3, seed=4), camera_model="OPENCV_FISHEYE", params=lens,
                      **SPLITS)
    with pytest.raises(DatasetError, match="OPENCV_FISHEYE"):
        dataset_camera(open_dataset(tmp_path / "fisheye", "train"))


def test_sevenscenes_bad_split_line_and_missing_sequence(sevenscenes, tmp_path):
    root = tmp_path / "stairs"
    shutil.copytree(sevenscenes, root)
    (root / "TrainSplit.txt").write_text("sequence2\nseq three\n")
    with pytest.raises(DatasetError, match=r"TrainSplit.txt:2"):
        open_dataset(root, "train")
    (root / "TrainSplit.txt").write_text("sequence9\n")
    with pytest.raises(DatasetError, match="seq-09"):
        open_dataset(root, "train")


def test_nerfstudio_bad_json_and_missing_image(rooftop, tmp_path):
    (tmp_path / "transforms.json").write_text('{"frames": [ }')
    with pytest.raises(DatasetError, match=r"transforms.json:1: invalid JSON"):
        open_dataset(tmp_path, "all")
    meta = {"frames": [{"file_path": "images/missing.png", "transform_matrix": np.eye(4).tolist()}]}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"frames\[0\] \(images/missing.png\): image not found"):
        open_dataset(tmp_path, "all")
    with pytest.raises(DatasetError, match="no 'train_filenames' key and no train.txt"):
        open_dataset(tmp_path, "train")


def test_unknown_layout_and_spec(tmp_path):
    with pytest.raises(DatasetError, match="unknown dataset layout"):
        open_dataset(tmp_path)
    with pytest.raises(DatasetError, match="not found"):
        open_dataset(tmp_path / "nope")
    assert parse_dataset_spec("data/x:train")[1] == "train"
    assert parse_dataset_spec("data/x")[1] == "test"
