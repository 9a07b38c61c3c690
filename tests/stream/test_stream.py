import threading
import time
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from reloc.geometry import Pose, pose_from_tum, pose_to_tum, rotvec_to_quat
from reloc.posenet.predict import Prediction
from reloc.stream.loop import StreamLoop
from reloc.stream.prefetch import Prefetcher
from reloc.stream.sources import (
    DEFAULT_IMAGE_FPS,
    FrameNeeds,
    SourceError,
    VideoSource,
    open_source,
    sequence_indices,
)
from reloc.stream.summary import accuracy, segments, step_deviation
from reloc.stream.timing import StageTimer
from reloc.stream.tum import WithGroundTruth, read_tum, write_tum
from tests.inputs import frame_image


def write_images(folder: Path, numbers, ext=".png") -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in numbers:
        p = folder / f"frame_{i:05d}{ext}"
        cv2.imwrite(str(p), frame_image(i))
        paths.append(p)
    return paths


# ----------------------------------------------------------------------------- sources
def test_image_folder_indices_from_file_numbers_and_every_max_frames(tmp_path):
    write_images(tmp_path / "imgs", [1, 2, 3, 10, 11, 12])
    src = open_source(str(tmp_path / "imgs"))
    frames = list(src)
    assert [f.index for f in frames] == [1, 2, 3, 10, 11, 12]
    assert frames[3].time_s == pytest.approx(10 / DEFAULT_IMAGE_FPS)
    assert frames[0].rgb.shape == (48, 64, 3) and frames[0].truth is None
    assert [f.index for f in open_source(str(tmp_path / "imgs"), every=2, max_frames=2)] == [1, 3]
    assert [f.name for f in open_source(str(tmp_path / "imgs" / "frame_0001*.png"))] == [
        "frame_00010.png", "frame_00011.png", "frame_00012.png"]
    assert sequence_indices(["b.png", "a.png"]) == [0, 1]  # no numbers: the plain order


def test_dataset_split_source_has_ground_truth(rooftop):
    src = open_source(f"{rooftop}:test", max_frames=12)
    assert src.has_truth and src.intrinsics is not None and src.length == 12
    frames = list(src)
    assert [f.index for f in frames][:11] == list(range(31, 41)) + [71]  # the gap after frame 40
    assert all(isinstance(f.truth, Pose) for f in frames)


def test_corrupt_image_mid_stream_is_reported_not_fatal(tmp_path):
    write_images(tmp_path, [1, 2, 3])
    (tmp_path / "frame_00002.png").write_bytes(b"not a png at all")
    frames = list(open_source(str(tmp_path)))
    assert [f.rgb is None for f in frames] == [False, True, False]
    assert "frame_00002.png" in frames[1].error


def test_video_source_frames_and_timestamps(tmp_path, make_video):
    src = open_source(str(make_video(tmp_path / "v.mp4", 12)))
    assert isinstance(src, VideoSource) and src.fps == pytest.approx(10)
    frames = list(src)
    assert [f.index for f in frames] == list(range(12))
    assert [f.time_s for f in frames] == pytest.approx([i / 10 for i in range(12)])
    assert np.abs(frames[3].rgb.astype(int) - frame_image(3)).mean() < 8  # lossy, but the right frame
    src.close()
    assert [f.index for f in open_source(str(tmp_path / "v.mp4"), every=5)] == [0, 5, 10]


def test_video_frames_come_as_small_as_every_stage_needs(tmp_path, make_video):
    """A frame larger than every stage needs is shrunk while it is decoded, keeping its aspect: here the
    recording's long side (40) binds; PoseNet's short side or the refiner's width bind where larger."""
    path = make_video(tmp_path / "v.mp4", 3, size=(128, 96))
    assert FrameNeeds(width=32, long_side=40, short_side=20).size_for(128, 96) == (40, 30)
    assert FrameNeeds(width=32, long_side=40, short_side=36).size_for(128, 96) == (48, 36)
    assert FrameNeeds(width=64, long_side=40, short_side=20).size_for(128, 96) == (64, 48)
    assert FrameNeeds(width=200).size_for(128, 96) is None  # never enlarged
    src = VideoSource(path)
    src.decode_within(FrameNeeds(width=32, long_side=40, short_side=20))
    small = [f.rgb for f in src]
    full = [f.rgb for f in VideoSource(path)]
    assert small[0].shape == (30, 40, 3) and full[0].shape == (96, 128, 3)
    shrunk = cv2.resize(full[1], (40, 30), interpolation=cv2.INTER_AREA).astype(int)
    assert np.abs(small[1].astype(int) - shrunk).mean() < 3  # the same picture, area-filtered


def test_corrupt_video_packet_is_skipped_and_the_stream_goes_on(tmp_path, make_video):
    path = make_video(tmp_path / "v.avi", 10, codec="mjpeg")
    with av.open(str(path)) as c:
        packets = [(p.pos, p.size) for p in c.demux(video=0) if p.size]
    data = bytearray(path.read_bytes())
    pos, size = packets[5]
    data[pos + 2:pos + size - 2] = bytes(size - 4)  # wipe frame 5's JPEG data
    path.write_bytes(bytes(data))
    frames = list(open_source(str(path)))
    assert len(frames) == 10
    assert [f.index for f in frames if f.rgb is None] == [5]
    assert "cannot be decoded" in frames[5].error


def test_bad_sources_raise_one_clear_error(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "junk.mp4").write_bytes(bytes(1000))
    for spec, message in [("missing.mp4", "not found"), ("empty", "no image files"), ("junk.mp4", "cannot open"),
                          ("nothing*.png", "no image files match"), ("nowhere:test", "not found")]:
        with pytest.raises(SourceError, match=message):
            open_source(str(tmp_path / spec))
    with pytest.raises(SourceError, match="cannot open camera 99"):
        open_source(None, camera=99)


def test_truncated_video_is_a_clear_error(tmp_path, make_video):
    path = make_video(tmp_path / "v.mp4", 30)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(SourceError, match="cannot open"):
        open_source(str(path))


def test_folder_that_is_a_dataset_gets_a_hint(rooftop):
    with pytest.raises(SourceError, match=":test"):
        open_source(str(rooftop))


# ----------------------------------------------------------------------------- plumbing
def test_prefetcher_keeps_order_reads_ahead_and_passes_errors_on():
    assert list(Prefetcher(range(50), depth=3)) == list(range(50))

    def broken():
        yield 1
        raise RuntimeError("decoder died")

    with pytest.raises(RuntimeError, match="decoder died"):
        list(Prefetcher(broken()))

    produced = []

    def slow_consumer_source():
        for i in range(100):
            produced.append(i)
            yield i

    p = Prefetcher(slow_consumer_source(), depth=2)
    time.sleep(0.2)
    assert len(produced) <= 4  # bounded read-ahead
    p.close()
    assert not any(t.name == "reloc-source" and t.is_alive() for t in threading.enumerate())


def test_stage_timer_percentiles():
    t = StageTimer()
    for ms in range(1, 101):
        t.add("model", float(ms))
        t.add("total", 2.0 * ms)
        t.next_frame()
    pct = t.percentiles()
    assert list(pct) == ["model", "total"]
    assert pct["model"]["p50"] == pytest.approx(50.5) and pct["model"]["p95"] == pytest.approx(95.05)


def test_tum_round_trip_and_ground_truth_matching(tmp_path, make_video):
    poses = [Pose([i, 0.5 * i, 1.0], rotvec_to_quat([0.0, 0.1 * i, 0.0])) for i in range(5)]
    p = write_tum(tmp_path / "t.txt", [i / 10 for i in range(5)], poses)
    times, back = read_tum(p)
    assert times == pytest.approx([0, 0.1, 0.2, 0.3, 0.4])
    for a, b in zip(poses, back):
        assert np.allclose(a.position, b.position) and abs(abs(a.quaternion @ b.quaternion) - 1) < 1e-9
    row = pose_to_tum(poses[3])
    assert np.allclose(pose_from_tum(row).quaternion, poses[3].quaternion)

    video = make_video(tmp_path / "v.mp4", 8)
    frames = list(WithGroundTruth(open_source(str(video)), times, back))
    assert [f.truth is not None for f in frames] == [True] * 5 + [False] * 3
    assert np.allclose(frames[2].truth.position, poses[2].position)

    (tmp_path / "bad.txt").write_text("0.0 1 2 3\n")
    with pytest.raises(SourceError, match="bad.txt:1"):
        read_tum(tmp_path / "bad.txt")


def test_jitter_is_the_deviation_of_steps_within_segments():
    truth = [Pose([i, 0, 0], [1, 0, 0, 0]) for i in range(4)]
    shifted = [Pose(p.position + [0, 3, 0], p.quaternion) for p in truth]  # constant bias: no jitter
    assert np.allclose(step_deviation([shifted], [truth]), 0)
    wobbly = [Pose(p.position + [0, 0.1 * (-1) ** i, 0], p.quaternion) for i, p in enumerate(truth)]
    assert np.allclose(step_deviation([wobbly], [truth]), 0.2)
    assert len(step_deviation([truth[:2], truth[2:]], [truth[:2], truth[2:]])) == 2  # no step across the gap


# ----------------------------------------------------------------------------- the loop
class FakePredictor:
    """Stands in for reloc.posenet.predict.Predictor: position = mean brightness, so the output is checkable."""

    def warm_up(self):
        pass

    def predict_center(self, images):
        return [Prediction(Pose(np.array([rgb.mean(), 0.0, 0.0]), np.array([1.0, 0, 0, 0])), np.zeros(4),
                           timings={"preprocess": 0.1, "model": 0.2}) for rgb in images]


def test_loop_skips_bad_frames_breaks_segments_at_gaps_and_times_stages(tmp_path):
    write_images(tmp_path, [1, 2, 3, 4, 20, 21, 22])
    (tmp_path / "frame_00003.png").write_bytes(b"garbage")
    result = StreamLoop(FakePredictor()).run(open_source(str(tmp_path)))
    assert [r.index for r in result.records] == [1, 2, 4, 20, 21, 22]
    assert len(result.dropped) == 1 and "frame 3" in result.dropped[0]
    assert [len(s) for s in segments(result.records)] == [3, 3]  # 4 -> 20 is a gap; 2 -> 4 is not
    assert result.records[0].raw.position[0] == pytest.approx(frame_image(1).mean())
    assert set(result.timer.percentiles()) == {"decode", "preprocess", "model", "record", "total"}
    acc = accuracy(result.records)
    assert acc["position_median_raw"] is None and acc["position_median_filtered"] is None


def test_ctrl_c_mid_stream_ends_the_loop_cleanly(tmp_path):
    write_images(tmp_path, range(1, 11))

    class Interrupting(FakePredictor):
        calls = 0

        def predict_center(self, images):
            Interrupting.calls += 1
            if Interrupting.calls == 4:
                raise KeyboardInterrupt
            return super().predict_center(images)

    result = StreamLoop(Interrupting()).run(open_source(str(tmp_path)))
    assert result.interrupted and len(result.records) == 3
