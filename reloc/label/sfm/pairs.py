"""Stage 2a: which frames of a video to match with which (its neighbours in time)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence


def sequential_pairs(names: Sequence[str], overlap: int, quadratic: bool = True) -> list[tuple[str, str]]:
    """Video neighbours: frame i with i+1..i+overlap, and (quadratic) with i+2^j for j < overlap."""
    steps = set(range(1, overlap + 1))
    if quadratic:
        steps |= {2**j for j in range(overlap)}
    return [(names[i], names[i + s]) for i in range(len(names)) for s in sorted(steps) if i + s < len(names)]


def unique_pairs(pairs: Iterable[tuple[str, str]]) -> list[tuple[str, str]]:
    seen, out = set(), []
    for a, b in pairs:
        key = (a, b) if a < b else (b, a)
        if a != b and key not in seen:
            seen.add(key)
            out.append(key)
    return out


# a folder of at most this many photos is matched pair by pair: a ring's far stretches then meet directly
# (the Middlebury temple ring, 47 photos: one model at 0.15 % of the extent instead of two pieces joined at
# 0.48 %). 1,225 pairs at most, 2.5x the sequential pairs of 50 photos; fox's 67 photos at 1280 px would
# take 2,211 pairs, ~12 min of matching on two cores against 4 min now. A video's frames never are
EXHAUSTIVE_MAX_PHOTOS = 50


def photo_pairs(names: Sequence[str], overlap: int, quadratic: bool = True) -> tuple[list[tuple[str, str]], bool]:
    """The pairs to match in a folder of photos, and whether they are every pair (then no loop closures
    are needed): every pair up to EXHAUSTIVE_MAX_PHOTOS photos, else the sequential pairs."""
    n = len(names)
    if n <= EXHAUSTIVE_MAX_PHOTOS:
        return [(names[i], names[j]) for i in range(n) for j in range(i + 1, n)], True
    return sequential_pairs(names, overlap, quadratic), False
