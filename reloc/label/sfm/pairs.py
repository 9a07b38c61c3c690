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
