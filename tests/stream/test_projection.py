"""The pieces of tracking against the map by projection that need no rendered scene (the tracking itself
is tested with the refiner, on the rendered plane of test_refine.py)."""

from __future__ import annotations

import cv2
import numpy as np

from reloc.stream.projection import SPREAD_CELL_PX, homography, orb_features, spread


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


def test_orb_homography_recovers_a_known_warp_and_refuses_an_unrelated_image():
    """The homography that seeds Lucas-Kanade without a predicted pose: an image warped by a known
    homography (a 40 px shift, 8 degrees of roll, a little perspective) is matched back within 2 px over
    the frame; noise with no relation to the image gives none."""
    rng = np.random.default_rng(2)
    base = cv2.GaussianBlur((rng.random((270, 480)) * 255).astype(np.uint8), (0, 0), 2.0)
    for _ in range(120):
        x, y = int(rng.integers(0, 480)), int(rng.integers(0, 270))
        cv2.rectangle(base, (x, y), (x + int(rng.integers(5, 30)), y + int(rng.integers(5, 30))),
                      int(rng.integers(0, 255)), -1)
    a = np.deg2rad(8.0)
    truth = np.array([[np.cos(a), -np.sin(a), 40.0], [np.sin(a), np.cos(a), -10.0], [2e-5, 1e-5, 1.0]])
    warped = cv2.warpPerspective(base, truth, (480, 270))
    found = homography(orb_features(base), orb_features(warped))
    assert found is not None
    grid = np.array([[x, y] for x in (120, 240, 360) for y in (90, 180)], np.float64).reshape(-1, 1, 2)
    error = cv2.perspectiveTransform(grid, found) - cv2.perspectiveTransform(grid, truth)
    assert np.max(np.linalg.norm(error.reshape(-1, 2), axis=1)) < 2.0
    unrelated = (np.random.default_rng(3).random((270, 480)) * 255).astype(np.uint8)
    assert homography(orb_features(base), orb_features(unrelated)) is None
