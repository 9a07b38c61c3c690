"""Where a test split is a video: frame numbers from frame names, and the runs of consecutive frames
(rooftop's test split is seven stretches of ten frames with gaps between them)."""

from __future__ import annotations

import itertools
import re

import numpy as np


def frame_numbers(names: list[str]) -> np.ndarray:
    """The last integer in each name ("images/frame_00031.png" -> 31), or 0..n-1 when the names do not
    carry distinct increasing numbers."""
    numbers = []
    for name in names:
        found = re.findall(r"\d+", name.rsplit("/", 1)[-1]) or re.findall(r"\d+", name)
        if not found:
            return np.arange(len(names))
        numbers.append(int(found[-1]))
    numbers = np.array(numbers)
    if len(numbers) > 1 and np.any(np.diff(numbers) <= 0):
        return np.arange(len(names))
    return numbers


def stretches(names: list[str]) -> list[slice]:
    """Runs of consecutive frame numbers, as slices of the (sorted) frame list."""
    numbers = frame_numbers(names)
    if len(numbers) == 0:
        return []
    breaks = np.flatnonzero(np.diff(numbers) != 1) + 1
    edges = [0, *breaks.tolist(), len(numbers)]
    return [slice(a, b) for a, b in itertools.pairwise(edges)]
