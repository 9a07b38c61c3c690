"""Automatic labelling: frame selection, split, world frame, and SfM on a few real rooftop frames."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from itertools import pairwise
from pathlib import Path

import cv2
import numpy as np
import pytest

from reloc.cli import descendants, run_main
from reloc.colmap import camera_poses
from reloc.datasets import open_dataset
from reloc.geometry import (
    Pose,
    Sim3,
    quat_multiply,
    quat_to_rotmat,
    rotation_error_deg,
    rotation_taking,
    rotvec_to_quat,
    umeyama_sim3,
)
from reloc.label.__main__ import main
from reloc.label.densify import Stretch, frame_ranges_between, time_between, troubled_stretches
from reloc.label.keyframes import (
    count_distinct,
    dataset_names,
    keyframes,
    names_in_dataset,
    sharpest_per_window,
    sharpness,
    thumbnail,
    video_keyframes,
)
from reloc.label.neighbours import (
    LONG_RANGE_CONFIRM_DEG,
    confirmed_steps,
    contradicted_pairs,
    disagreements_with_neighbours,
    rotation_gaps,
    verify_long_range_pairs,
)
from reloc.label.pipeline import (
    Checks,
    LabelConfig,
    LabelError,
    Labelling,
    Stages,
    block_split,
    confirmed_full_model,
    estimated_up,
    known_frames_named_as_in_the_dataset,
    label,
)
from reloc.label.second_opinion import disputed
from reloc.label.sequence import (
    Step,
    consistent_chain,
    deregister,
    folder_times,
    linked_steps,
    off_the_path,
    runs_faster_than_the_walk,
    steps_beyond_bounds,
    stretched_runs,
)
from reloc.label.sfm import SfmError, SfmOptions
from reloc.label.sfm.database import chain_database, delete_pairs, with_every_verified_pair
from reloc.label.sfm.mapping import merge_pieces, refine_lens, register_missing
from reloc.label.sfm.match import verified_name_pairs
from reloc.label.sfm.pairs import sequential_pairs, unique_pairs
from reloc.stream.sources import SourceFrame

# 32 consecutive frames up the staircase: every fourth is held out as a separate "test walk".
ROOT = Path(__file__).resolve().parents[2]
STRETCH = [f"frame_{i:05d}.png" for i in range(19, 51)]
TEST_SUBSET = STRETCH[3::4]  # 8 frames
SUBSET = [n for n in STRETCH if n not in TEST_SUBSET]  # 24 frames


def leftovers(parent: Path) -> list[str]:
    return [p.name for p in parent.iterdir() if p.name.startswith(".")]


# ----------------------------------------------------------------------------- pure functions
def test_block_split_mimics_the_rooftop_reference(rooftop):
    names = [f"images/frame_{i:05d}.png" for i in range(1, 303)]
    train, test = block_split(names, block=10, every=4)
    assert test == (rooftop / "test.txt").read_text().split()
    assert train == (rooftop / "train.txt").read_text().split()


def test_added_frames_join_the_block_of_the_keyframe_before_them():
    names = [f"frame_{15 * k:06d}.jpg" for k in range(40)]
    times = {n: float(k) for k, n in enumerate(names)}
    plain = block_split(names, block=10, every=4)
    extra = {"frame_000457.jpg": 30.5, "frame_000442.jpg": 29.5}  # inside the first test block, before it
    names = sorted(names + list(extra))
    train, test = block_split(names, block=10, every=4, times=times | extra)
    assert test == sorted(plain[1] + ["frame_000457.jpg"]) and "frame_000442.jpg" in train


def test_troubled_stretches_reach_one_keyframe_past_each_bad_step_and_missing_run():
    order = [f"frame_{15 * k:06d}.jpg" for k in range(12)]
    registered = set(order) - {order[6], order[7]}
    bad = Step(order[2], order[3], 1, 90.0, 0.1, 60.0, 1.0)
    stretches = troubled_stretches(order, registered, [bad])
    assert [(s.first, s.last) for s in stretches] == [(1, 4), (5, 8)]
    assert "turns 90°" in stretches[0].why and "2 frame(s) not registered" in stretches[1].why
    merged = troubled_stretches(order, registered, [bad, Step(order[4], order[5], 1, 90.0, 0.1, 60.0, 1.0)])
    assert [(s.first, s.last) for s in merged] == [(1, 8)]  # overlapping stretches become one


def test_each_gap_of_a_stretch_is_split_in_its_middle_until_every_frame_is_there():
    order = ["frame_000000.jpg", "frame_000015.jpg", "frame_000017.jpg", "frame_000018.jpg"]
    assert frame_ranges_between(order, Stretch(0, 3, "")) == [(4, 11), (16, 16)]  # the 1-frame gap: none
    assert frame_ranges_between(order[2:], Stretch(0, 1, "")) == []
    times = {n: float(k) for k, n in enumerate(order)}
    assert time_between(order, times, 5) == pytest.approx(1 / 3)


def test_sequential_pairs_window_and_quadratic_steps():
    names = [f"f{i:02d}" for i in range(40)]
    pairs = sequential_pairs(names, overlap=3, quadratic=True)
    assert ("f00", "f01") in pairs and ("f00", "f03") in pairs and ("f00", "f04") in pairs
    assert ("f00", "f05") not in pairs  # 5 is neither within the window nor a power of two
    assert len(unique_pairs(pairs + [(b, a) for a, b in pairs])) == len(pairs)


def test_estimated_up_ignores_a_constant_pitch():
    # Cameras turning around world +z (up), all pitched 20 degrees down, no roll.
    world_from_level = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # OpenCV camera looking along +y
    pitch = Pose(np.zeros(3), rotvec_to_quat([np.radians(-20), 0, 0])).rotation
    poses = []
    for yaw in np.linspace(0, 2.5, 12):
        R = Pose(np.zeros(3), rotvec_to_quat([0, 0, yaw])).rotation @ world_from_level @ pitch
        poses.append(Pose.from_camera_to_world(np.c_[R, np.zeros(3)]))
    np.testing.assert_allclose(estimated_up(poses), [0, 0, 1], atol=1e-6)
    R = rotation_taking(np.array([0.0, 1, 0]), np.array([0.0, 0, 1]))
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def walk(centres, yaws_deg=None) -> list[Pose]:
    """Cameras at ``centres`` turned about z by ``yaws_deg``."""
    yaws = np.zeros(len(centres)) if yaws_deg is None else np.radians(yaws_deg)
    return [Pose(np.asarray(c, float), rotvec_to_quat([0, 0, y])) for c, y in zip(centres, yaws)]


def test_photos_two_mappers_place_apart_are_disputed_after_the_similarity_of_the_rest():
    """Photos in no order: a second model (another scale, rotation and origin) that agrees on most photos
    but puts a burst of five elsewhere and turns one photo round disputes exactly those six; the same
    model agrees everywhere; one sharing too few photos gives no verdict."""
    angles = np.radians(np.arange(30) * 12.0)
    ours = dict(zip([f"{k}.jpg" for k in range(30)],
                    walk(np.c_[np.cos(angles), np.sin(angles), 0.1 * np.arange(30) / 30], np.arange(30) * 12.0 + 180)))
    sim = Sim3(2.5, quat_to_rotmat(rotvec_to_quat([0.3, -0.2, 1.0])), np.array([4.0, -1.0, 2.0]))
    other = {n: sim.apply_pose(p) for n, p in ours.items()}
    assert disputed(ours, other) == {}
    for k in range(10, 15):  # the burst: 0.6 units (30 % of the ring's 2-unit extent) away
        p = ours[f"{k}.jpg"]
        other[f"{k}.jpg"] = sim.apply_pose(Pose(p.position + [0.6, 0, 0], p.quaternion))
    p = ours["20.jpg"]
    other["20.jpg"] = sim.apply_pose(Pose(p.position, quat_multiply(p.quaternion, rotvec_to_quat([0, np.pi / 2, 0]))))
    verdict = disputed(ours, other)
    assert sorted(verdict, key=lambda n: int(n[:-4])) == [f"{k}.jpg" for k in (10, 11, 12, 13, 14, 20)]
    assert all(pct > 25 for pct, _ in (verdict[f"{k}.jpg"] for k in range(10, 15)))
    assert verdict["20.jpg"][1] == pytest.approx(90, abs=0.5) and verdict["20.jpg"][0] < 1
    assert disputed(ours, {n: other[n] for n in list(other)[:10]}) is None  # 10 of 30 shared: no verdict


def test_a_piece_of_the_walk_placed_far_away_is_not_joined_over_a_short_gap():
    # 40 frames walking along x at 0.3 a frame; frames 0-9 were placed 12 units off, 10-11 are missing
    numbers = [k for k in range(40) if k not in (10, 11)]
    poses = walk([[0.3 * k + (12.0 if k < 10 else 0.0), 0, 0] for k in numbers])
    chain = consistent_chain(poses, numbers, speed=0.3, turn_rate=2.0)
    assert [numbers[i] for i in chain] == list(range(12, 40))


def test_a_flipped_piece_of_an_orbit_is_not_joined():
    # an orbit turning 5 degrees a frame; frames 20-27 came out turned by 150 degrees, in place
    numbers = list(range(40))
    yaws = [5.0 * k + (150.0 if 20 <= k < 28 else 0.0) for k in numbers]
    angles = np.radians([5.0 * k for k in numbers])
    poses = walk(np.c_[np.cos(angles), np.sin(angles), np.zeros(40)], yaws)
    chain = consistent_chain(poses, numbers, speed=0.087, turn_rate=5.0)
    assert [numbers[i] for i in chain] == [k for k in numbers if not 20 <= k < 28]
    # left in place, the two ends of the flipped piece are the steps named in the report
    steps = steps_beyond_bounds(list(zip(numbers, map(str, numbers), poses)))
    turns = [(s.first, s.second) for s in steps if s.turn_words == "turns"]
    assert turns == [("19", "20"), ("27", "28")]
    assert all(s.rotation_deg > s.rotation_bound_deg for s in steps)
    # and the turn changes abruptly on both sides of each end
    reversals = {(s.first, s.second) for s in steps if s.turn_words == "changes its turn by"}
    assert reversals == {("19", "20"), ("20", "21"), ("27", "28"), ("28", "29")}


def test_a_gap_in_a_folders_numbering_is_time_not_a_jump():
    # photos 0-19 and 35-54 of a walk at 0.3 a frame: the folder has no photos 20-34 (fox skips numbers so)
    numbers = [k for k in range(55) if not 20 <= k < 35]
    names = [f"{k:04d}.jpg" for k in numbers]
    poses = walk([[0.3 * k, 0, 0] for k in numbers])
    times = folder_times(names)
    assert times["0035.jpg"] - times["0019.jpg"] == 16
    rows = {n: k for k, n in enumerate(names)}
    ordered = list(zip([times[n] for n in names], names, poses))
    assert steps_beyond_bounds(ordered, rows=rows) == []
    assert len(consistent_chain(poses, [times[n] for n in names], 0.3, 1.0, rows=list(range(40)))) == 40
    # counted by position, the gap is one step of 4.8: a jump
    assert [(s.first, s.second) for s in steps_beyond_bounds(list(zip(range(40), names, poses)))] == [
        ("0019.jpg", "0035.jpg")]
    # a frame of the input between them (left unregistered) caps the credit again
    del rows["0019.jpg"]
    assert steps_beyond_bounds(ordered[:19] + ordered[20:], rows=rows | {"0018.jpg": 18, "0035.jpg": 20})
    assert folder_times(["1_0.jpg", "1_1.jpg", "2_0.jpg"]) is None  # numbers that do not rise: positions


def test_photos_whose_neighbours_in_name_order_do_not_match_are_not_bounded_there():
    """A ring of 40 photos at 9° a photo, named so that the order jumps twice to the far side of the ring
    (as the Middlebury temple ring does where the gantry changed its path; those neighbours share no match):
    judged as a walk, the jumps are steps and the longest chain drops the photos between them; with the
    stretches of matching neighbours, every step is within bounds and every photo is kept."""
    ring = [*range(15), *range(35, 40), *range(15, 35)]  # name order: 0-14, 35-39, 15-34
    angles = np.radians([9.0 * k for k in ring])
    poses = walk(np.c_[np.cos(angles), np.sin(angles), np.zeros(40)], [9.0 * k + 180 for k in ring])
    names = [f"{k:04d}.jpg" for k in range(40)]
    ordered = list(zip(range(40), names, poses))
    stretches = {n: (k >= 15) + (k >= 20) for k, n in enumerate(names)}  # breaks before 15 and 20
    assert len(steps_beyond_bounds(ordered)) >= 2
    assert steps_beyond_bounds(ordered, stretches=stretches) == []
    speed, turn = 2 * np.sin(np.radians(4.5)), 9.0
    assert len(consistent_chain(poses, list(range(40)), speed, turn)) < 40
    assert len(consistent_chain(poses, list(range(40)), speed, turn,
                                stretch=[stretches[n] for n in names])) == 40
    assert linked_steps(names[:4], None) == [True] * 3


def test_a_jump_between_photos_that_their_matches_confirm_is_kept():
    """A ring of photos at 9° a photo whose name order skips five photos (9° -> 54°, a step 5.8 times the
    median: the temple ring's photos 5 -> 6 turn 46°), the two photos still matching: judged as a walk the
    skip is a jump and the longest chain drops a photo beside it (as 0006 was dropped); confirmed by the
    two photos' own matches, it is a step like any other."""
    ring = [*range(10), *range(15, 40)]
    angles = np.radians([9.0 * k for k in ring])
    poses = walk(np.c_[np.cos(angles), np.sin(angles), np.zeros(len(ring))], [9.0 * k + 180 for k in ring])
    names = [f"{k:04d}.jpg" for k in ring]
    ordered = list(zip(range(len(ring)), names, poses))
    assert [(s.first, s.second) for s in steps_beyond_bounds(ordered)] == [("0009.jpg", "0015.jpg")]
    assert steps_beyond_bounds(ordered, confirmed={("0009.jpg", "0015.jpg")}) == []
    speed, turn = 2 * np.sin(np.radians(4.5)), 9.0
    numbers = list(range(len(ring)))
    assert len(consistent_chain(poses, numbers, speed, turn)) == len(ring) - 1
    assert len(consistent_chain(poses, numbers, speed, turn, confirmed={10})) == len(ring)
    assert off_the_path(poses, numbers, set(numbers), speed, confirmed={10}) == []


def test_a_steady_turn_is_plausible():
    numbers = list(range(40))
    angles = np.radians([9.0 * k for k in numbers])  # an orbit at 9 degrees a frame, looking inwards
    poses = walk(np.c_[np.cos(angles), np.sin(angles), np.zeros(40)], [9.0 * k + 180 for k in numbers])
    assert steps_beyond_bounds(list(zip(numbers, map(str, numbers), poses))) == []


def test_a_single_frame_off_the_path_is_found_but_a_sharp_turn_is_not():
    numbers = list(range(30))
    path = [[0.3 * k, 0, 0] if k < 15 else [4.2, 0.3 * (k - 14), 0] for k in numbers]  # 90 degree turn
    centres = np.array(path, float)
    centres[22] += [1.0, 0, 0]  # 3.3 steps sideways
    assert off_the_path(walk(centres), numbers, set(range(30)), speed=0.3) == [22]


def test_an_overlay_that_stays_still_is_told_from_a_pan_across_a_far_skyline():
    """A logo in a corner matches itself at the same pixels: a watermark. A pan moves every match by one
    translation (what COLMAP's own watermark test also flags), and a camera at rest keeps its matches
    still all over the frame: neither is one."""
    from reloc.label.sfm.match import OVERLAY_RATIO, overlay_fraction

    rng = np.random.default_rng(0)
    size = (480, 270)
    logo = rng.uniform([400, 220], [470, 265], (40, 2))
    scene = rng.uniform([60, 60], [420, 210], (10, 2))
    a = np.vstack([logo, scene])
    b = np.vstack([logo + rng.normal(0, 0.2, logo.shape), scene + [25.0, 3.0]])
    assert overlay_fraction(a, b, size, size) >= OVERLAY_RATIO
    border = np.vstack([rng.uniform([0, 0], [480, 30], (40, 2)), rng.uniform([0, 240], [480, 270], (40, 2))])
    assert overlay_fraction(border, border + [30.0, 0.0], size, size) == 0  # a pan along the skyline
    still = rng.uniform([0, 0], size, (200, 2))
    assert overlay_fraction(still, still, size, size) < OVERLAY_RATIO  # a camera at rest
    assert overlay_fraction(np.zeros((0, 2)), np.zeros((0, 2)), size, size) == 0


def test_a_pair_whose_matches_are_a_still_overlay_is_marked_and_the_others_are_not(small_walk, tmp_path):
    """In a copy of a real database, one pair's matched keypoints are moved onto the same pixels along the
    top border in both frames (a burned-in caption): that pair alone becomes a watermark."""
    import pycolmap

    from reloc.label.sfm.match import mark_overlays

    out, _ = small_walk
    database = shutil.copy(out / "database.db", tmp_path / "database.db")
    with pycolmap.Database.open(str(database)) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
        verified = [(pycolmap.pair_id_to_image_pair(p), g) for p, g in zip(pair_ids, geometries)
                    if len(g.inlier_matches) >= 15]
        (a, b), geometry = verified[0]
        m = np.asarray(geometry.inlier_matches)
        caption = np.c_[np.linspace(5, 300, len(m)), np.full(len(m), 3.0)]
        for image_id, column in ((a, 0), (b, 1)):
            keypoints = np.array(db.read_keypoints(image_id))
            keypoints[m[:, column], :2] = caption
            db.update_keypoints(image_id, keypoints)
    pairs = [(names[i], names[j]) for (i, j), _ in verified]
    mark_overlays(database, pairs)
    with pycolmap.Database.open(str(database)) as db:
        marked = [(i, j) for (i, j), _ in verified
                  if db.read_two_view_geometry(i, j).config == pycolmap.TwoViewGeometryConfiguration.WATERMARK]
    assert marked == [(a, b)]


def test_sharpest_frame_of_each_window_is_kept(rooftop):
    sharp = cv2.cvtColor(cv2.imread(str(rooftop / "images" / "frame_00050.png")), cv2.COLOR_BGR2RGB)
    blurred = cv2.GaussianBlur(sharp, (9, 9), 3)
    assert sharpness(sharp) > 3 * sharpness(blurred)
    # 10 Hz stream, 2 Hz windows: the sharp frame sits at a different place in each window of five
    frames = [SourceFrame(i, i / 10, f"frame {i}", sharp if i % 5 == (i // 5) % 5 else blurred)
              for i in range(20)]
    kept = list(sharpest_per_window(frames, fps=2))
    assert [k.index for k in kept] == [0, 6, 12, 18]


def test_video_keyframes_are_numbered_by_video_frame(tmp_path, rooftop, make_video):
    rgbs = [cv2.cvtColor(cv2.imread(str(rooftop / "images" / n)), cv2.COLOR_BGR2RGB) for n in SUBSET[:10]]
    video = make_video(tmp_path / "walk.mp4", rgbs, fps=10)
    frames, expected = video_keyframes(video, fps=2)
    kept = list(frames)
    assert expected == 2 and len(kept) == 2
    assert kept[0].index in range(5) and kept[1].index in range(5, 10)
    assert count_distinct([thumbnail(k.rgb) for k in kept]) == 2


# ----------------------------------------------------------------------------- SfM on real frames
def test_features_and_matches_are_the_same_on_one_worker_and_on_two(rooftop, tmp_path, monkeypatch):
    """Each chunk of images or pairs is one single-threaded COLMAP call in some worker process; the
    database comes out the same whatever the number of workers and however the pairs are chunked (and so
    does everything after it)."""
    from reloc.colmap import load_pycolmap
    from reloc.label.sfm import match
    from reloc.label.sfm.extract import extract_features
    from reloc.label.sfm.match import match_pairs

    names = STRETCH[:20]
    pairs = sequential_pairs(names, 3)
    contents = []
    for workers, chunk in ((1, 64), (2, 64), (2, 8)):
        work = tmp_path / f"workers_{workers}_{chunk}"
        work.mkdir()
        opts = SfmOptions(workers=workers)
        monkeypatch.setattr(match, "MIN_CHUNK_PAIRS", chunk)
        extract_features(work / "database.db", rooftop / "images", names, opts)  # 2 chunks of 16 and 4
        # 2 chunks, the second already done; or 8 chunks of 14, the last four already done
        match_pairs(work / "database.db", pairs * 2, work, opts)
        with load_pycolmap().Database.open(str(work / "database.db")) as db:
            ids = {im.name: im.image_id for im in db.read_all_images()}
            contents.append(([db.read_keypoints(ids[n]) for n in names],
                             [db.read_descriptors(ids[n]).data for n in names],
                             [db.read_two_view_geometry(ids[a], ids[b]).inlier_matches for a, b in pairs]))
        assert not list(work.rglob("worker_*.db"))
    for one, *others in zip(*contents):
        for other in others:
            assert len(one) == len(other) and all(np.array_equal(a, b) for a, b in zip(one, other))
    assert sum(len(m) for m in contents[0][2]) > 1000


def test_photo_names_with_white_space_get_names_colmap_can_pair():
    images = [Path(n) for n in ("IMG (1).jpg", "IMG_(1).jpg", "a  b.png", "plain.jpg", "c\td.JPG")]
    assert dataset_names(images) == ["IMG_(1)_2.jpg", "IMG_(1).jpg", "a_b.png", "plain.jpg", "c_d.JPG"]


def test_photos_named_with_spaces_are_matched(rooftop, tmp_path):
    """COLMAP reads a pair list split at spaces: "frame (2).png" would be cut in two and its pairs dropped
    with a log line only. The photos are renamed for the dataset, and a name it cannot pair is refused."""
    from reloc.label.sfm.extract import extract_features
    from reloc.label.sfm.match import match_pairs

    folder = tmp_path / "photos"
    folder.mkdir()
    for k, n in enumerate(STRETCH[:5]):
        shutil.copy(rooftop / "images" / n, folder / f"frame ({k + 1}).png")
    frames, _ = keyframes(folder, 2.0)
    images = tmp_path / "images"
    images.mkdir()
    names = []
    for frame in frames:
        cv2.imwrite(str(images / frame.source_name), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
        names.append(frame.source_name)
    assert names == [f"frame_({k}).png" for k in range(1, 6)]
    assert names_in_dataset(folder) == {f"frame ({k}).png": f"frame_({k}).png" for k in range(1, 6)}
    db, opts = tmp_path / "database.db", SfmOptions(workers=1)
    extract_features(db, images, names, opts)
    pairs = list(pairwise(names))
    match_pairs(db, pairs, tmp_path, opts)
    assert {tuple(sorted(p)) for p in verified_name_pairs(db, opts.min_num_matches)} >= set(pairs)
    with pytest.raises(SfmError, match="white space"):
        match_pairs(db, [("frame (1).png", names[1])], tmp_path, opts)


WALK_OPTIONS = SfmOptions(overlap=6, loop_candidates=4)  # a short walk: fewer neighbours and loop candidates
@pytest.fixture(scope="module")
def small_walk(rooftop, tmp_path_factory):
    """24 rooftop frames as the main "video" (a folder) and 6 others as a separate test walk."""
    root = tmp_path_factory.mktemp("walk")
    for folder, names in (("train", SUBSET), ("test", TEST_SUBSET)):
        (root / folder).mkdir()
        for n in names:
            shutil.copy(rooftop / "images" / n, root / folder / n)
    out = root / "datasets" / "walk"
    cfg = LabelConfig(rrd=str(root / "walk.rrd"), sfm=WALK_OPTIONS)  # the default thread count
    report = label(root / "train", out, cfg, test_source=root / "test")
    return out, report


def test_label_registers_the_walk_and_matches_the_reference(small_walk, rooftop):
    out, report = small_walk
    assert report["registered"] >= 0.8 * len(SUBSET)
    assert report["test_registered"] >= 6
    assert report["mean_reprojection_error_px"] < 1.5 and report["points3D"] > 1000
    assert set(report["seconds"]) >= {"frames", "features", "matching", "register"}
    assert any(stage.startswith("mapping") for stage in report["seconds"])  # .../screened: pairs were removed
    # Our camera centres, aligned by a similarity to the reference ones, lie on them.
    ref = {Path(f.name).name: f.pose for f in open_dataset(rooftop, "all").frames}
    ours = {Path(f.name).name: f.pose for f in open_dataset(out, "all").frames}
    names = sorted(ours)
    A, B = np.array([ours[n].position for n in names]), np.array([ref[n].position for n in names])
    sim = umeyama_sim3(A, B)
    extent = np.ptp(B, axis=0).max()
    rmse = np.sqrt((np.linalg.norm(sim.apply_points(A) - B, axis=1) ** 2).mean())
    assert rmse < 0.02 * extent, (rmse, extent)
    # Rotations relative to the first frame: a similarity fitted to 26 nearly collinear centres has a
    # rotation uncertain by about 2 degrees, which would show as the same offset on every frame.
    first = names[0]
    rot = [rotation_error_deg(Pose.from_camera_to_world(np.c_[ours[first].rotation.T @ ours[n].rotation,
                                                              np.zeros(3)]),
                              Pose.from_camera_to_world(np.c_[ref[first].rotation.T @ ref[n].rotation,
                                                              np.zeros(3)])) for n in names[1:]]
    assert np.median(rot) < 1.0, rot


def test_labelling_again_in_one_process_overwrites_with_the_same_poses(small_walk, tmp_path):
    """A second label() call in the same process replaces an existing dataset (--overwrite) and gives
    exactly the first call's poses, with the default thread count: every stage that draws from COLMAP's
    process-wide random generator reseeds it, and mapping runs on one thread (docs/experiments.md)."""
    out, _ = small_walk
    root = out.parents[1]
    again = tmp_path / "walk"
    shutil.copytree(out, again)
    (again / "stale.txt").write_text("from an earlier run")
    cfg = LabelConfig(overwrite=True, sfm=WALK_OPTIONS)
    label(root / "train", again, cfg, test_source=root / "test")
    assert not (again / "stale.txt").exists() and not leftovers(tmp_path)
    first = {f.name: f.pose for f in open_dataset(out, "all").frames}
    second = {f.name: f.pose for f in open_dataset(again, "all").frames}
    assert sorted(second) == sorted(first)
    for name, pose in first.items():
        np.testing.assert_array_equal(second[name].position, pose.position)
        np.testing.assert_array_equal(second[name].quaternion, pose.quaternion)


def test_labelling_in_a_new_process_writes_the_same_poses(small_walk, tmp_path):
    """``python -m reloc.label`` in a process of its own, with one worker process, writes poses.txt byte
    for byte as the fixture's call (one worker a core) did in this one (the printed digits: 1e-9)."""
    import subprocess
    import sys

    out, _ = small_walk
    root = out.parents[1]
    o = WALK_OPTIONS
    subprocess.run([sys.executable, "-m", "reloc.label", str(root / "train"), "--test-video", str(root / "test"),
                    "--out", str(tmp_path / "walk"), "--overlap", str(o.overlap), "--loop-candidates",
                    str(o.loop_candidates), "--workers", "1", "--quiet"], check=True, capture_output=True)
    assert (tmp_path / "walk" / "poses.txt").read_text() == (out / "poses.txt").read_text()


# The repairs must hold when the floats change in the last bits: another CPU's kernels give another model
# of the same frames (1.45 units off on an AMD EPYC where this Xeon's model gave 0.1). Each repair therefore
# runs on the walk labelled with three seeds (three slightly different models) and must meet the
# user-level bounds on every one.
REPAIR_SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def walk_models(small_walk, tmp_path_factory):
    """seed -> the small walk's dataset folder labelled with that seed (seed 0: the fixture's)."""
    out, _ = small_walk
    root, made = out.parents[1], {0: out}

    def labelled(seed: int) -> Path:
        if seed not in made:
            made[seed] = tmp_path_factory.mktemp(f"walk_seed{seed}") / "walk"
            label(root / "train", made[seed], LabelConfig(sfm=replace(WALK_OPTIONS, seed=seed)),
                  test_source=root / "test")
        return made[seed]

    return labelled


def walk_model(walk_models, seed: int):
    """The walk labelled with ``seed``: its folder, model, poses, train frames in order and options."""
    import pycolmap

    out = walk_models(seed)
    model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    before = camera_poses(model)
    names = sorted(n for n in before if not n.startswith("test/"))
    return out, model, before, names, replace(WALK_OPTIONS, seed=seed)


def assert_grown_back(model, before, names, grown, max_fraction=0.02, max_turn_deg=1.0):
    """Each grown-back frame within ``max_fraction`` of the extent of where it was, after a similarity fitted
    to the frames that stayed (the final bundle adjustment moves the whole model a little), and turned by
    less than ``max_turn_deg`` relative to the nearest frame that stayed."""
    after = camera_poses(model)
    kept = [n for n in names if n not in grown]
    sim = umeyama_sim3(np.array([after[n].position for n in kept]), np.array([before[n].position for n in kept]))
    extent = np.ptp([p.position for p in before.values()], axis=0).max()
    for name in grown:
        error = np.linalg.norm(sim.apply_points(after[name].position[None])[0] - before[name].position)
        assert error < max_fraction * extent, (name, error / extent)
        anchor = min(kept, key=lambda n: abs(names.index(n) - names.index(name)))
        turn_before = before[anchor].rotation.T @ before[name].rotation
        turn_after = after[anchor].rotation.T @ after[name].rotation
        angle = np.degrees(np.arccos(np.clip((np.trace(turn_before.T @ turn_after) - 1) / 2, -1, 1)))
        assert angle < max_turn_deg, (name, angle)


@pytest.mark.parametrize("seed", REPAIR_SEEDS)
def test_register_missing_grows_frames_back_from_their_neighbours(walk_models, seed):
    out, model, before, names, options = walk_model(walk_models, seed)
    dropped = names[10:13]  # three frames in a row, regrown from both sides
    for name in dropped:
        model.deregister_frame(model.find_image_with_name(name).frame_id)
    assert sorted(register_missing(out / "database.db", model, names, options)) == dropped
    assert_grown_back(model, before, names, dropped)


def split_in_two(model, second: list[str]):
    """Two models of one reconstruction, as global mapping returns a capture it could not hold together:
    the first without ``second``'s frames, the second with only them, moved by a similarity of its own
    (each model has its own frame and scale)."""
    import pycolmap

    piece = pycolmap.Reconstruction(model)
    for image in list(model.images.values()):
        if image.has_pose:
            (model if image.name in second else piece).deregister_frame(image.frame_id)
    turn = rotvec_to_quat(np.array([0.4, -1.1, 0.7]))
    piece.transform(pycolmap.Sim3d(2.7, pycolmap.Rotation3d(np.r_[turn[1:], turn[0]]), np.array([3.0, -1.0, 8.0])))
    return piece


def rmse_to_reference(poses: dict, names: list[str], rooftop: Path) -> float:
    """Camera-centre RMSE of ``names`` against rooftop's reference after a similarity, in % of the extent."""
    reference = {Path(f.name).name: f.pose for f in open_dataset(rooftop, "all").frames}
    A = np.array([poses[n].position for n in names])
    B = np.array([reference[n].position for n in names])
    err = np.linalg.norm(umeyama_sim3(A, B).apply_points(A) - B, axis=1)
    return 100 * float(np.sqrt((err**2).mean())) / np.ptp(B, axis=0).max()


@pytest.mark.parametrize("seed", REPAIR_SEEDS)
def test_two_pieces_of_one_capture_are_joined_where_their_points_agree(walk_models, seed, rooftop):
    """The walk cut into two models (its second half moved, turned and scaled): the points that both
    halves' matching frames see carry the second into the first, every frame comes back, and the walk
    is as close to the reference as the uncut model (measured on an AMD EPYC: 0.42, 0.87, 0.41 % of the
    extent against 0.91, 0.91, 0.87 % before the cut; retriangulated and bundle-adjusted afresh). The
    same piece with its points shuffled (a wrong piece: they agree on no similarity) is not joined."""
    out, model, before, names, options = walk_model(walk_models, seed)
    second = names[12:]
    piece = split_in_two(model, second)
    assert model.num_reg_images() + piece.num_reg_images() == len(before)
    joined = merge_pieces(out / "database.db", model, [piece], options)
    assert len(joined) == 1 and joined[0]["frames"] == len(second), joined
    assert joined[0]["agreeing"] >= 0.5 * joined[0]["common_points"]
    after = camera_poses(model)
    assert sorted(after) == sorted(before)
    assert rmse_to_reference(after, names, rooftop) <= max(1.0, 1.1 * rmse_to_reference(before, names, rooftop))

    out, model, before, names, options = walk_model(walk_models, seed)
    piece = split_in_two(model, second)
    rng = np.random.default_rng(seed)
    ids = list(piece.points3D)
    for i, j in zip(ids, rng.permutation(ids)):
        piece.points3D[i].xyz = np.array(piece.points3D[j].xyz) + rng.normal(0, 1.0, 3)
    assert merge_pieces(out / "database.db", model, [piece], options) == []
    assert not any(model.find_image_with_name(n).has_pose for n in second)


def lens_refined(true_lens: str, true_params: list[float], mapped_params: list[float]):
    """The camera after the lens pass of a synthetic 480x270 model seen through ``true_lens`` but
    mapped with SIMPLE_RADIAL ``mapped_params`` (f, cx, cy, k)."""
    import pycolmap

    pycolmap.set_random_seed(0)
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs, o.num_frames_per_rig, o.num_points3D = 1, 12, 400
    o.camera_width, o.camera_height = 480, 270
    o.camera_model_id = getattr(pycolmap.CameraModelId, true_lens)
    o.camera_params = true_params
    model = pycolmap.synthesize_dataset(o)
    camera = next(iter(model.cameras.values()))
    camera.model, camera.params = pycolmap.CameraModelId.SIMPLE_RADIAL, mapped_params
    model.cameras[camera.camera_id] = camera
    refine_lens(model, SfmOptions())
    return next(iter(model.cameras.values()))


def test_the_lens_pass_recovers_a_phone_lens_that_mapping_modelled_with_one_term():
    """A model seen through rooftop's lens (k1 0.088, k2 -0.181) but mapped with SIMPLE_RADIAL (the
    mapping's f and k): the OPENCV bundle adjustment finds both distortion terms and the focal length."""
    camera = lens_refined("OPENCV", [419.0, 419.0, 240.0, 135.0, 0.088, -0.181, 0.0, 0.0], [421.0, 240.0, 135.0, 0.02])
    assert camera.model.name == "OPENCV"
    fx, fy, cx, cy, k1, k2, p1, p2 = camera.params
    assert abs(fx - 419) < 1 and abs(fy - 419) < 1 and (cx, cy) == (240, 135)
    assert abs(k1 - 0.088) < 0.005 and abs(k2 + 0.181) < 0.01 and max(abs(p1), abs(p2)) < 1e-3


def test_the_lens_pass_gives_one_focal_length_where_its_two_come_apart():
    """Two focal lengths 20 % apart (beyond FOCAL_ASPECT_GAP: what a narrow-angle ring's model gives, not
    a real lens): the camera is given RADIAL, one focal length between the two, and adjusted again."""
    camera = lens_refined("PINHOLE", [400.0, 480.0, 240.0, 135.0], [440.0, 240.0, 135.0, 0.0])
    assert camera.model.name == "RADIAL"
    f, cx, cy, _, _ = camera.params
    assert 400 < f < 480 and (cx, cy) == (240, 135)


@pytest.mark.parametrize("seed", REPAIR_SEEDS)
def test_frames_whose_points_are_gone_grow_back_from_low_parallax_points(walk_models, seed):
    """The first six frames taken out with every 3D point they saw: no point is left for them, and new
    ones between the kept frames must be triangulated. Under a 60° minimum none is (nothing grows back);
    the second try at 0.5° triangulates them and all six grow back, near where they were."""
    for angles, grows_back in (((60.0,), False), ((60.0, 0.5), True)):
        out, model, before, names, options = walk_model(walk_models, seed)
        dropped = names[:6]
        seen = {p.point3D_id for n in dropped for p in model.find_image_with_name(n).points2D if p.has_point3D()}
        for point in seen:
            model.delete_point3D(point)
        for name in dropped:
            model.deregister_frame(model.find_image_with_name(name).frame_id)
        added = register_missing(out / "database.db", model, names, options, angles_deg=angles)
        assert sorted(added) == (dropped if grows_back else [])
    assert_grown_back(model, before, names, dropped)


def moved_to(rec, name: str, centre: np.ndarray) -> None:
    """Move image ``name`` of a reconstruction to camera centre ``centre``, keeping its orientation."""
    import pycolmap

    frame = rec.frames[rec.find_image_with_name(name).frame_id]
    R = frame.rig_from_world.matrix()[:, :3]
    frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ centre)


def test_a_long_run_faster_than_the_walk_is_found_but_a_short_spurt_is_not():
    # 80 frames along x at 0.3 a frame, faster for 3 steps at 30-33 (a real spurt); frames 0-14 placed 3x
    # farther apart (global mapping stretched them)
    steps = np.full(79, 0.3)
    steps[30:33] = 0.6
    steps[:14] *= 3.0
    numbers = list(range(80))
    poses = walk(np.c_[np.r_[0.0, np.cumsum(steps)], np.zeros(80), np.zeros(80)])
    runs = runs_faster_than_the_walk(list(zip(numbers, map(str, numbers), poses)))
    assert [run for run, _ in runs] == [[str(k) for k in range(15)]]
    assert runs[0][1] == pytest.approx(3.0)


@pytest.mark.parametrize("seed", REPAIR_SEEDS)
def test_a_stretched_run_grows_back_to_scale(walk_models, seed):
    """The first 12 frames placed 2.5x farther apart (as global mapping did to rooftop's first stairs),
    deregistered and grown back from the rest, from one side only: back at their places."""
    out, model, before, names, options = walk_model(walk_models, seed)
    checks = json.loads((out / "label.json").read_text())["checks"]
    assert all(runs == [] for key, runs in checks.items() if key.startswith("stretched_runs_regrown"))
    assert stretched_runs(model, names) == []
    anchor = before[names[11]].position
    for name in names[:11]:
        moved_to(model, name, anchor + 2.5 * (before[name].position - anchor))
    deregister(model, names[:11])
    assert sorted(register_missing(out / "database.db", model, names, options)) == names[:11]
    assert_grown_back(model, before, names, names[:11])


def turned_in_place(rec, name: str, degrees: float) -> None:
    """Turn image ``name`` of a reconstruction about its own centre (about the camera's x axis)."""
    import pycolmap

    image = next(im for im in rec.images.values() if im.name == name)
    frame = rec.frames[image.frame_id]
    m = frame.rig_from_world.matrix()
    turn = quat_to_rotmat(rotvec_to_quat(np.radians(degrees) * np.array([1.0, 0, 0])))
    frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(turn @ m[:, :3]), turn @ m[:, 3])


def test_long_range_pairs_that_contradict_the_chain_are_removed(small_walk, tmp_path):
    """The chain (here the walk's own model) says frame b looks a quarter turn away from where its
    long-range pairs place it, as when the look-alikes of a four-fold symmetric object matched: placed by
    their matches, b turns 90° from its chain pose, so b's long-range pairs are deleted; every other
    long-range pair is checked and stays."""
    import pycolmap

    out, _ = small_walk
    database = shutil.copy(out / "database.db", tmp_path / "database.db")
    chain = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    order = sorted(n for n in camera_poses(chain) if not n.startswith("test/"))
    before = verify_long_range_pairs(database, [chain], order, window=6)
    assert before["contradicted_pairs"] == [] and before["checked"] >= 5  # the true pairs agree with the chain
    with pycolmap.Database.open(str(database)) as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        far = [pycolmap.pair_id_to_image_pair(p) for p in db.read_two_view_geometries()[0]]
    name = {i: n for n, i in ids.items()}
    position = {n: k for k, n in enumerate(order)}
    far = [(name[i], name[j]) for i, j in far if name[i] in position and name[j] in position
           and abs(position[name[i]] - position[name[j]]) > 6]
    b = max(order, key=lambda n: sum(n in pair for pair in far))  # the frame with most long-range pairs
    turned_in_place(chain, b, 90.0)
    result = verify_long_range_pairs(database, [chain], order, window=6)
    delete_pairs(database, contradicted_pairs(result))  # as labelling does before mapping again
    removed = [r["pair"] for r in result["contradicted_pairs"]]
    assert removed and all(b in pair for pair in removed)
    assert all(r["rotation_deg"] == pytest.approx(90, abs=5) for r in result["contradicted_pairs"])
    with pycolmap.Database.open(str(database)) as db:
        for a, c in removed:
            assert not db.exists_two_view_geometry(ids[a], ids[c])
        kept = [pair for pair in far if b not in pair]
        assert kept and all(db.exists_two_view_geometry(ids[a], ids[c]) for a, c in kept)


def test_a_frame_turned_against_its_neighbours_own_matches_is_named(small_walk):
    """The walk's model agrees with the rotation each pair of consecutive frames gives by itself; a frame
    turned 30° in place (a fold's step) contradicts both of its neighbours, and nothing else does."""
    import pycolmap

    out, _ = small_walk
    model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    order = sorted(n for n in camera_poses(model) if not n.startswith("test/"))
    assert disagreements_with_neighbours(out / "database.db", model, order, min_inliers=15) == []
    b = order[len(order) // 2]
    turned_in_place(model, b, 30.0)
    steps = disagreements_with_neighbours(out / "database.db", model, order, min_inliers=15)
    k = order.index(b)
    assert {(s.first, s.second) for s in steps} == {(order[k - 1], b), (b, order[k + 1])}
    assert all(s.rotation_deg == pytest.approx(30, abs=3) for s in steps)
    assert "its own matches" in steps[0].describe()


def long_range_pairs_of_the_walk(small_walk):
    """The walk's database and model, its frames in order, its verified pairs more than 6 frames apart,
    and the frame with most of them."""
    import pycolmap

    out, _ = small_walk
    db = out / "database.db"
    model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    order = sorted(n for n in camera_poses(model) if not n.startswith("test/"))
    position = {n: k for k, n in enumerate(order)}
    far = [p for p in verified_name_pairs(db, 15)
           if p[0] in position and p[1] in position and abs(position[p[0]] - position[p[1]]) > 6]
    return db, model, order, far, max(order, key=lambda n: sum(n in pair for pair in far))


def test_the_rotation_gap_of_a_pair_is_how_far_the_model_turns_from_the_pairs_own_matches(small_walk):
    """A full model that keeps a long-range pair the chain contradicts must turn between its two frames as
    the pair's own matches do: the walk's model does, for most pairs of the frame with most long-range
    pairs (a pair that sees a plane may give a wrong rotation of its own); that frame turned 30° in place
    is 30° further off on each of them, and the other pairs stay as they were."""
    db, model, _, far, b = long_range_pairs_of_the_walk(small_walk)
    before = rotation_gaps(db, model, far, min_inliers=15)
    with_b = [p for p in before if b in p]
    agree = [p for p in with_b if before[p] <= LONG_RANGE_CONFIRM_DEG]
    assert len(agree) >= 3 and len(agree) >= 0.75 * len(with_b), before
    turned_in_place(model, b, 30.0)
    after = rotation_gaps(db, model, far, min_inliers=15)
    assert all(after[p] == pytest.approx(30, abs=LONG_RANGE_CONFIRM_DEG) for p in agree), after
    assert all(after[p] == pytest.approx(before[p], abs=1e-6) for p in before if b not in p)


def test_the_full_model_keeps_the_pairs_the_chain_contradicts_only_where_it_confirms_them(small_walk, tmp_path):
    """The chain contradicted long-range pairs: the walk's own model, plausible at every step, turns
    between their frames as their matches do, so it stands with them. With one frame turned 30° in place
    (as a look-alike would turn it) its pairs are ~30° off and the model is refused before any repair;
    turned 24° (a fold, not a jump the repair takes out), the pairs of another frame still agree, but
    the steps of the turned one break, and it is refused for them."""
    db, model, order, far, b = long_range_pairs_of_the_walk(small_walk)
    run = Labelling(db.parent / "images", tmp_path, order, LabelConfig(sfm=WALK_OPTIONS), Stages(),
                    Checks(time_ordered=True, order="video"))

    def agreeing_pairs_of(frame: str) -> dict:  # a verdict that contradicts them (others: see the test above)
        gaps = rotation_gaps(db, model, [p for p in far if frame in p], min_inliers=15)
        return {"contradicted_pairs": [{"pair": list(p)} for p, g in gaps.items() if g <= LONG_RANGE_CONFIRM_DEG]}

    kept = agreeing_pairs_of(b)
    assert len(kept["contradicted_pairs"]) >= 3
    assert confirmed_full_model(run, db, [model], kept, "") is not None
    assert kept["kept_by_full_model"] and kept["full_model_steps_left"] == 0
    refused = {"contradicted_pairs": [dict(r) for r in kept["contradicted_pairs"]]}
    turned_in_place(model, b, 30.0)
    assert confirmed_full_model(run, db, [model], refused, "") is None
    assert not refused["kept_by_full_model"] and "full_model_steps_left" not in refused  # not repaired
    assert all(r["full_model_against_own_deg"] == pytest.approx(30, abs=LONG_RANGE_CONFIRM_DEG)
               for r in refused["contradicted_pairs"])
    turned_in_place(model, b, -6.0)
    other = agreeing_pairs_of(next(n for n in order[::-1] if abs(order.index(n) - order.index(b)) > 2))
    assert other["contradicted_pairs"] and all(b not in r["pair"] for r in other["contradicted_pairs"])
    assert confirmed_full_model(run, db, [model], other, "") is None
    assert other["full_model_steps_left"] >= 2  # the turned frame against both neighbours' own matches


def moved(rec, name: str, offset: np.ndarray) -> None:
    """Move image ``name`` of a reconstruction by ``offset`` (world frame), its orientation kept."""
    import pycolmap

    image = next(im for im in rec.images.values() if im.name == name)
    frame = rec.frames[image.frame_id]
    m = frame.rig_from_world.matrix()
    frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(m[:, :3]), m[:, 3] - m[:, :3] @ offset)


def test_a_step_is_confirmed_only_where_the_model_moves_as_the_frames_own_matches_say(small_walk):
    """Many of the walk's steps move and turn as the two frames' matches say (10 of 23; the others see a
    plane or turn in place and have no reliable direction); a frame moved sideways by three steps, or turned 30°
    in place, is confirmed by neither of its neighbours, and the other steps stay as they were."""
    import pycolmap

    out, _ = small_walk
    db = out / "database.db"
    model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    order = sorted(n for n in camera_poses(model) if not n.startswith("test/"))
    every = [Step(a, b, 1, 0.0, 0.0, 0.0, 0.0) for a, b in pairwise(order)]
    before = confirmed_steps(db, model, order, every, min_inliers=15)
    assert len(before) >= len(every) // 4
    k = next(k for k in range(1, len(order) - 1)
             if {(order[k - 1], order[k]), (order[k], order[k + 1])} <= before)
    around = {(order[k - 1], order[k]), (order[k], order[k + 1])}
    poses = camera_poses(model)
    step = np.median([np.linalg.norm(poses[b].position - poses[a].position) for a, b in pairwise(order)])
    forward = poses[order[k + 1]].position - poses[order[k - 1]].position
    sideways = np.cross(forward, poses[order[k]].rotation[:, 1])  # perpendicular to the path and to "down"
    moved(model, order[k], 3 * step * sideways / np.linalg.norm(sideways))
    assert confirmed_steps(db, model, order, every, min_inliers=15) == before - around
    moved(model, order[k], -3 * step * sideways / np.linalg.norm(sideways))
    turned_in_place(model, order[k], 30.0)
    assert confirmed_steps(db, model, order, every, min_inliers=15) == before - around


def test_registration_counts_the_pairs_the_calibration_marked_degenerate(small_walk, tmp_path):
    """A pair marked degenerate (no calibrated relative pose) keeps its verified matches, but COLMAP's
    correspondence graph skips it; the copy for registering photos counts it again."""
    import pycolmap

    out, _ = small_walk
    db = tmp_path / "marked.db"
    shutil.copy(out / "database.db", db)

    def correspondences(path: Path, image_id: int) -> int:
        with pycolmap.Database.open(str(path)) as d:
            options = pycolmap.DatabaseCacheOptions()
            options.min_num_matches = 15
            graph = pycolmap.DatabaseCache.create(d, options).correspondence_graph
        return graph.num_correspondences_for_image(image_id)

    with pycolmap.Database.open(str(db)) as d:
        pair_ids, geometries = d.read_two_view_geometries()
        k = int(np.argmax([len(g.inlier_matches) for g in geometries]))
        a, b = pycolmap.pair_id_to_image_pair(pair_ids[k])
    whole = correspondences(db, a)
    with pycolmap.Database.open(str(db)) as d:
        geometry = d.read_two_view_geometry(a, b)
        geometry.config = pycolmap.TwoViewGeometryConfiguration.DEGENERATE
        d.update_two_view_geometry(a, b, geometry)
    assert correspondences(db, a) <= whole - len(geometry.inlier_matches)
    restored = with_every_verified_pair(db, tmp_path / "registration.db", 15)
    assert correspondences(restored, a) == whole


def test_the_chain_database_keeps_only_neighbours(small_walk, tmp_path):
    import pycolmap

    out, _ = small_walk
    order = sorted(f.name for f in open_dataset(out, "train").frames)
    chain = chain_database(out / "database.db", tmp_path / "chain.db", order, window=3)
    position = {n: k for k, n in enumerate(order)}
    with pycolmap.Database.open(str(chain)) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, _ = db.read_two_view_geometry_num_inliers()
    gaps = [abs(position[names[i]] - position[names[j]]) for i, j in map(pycolmap.pair_id_to_image_pair, pair_ids)
            if names[i] in position and names[j] in position]
    assert gaps and max(gaps) <= 3


def test_label_output_is_a_dataset_folder(small_walk):
    out, report = small_walk
    train, test = open_dataset(out, "train"), open_dataset(out, "test")
    assert train.format == "colmap"
    assert {f.name for f in test.frames} <= {f"test/{n}" for n in TEST_SUBSET}
    assert len(train) == report["registered"] and len(test) == report["test_registered"]
    assert train.intrinsics.width == 480 and 300 < train.intrinsics.fx < 550  # estimated; truth ~419
    # the pose list says the same as the COLMAP model
    rows = [line.split() for line in (out / "poses.txt").read_text().splitlines() if not line.startswith("#")]
    listed = {r[0]: Pose(np.array(r[1:4], float), np.array(r[4:8], float)) for r in rows}
    for f in train.frames + test.frames:
        np.testing.assert_allclose(listed[f.name].position, f.pose.position, atol=1e-6)
        assert rotation_error_deg(listed[f.name], f.pose) < 1e-3
    cameras = json.loads((out / "intrinsics.json").read_text())
    assert len(cameras) == 2  # one camera per video
    # up is +z: the camera y axes (down in the image) point down on average
    down = np.mean([f.pose.rotation[:, 1] for f in train.frames], axis=0)
    assert down[2] < -0.8
    assert not leftovers(out.parent)
    assert (out.parent.parent / "walk.rrd").stat().st_size > 10_000  # points and camera frustums


# ----------------------------------------------------------------------------- bad input
def test_missing_input_is_one_clear_error(tmp_path, capsys):
    assert run_main(main, [str(tmp_path / "nope.mp4"), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "not found" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_sigterm_ends_a_labelling_with_its_workers_and_leaves_nothing(tmp_path, rooftop):
    """`kill` or `timeout` signal the command only, not the SfM processes it started (a terminal's Ctrl-C
    reaches those through their process group): they are killed, and the temporary output removed."""
    folder = tmp_path / "photos"
    folder.mkdir()
    for n in STRETCH:
        shutil.copy(rooftop / "images" / n, folder / n)
    out = tmp_path / "datasets" / "walk"
    proc = subprocess.Popen([sys.executable, "-m", "reloc.label", str(folder), "--out", str(out), "--quiet"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline, workers = time.time() + 120, []
    while time.time() < deadline and proc.poll() is None:  # until its SfM workers extract features
        workers = descendants(proc.pid)
        if len(workers) >= 2 and list(out.parent.glob(".walk.*.partial/work/database.db")):
            break
        time.sleep(0.1)
    assert proc.poll() is None and len(workers) >= 2, proc.communicate()
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted; nothing was written" in stderr, stderr
    assert "Traceback" not in stderr
    assert not out.exists() and not leftovers(out.parent)
    deadline = time.time() + 20  # multiprocessing's resource trackers end once their processes have
    while time.time() < deadline and [pid for pid in workers if Path(f"/proc/{pid}").exists()]:
        time.sleep(0.2)
    alive = [pid for pid in workers if Path(f"/proc/{pid}").exists()]
    assert not alive, [Path(f"/proc/{pid}/cmdline").read_bytes() for pid in alive]


def test_known_distance_names_photos_by_their_file_names_and_a_wrong_one_is_refused_at_once(tmp_path, rooftop):
    folder = tmp_path / "photos"
    folder.mkdir()
    for k, n in enumerate(STRETCH[:4]):
        shutil.copy(rooftop / "images" / n, folder / (f"IMG ({k}).png" if k < 2 else n))
    cfg = LabelConfig(known_distance=("IMG (0).png", STRETCH[2], 2.5))
    assert known_frames_named_as_in_the_dataset(cfg, folder, None).known_distance == ("IMG_(0).png", STRETCH[2], 2.5)
    out = tmp_path / "datasets" / "photos"
    t0 = time.monotonic()
    with pytest.raises(LabelError, match=r"IMG \(9\).png is not a photo of"):
        label(folder, out, replace(cfg, known_distance=("IMG (9).png", STRETCH[2], 2.5)))
    assert time.monotonic() - t0 < 5 and not out.parent.exists()  # refused before anything was made


def test_video_of_one_repeated_frame_is_refused(tmp_path, rooftop, capsys, make_video):
    rgb = cv2.cvtColor(cv2.imread(str(rooftop / "images" / "frame_00050.png")), cv2.COLOR_BGR2RGB)
    video = make_video(tmp_path / "still.mp4", [rgb] * 30, fps=10)
    out = tmp_path / "datasets" / "still"
    assert run_main(main, [str(video), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "same image" in err and err.count("\n") == 1
    assert not out.exists() and not leftovers(out.parent)


def test_unrelated_images_are_refused(tmp_path, sevenscenes, capsys):
    folder = tmp_path / "unrelated"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i, src in enumerate(sorted(sevenscenes.glob("seq-*/frame-*.color.jpg"))[::3]):
        cv2.imwrite(str(folder / f"a{i}.png"), cv2.resize(cv2.imread(str(src)), (320, 240)))
    for i in range(3):  # and some noise
        cv2.imwrite(str(folder / f"n{i}.png"), rng.integers(0, 255, (240, 320, 3), dtype=np.uint8))
    out = tmp_path / "datasets" / "unrelated"
    assert run_main(main, [str(folder), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "structure from motion" in err
    assert not out.exists() and not leftovers(out.parent)


def test_a_folder_of_photos_of_two_sizes_is_refused_naming_the_first_odd_one(tmp_path, rooftop, capsys):
    """Photos undistorted one by one (a reference's copies: 741-750 px wide) are not one camera's: refused
    at once, naming the photo and what to label instead, nothing written."""
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(4):
        rgb = cv2.imread(str(rooftop / "images" / f"frame_{i + 1:05d}.png"))
        cv2.imwrite(str(folder / f"{i}.png"), rgb if i != 2 else cv2.resize(rgb, (478, 270)))
    out = tmp_path / "datasets" / "photos"
    assert run_main(main, [str(folder), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "2.png is 478x270" in err and "as the camera took them" in err
    assert err.count("\n") == 1 and not out.exists() and not leftovers(out.parent)


def test_existing_output_is_not_overwritten(tmp_path, rooftop):
    out = tmp_path / "exists"
    out.mkdir()
    with pytest.raises(LabelError, match="already exists"):
        label(rooftop / "images", out)


# ----------------------------------------------------------------------------- look-alikes
@pytest.fixture(scope="module")
def orbit_video(tmp_path_factory):
    """8 s around a four-fold symmetric object on a repeated floor (reloc/synthetic/orbit.py), 320x240:
    at 2 Hz its 16 keyframes are 22.5° apart, and views 90° apart match better than neighbours."""
    from reloc.synthetic import orbit as synth_orbit

    path = tmp_path_factory.mktemp("orbit") / "orbit.mp4"
    truth = synth_orbit.write_orbit_video(path, 240, size=(320, 240))
    return path, truth


def test_an_orbit_of_a_symmetric_object_is_refused_naming_the_folded_steps(orbit_video, tmp_path):
    """Keyframes only (no densification): structure from motion folds the orbit (written anyway with
    --allow-inconsistent, the poses are off by up to half the extent and 98°). reloc.label refuses: it lists
    the steps between consecutive frames that break a hand-held camera's bounds (each one beyond its stated
    bound, at least one of them a turn), says how to go on, and writes nothing. How far the fold turns
    depends on the CPU's last bits, which SfM amplifies on this scene: a quarter turn (87-106°) on an
    AVX-512 Xeon with its own and with AVX2 kernels, 25-70° on CI's machine; so the size is not asserted."""
    import re

    video, _ = orbit_video
    shutil.copy(video, tmp_path / "orbit.mp4")
    out = tmp_path / "orbit"
    with pytest.raises(LabelError) as refused:
        label(tmp_path / "orbit.mp4", out, LabelConfig(densify_rounds=0, sfm=SfmOptions(threads=1)))
    header, *lines = str(refused.value).splitlines()
    n_steps = int(re.fullmatch(r".*orbit\.mp4: the trajectory has (\d+) step\(s\) between consecutive frames "
                               r"that a hand-held camera cannot make:", header)[1])
    assert lines[-1].startswith("nothing was written") and "--allow-inconsistent" in lines[-1]
    steps = lines[:-1]
    if n_steps > 20:  # the first 20 are listed
        assert steps.pop() == f"  ... and {n_steps - 20} more"
    assert n_steps >= 1 and len(steps) == min(n_steps, 20), steps
    turns = []
    for step in steps:
        m = re.fullmatch(r"  frame_(\d{6})\.jpg -> frame_(\d{6})\.jpg: (.+)", step)
        assert m and int(m[1]) < int(m[2]) < 240, step  # two frames of the video, in time order
        for reason in m[3].split(" and "):
            angle = re.fullmatch(r"[a-z' ,()]+ (\d+)° \(bound (\d+)°\)", reason)
            moved = re.fullmatch(r"moves ([\d.e+-]+) \(bound ([\d.e+-]+)\)", reason)
            assert angle or moved, reason
            value, bound = (angle or moved).groups()
            assert float(value) > float(bound), step
            if angle:
                turns.append(float(value))
    assert turns, steps  # the fold shows as a turn no hand-held camera makes between two frames
    assert not out.exists() and not leftovers(tmp_path)


def test_the_folded_stretches_of_the_orbit_are_labelled_once_densified(orbit_video, tmp_path):
    """The same video with the defaults: the stretches around the folded steps get frames from the middle
    of each gap (matched neighbours there are 11° apart, not 22.5°), and the whole orbit comes out right.
    Measured on an AMD EPYC with seeds 0, 1, 2 (other seeds stand in for other CPUs' last bits): 28, 25 and
    26 frames, all registered and consistent, centre RMSE 0.09, 0.70 and 0.63 % of the extent, rotation
    median 0.15, 0.62 and 0.35°."""
    video, truth = orbit_video
    out = tmp_path / "orbit"
    report = label(video, out, LabelConfig(sfm=SfmOptions(threads=1)))
    densified = report["checks"]["densified"]
    assert densified and densified[0]["frames_added"] > 0 and densified[0]["stretches"][0]["why"]
    assert report["frames"] > 16 and report["registered"] >= 0.95 * report["frames"]
    assert report["checks"]["consistent"]
    ours = {f.name: f.pose for f in open_dataset(out, "all").frames}
    names = sorted(ours)
    index = [int(Path(n).stem.split("_")[1]) for n in names]
    A, B = np.array([ours[n].position for n in names]), np.array([truth[i].position for i in index])
    sim = umeyama_sim3(A, B)
    extent = np.ptp(B, axis=0).max()
    err = np.linalg.norm(sim.apply_points(A) - B, axis=1)
    assert np.sqrt((err**2).mean()) < 0.015 * extent, (err, extent)
    rotation = [rotation_error_deg(sim.apply_pose(ours[n]), truth[i]) for n, i in zip(names, index)]
    assert np.median(rotation) < 1.0
    train, test = (out / "train.txt").read_text().split(), (out / "test.txt").read_text().split()
    assert sorted(train + test) == names
