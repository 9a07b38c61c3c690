"""The pieces of tracking against the map by projection that need no rendered scene (the tracking itself
is tested with the refiner, on the rendered plane of test_refine.py)."""

from __future__ import annotations

import numpy as np

from reloc.stream.projection import SPREAD_CELL_PX, spread


def test_spread_keeps_every_point_when_there_are_few():
    xy = np.random.default_rng(0).uniform(0, 100, (20, 2))
    np.testing.assert_array_equal(spread(xy, 50), np.arange(20))


def test_spread_takes_one_point_per_cell_before_a_second_from_any():
    """A cluster of 100 points in one cell and 10 points in cells of their own: 15 kept are all 10 lone
    points and 5 of the cluster, not 15 of the cluster (PnP needs points all over the frame)."""
    rng = np.random.default_rng(1)
    cluster = rng.uniform(1, SPREAD_CELL_PX - 1, (100, 2))
    lone = (np.arange(10)[:, None] + 2) * SPREAD_CELL_PX + np.array([[3.0, 5.0]])
    xy = np.r_[cluster, lone]
    kept = spread(xy, 15)
    assert len(kept) == 15 and len(set(kept.tolist())) == 15
    assert set(range(100, 110)) <= set(kept.tolist())
    assert np.all(np.diff(kept) > 0)  # in input order
