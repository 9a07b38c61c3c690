"""Photos in no order have no neighbours in time to referee their poses (``reloc.label.neighbours``,
``reloc.label.sequence``): a second mapper does. COLMAP's incremental mapper maps the same matches beside
global mapping (on the other core); photos the two place far apart, after the similarity that brings
the models together on the photos they agree on, are dropped with the reason, since nothing says which
of the two is right.

A held-out room of photo bursts (docs/labelling.md) showed why: global mapping registered all 170 photos
with no check failing, one burst of 46 misplaced by 22 % of the extent; the incremental mapper on the
same matches placed that burst within 1 % and disagreed with global mapping on a fifth of the photos.
Where the two agree and the second holds more photos, ``reloc.label.pipeline`` keeps the second.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from reloc.geometry import Pose, rotation_error_deg, umeyama_sim3

# Photos farther apart than this, in % of the extent (the largest side of the box around the model's
# camera centres), or turned more than DISPUTE_DEG, are disputed. desk_bottle's two models (101 photos)
# agree within 0.6 % / 0.3° (median 0.13 %); the labelling's own bound on a frame is 2 % of the extent.
DISPUTE_PCT = 5.0
DISPUTE_DEG = 5.0
# The second model must hold at least this share of the first's photos for a verdict (on rings it often
# breaks into small pieces or finds no initial pair: then there is no second opinion)
MIN_SHARED = 0.5
ROBUST_ROUNDS = 5  # the similarity is fitted again on the photos within 3x the median distance


def agreeing_similarity(ours: np.ndarray, other: np.ndarray):
    """The similarity taking ``other`` camera centres onto ``ours``, fitted on the photos the two agree on
    (iteratively: those within 3x the median distance), and each photo's distance after it."""
    keep = np.ones(len(ours), bool)
    for _ in range(ROBUST_ROUNDS):
        sim = umeyama_sim3(other[keep], ours[keep])
        distance = np.linalg.norm(sim.apply_points(other) - ours, axis=1)
        keep = distance <= 3 * np.median(distance)
        if keep.sum() < 3:
            break
    return sim, distance


def disputed(ours: Mapping[str, Pose], other: Mapping[str, Pose]) -> dict[str, tuple[float, float]] | None:
    """{photo: (% of the extent, degrees) between its two poses} for the photos the models place apart
    (beyond ``DISPUTE_PCT`` or ``DISPUTE_DEG``); None where the second model shares too few photos to judge."""
    shared = sorted(set(ours) & set(other))
    if len(shared) < max(3, MIN_SHARED * len(ours)):
        return None
    a = np.array([ours[n].position for n in shared])
    extent = float(np.ptp(np.array([p.position for p in ours.values()]), axis=0).max())
    sim, distance = agreeing_similarity(a, np.array([other[n].position for n in shared]))
    pct = 100 * distance / max(extent, 1e-12)
    turn = [rotation_error_deg(sim.apply_pose(other[n]), ours[n]) for n in shared]
    return {n: (round(float(p), 2), round(float(t), 2)) for n, p, t in zip(shared, pct, turn)
            if p > DISPUTE_PCT or t > DISPUTE_DEG}
