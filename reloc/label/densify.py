"""Where a video's labelling fails, take more of its frames: a stretch with a step a hand-held camera cannot
make, or with frames left unregistered, gets the sharpest frame from the middle of each gap between its
keyframes, and is mapped again (``reloc.label``). The frames it needs are usually in the file already:
at 2 Hz a 30 fps video keeps one frame in 15, and a fast turn that breaks the chain of matches between
two keyframes is a gentle one between frames a few apart.

    steps left, frames missing ──troubled_stretches──► stretches (rows of the keyframe order, and why)
        ──frame_ranges_between──► video frame ranges, one per gap wider than a frame ──► their sharpest
        frames are added (``reloc.label.keyframes.sharpest_in_ranges``), matched to their neighbours,
        and the whole video is mapped again; at most ``LabelConfig.densify_rounds`` times

Times are kept in keyframe periods (``times``): an added frame lies between its two neighbours in
proportion to its frame number, so the checks of ``reloc.label.sequence`` bound its steps by the time
they take, not by their count.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from reloc.label.sequence import Step

# each gap between two keyframes is split in its middle half (the sharpest frame there is added): a
# frame close to a keyframe would add little that the keyframe does not already see
MIDDLE = 0.25


@dataclass
class Stretch:
    """Rows ``first``..``last`` (inclusive) of the keyframe order, and why they need more frames."""

    first: int
    last: int
    why: str


def frame_number(name: str) -> int:
    """A video keyframe's frame number, from the name ``reloc.label`` gives it (``frame_000123.jpg``)."""
    return int(re.search(r"frame_(\d+)", name).group(1))


def troubled_stretches(order: Sequence[str], registered: set[str], steps: Sequence[Step]) -> list[Stretch]:
    """The stretches around each implausible step and each run of unregistered frames, one keyframe wider
    on either side (the frame before a bad step may be the misplaced one), overlapping ones merged."""
    row = {n: k for k, n in enumerate(order)}
    found = [Stretch(row[s.first] - 1, row[s.second] + 1, s.describe()) for s in steps
             if s.first in row and s.second in row]
    k = 0
    while k < len(order):
        if order[k] in registered:
            k += 1
            continue
        end = k
        while end + 1 < len(order) and order[end + 1] not in registered:
            end += 1
        found.append(Stretch(k - 1, end + 1, f"{end - k + 1} frame(s) not registered"))
        k = end + 1
    merged: list[Stretch] = []
    for s in sorted(found, key=lambda s: s.first):
        s = Stretch(max(0, s.first), min(len(order) - 1, s.last), s.why)
        if merged and s.first <= merged[-1].last:
            last = merged[-1]
            merged[-1] = Stretch(last.first, max(last.last, s.last), f"{last.why}; {s.why}")
        else:
            merged.append(s)
    return merged


def frame_ranges_between(order: Sequence[str], stretch: Stretch) -> list[tuple[int, int]]:
    """For each gap of more than one video frame between consecutive keyframes of the stretch, the video
    frames of its middle half (inclusive): where the sharpest one is taken from. Empty when the stretch
    holds every frame already."""
    ranges = []
    for a, b in zip(order[stretch.first:stretch.last], order[stretch.first + 1:stretch.last + 1]):
        fa, fb = frame_number(a), frame_number(b)
        if fb - fa < 2:
            continue
        margin = max(1, round(MIDDLE * (fb - fa)))
        ranges.append((fa + margin, fb - margin) if fb - margin >= fa + margin else (fa + 1, fb - 1))
    return ranges


def time_between(order: Sequence[str], times: Mapping[str, float], frame: int) -> float:
    """The time (keyframe periods) of a new frame, in proportion between the keyframes around it."""
    numbers = [frame_number(n) for n in order]
    k = next(i for i, f in enumerate(numbers) if f > frame)
    fa, fb = numbers[k - 1], numbers[k]
    ta, tb = times[order[k - 1]], times[order[k]]
    return ta + (tb - ta) * (frame - fa) / (fb - fa)
