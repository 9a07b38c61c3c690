"""Live mode's parts: frames at their own times, the newest only, and a late measurement fused at its time."""

from __future__ import annotations

import time

import numpy as np
import pytest

from reloc.geometry import Pose, rotvec_to_quat
from reloc.stream.pose_filter import FilterConfig, MeasurementNoise, PoseFilter, ReplayingFilter
from reloc.stream.prefetch import NewestOnly
from reloc.stream.sources import SourceFrame, paced


def arriving(n: int, every_s: float):
    """0, 1, ..., n - 1, one every ``every_s`` seconds (a source at its own pace)."""
    for i in range(n):
        time.sleep(every_s)
        yield i


def test_a_consumer_slower_than_the_source_gets_the_newest_items_and_the_rest_are_counted():
    newest = NewestOnly(arriving(30, 0.002))
    taken = []
    for item in newest:
        taken.append(item)
        time.sleep(0.012)  # six items arrive while one is processed
    newest.close()
    assert taken == sorted(taken) and taken[-1] == 29  # in order, and the last one is never lost
    assert sorted(taken + newest.dropped) == list(range(30))  # every item either taken or counted
    assert len(newest.dropped) > 10


def test_a_fast_consumer_loses_nothing():
    newest = NewestOnly(arriving(10, 0.01))
    assert list(newest) == list(range(10)) and newest.dropped == []


def test_an_error_in_the_source_reaches_the_consumer_after_the_frames_before_it():
    def items():
        yield 1
        time.sleep(0.05)
        raise OSError("camera unplugged")

    newest = NewestOnly(items())
    got = []
    with pytest.raises(OSError, match="unplugged"):
        for item in newest:
            got.append(item)
    assert got == [1]


def test_paced_frames_arrive_at_their_own_times():
    frames = [SourceFrame(i, t, f"f{i}", None) for i, t in enumerate((0.0, 0.05, 0.10, 0.30))]
    start = time.perf_counter()
    arrivals = [f.arrival - start for f in paced(frames)]
    assert np.allclose(np.diff(arrivals), [0.05, 0.05, 0.20], atol=0.02)


def _walk(n: int, seed: int = 0) -> tuple[list[Pose], list[Pose]]:
    """A camera moving along x and turning slowly, and noisy measurements of it (PoseNet-like)."""
    rng = np.random.default_rng(seed)
    truth = [Pose(np.array([0.05 * k, 0.0, 0.0]), rotvec_to_quat(np.array([0.0, 0.01 * k, 0.0]))) for k in range(n)]
    noisy = [Pose(p.position + rng.normal(0, 0.3, 3), rotvec_to_quat(np.array([0.0, 0.01 * k, 0.0])
                                                                     + rng.normal(0, 0.1, 3)))
             for k, p in enumerate(truth)]
    return truth, noisy


def test_a_late_map_answer_gives_the_pose_it_would_have_given_in_time():
    """The map's answer for frame 4 arrives at frame 8: fused at frame 4's time, the filter ends where a
    filter that had it at frame 4 ends (and closer to the truth than without it)."""
    truth, noisy = _walk(10)
    times = [k / 30 for k in range(10)]
    fix, fix_noise = truth[4], MeasurementNoise(np.eye(3) * 1e-4, 0.05, trusted=True)

    in_time = PoseFilter(FilterConfig())
    for k in range(10):
        out_in_time = in_time.step(fix if k == 4 else noisy[k], times[k], fix_noise if k == 4 else None)

    late = ReplayingFilter(PoseFilter(FilterConfig()))
    for k in range(9):
        late.step(noisy[k], times[k])
    late.late(fix, times[4], fix_noise)
    out_late = late.step(noisy[9], times[9])

    never = PoseFilter(FilterConfig())
    for k in range(10):
        out_never = never.step(noisy[k], times[k])

    np.testing.assert_allclose(out_late.pose.position, out_in_time.pose.position, atol=1e-12)
    np.testing.assert_allclose(out_late.pose.quaternion, out_in_time.pose.quaternion, atol=1e-12)
    error = lambda out: np.linalg.norm(out.pose.position - truth[9].position)  # noqa: E731
    assert error(out_late) < error(out_never)


def test_an_answer_older_than_the_history_is_dropped_and_changes_nothing():
    truth, noisy = _walk(8)
    f = ReplayingFilter(PoseFilter(FilterConfig()), horizon=3)
    for k in range(8):
        last = f.step(noisy[k], k / 30)
    assert f.late(truth[2], 2 / 30) is None
    np.testing.assert_array_equal(f.pose().position, last.pose.position)
