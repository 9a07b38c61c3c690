"""Copies of a COLMAP database with some image pairs' verified geometry removed: what ``reloc.label``
maps when the time order says a pair's matches are wrong (``reloc.label.neighbours``); or with every
verified pair, for registering photos."""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path

from reloc.colmap import load_pycolmap


def chain_database(database: Path, path: Path, order: Sequence[str], window: int) -> Path:
    """A copy of ``database`` that keeps only the verified pairs of frames at most ``window`` apart in
    ``order``: what the video's neighbours alone say. Mapping it gives the chain model."""
    shutil.copy(database, path)
    position = {n: k for k, n in enumerate(order)}
    pycolmap = load_pycolmap()
    with pycolmap.Database.open(str(path)) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, _ = db.read_two_view_geometry_num_inliers()
        for pair_id in pair_ids:
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            if abs(position.get(names[a], -10**9) - position.get(names[b], 10**9)) > window:
                db.delete_two_view_geometry(a, b)
    return Path(path)


def with_every_verified_pair(database: Path, path: Path, min_inliers: int) -> Path:
    """A copy of ``database`` in which the pairs that the view-graph calibration marked degenerate (no
    calibrated relative pose) but that hold ``min_inliers`` verified matches count again. Registration by
    PnP needs correspondences, not a relative pose; COLMAP's correspondence graph skips degenerate pairs,
    and the Middlebury temple ring's photos 40 and 41 (1,194 matches with photo 6, taken from the same
    place on another turn of the ring) then saw no point at all."""
    shutil.copy(database, path)
    pycolmap = load_pycolmap()
    with pycolmap.Database.open(str(path)) as db:
        pair_ids, geometries = db.read_two_view_geometries()
        for pair_id, geometry in zip(pair_ids, geometries):
            degenerate = geometry.config == pycolmap.TwoViewGeometryConfiguration.DEGENERATE
            if degenerate and len(geometry.inlier_matches) >= min_inliers:
                geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
                db.update_two_view_geometry(*pycolmap.pair_id_to_image_pair(pair_id), geometry)
    return Path(path)


def without_pairs(database: Path, path: Path, pairs: Sequence[tuple[str, str]]) -> Path:
    """A copy of ``database`` without the two-view geometries of ``pairs`` (image names)."""
    shutil.copy(database, path)
    delete_pairs(path, pairs)
    return Path(path)


def delete_pairs(database: Path, pairs: Sequence[tuple[str, str]]) -> None:
    """Delete the two-view geometries of ``pairs`` (image names) from ``database``: mapping then ignores
    their matches."""
    with load_pycolmap().Database.open(str(database)) as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        for a, b in pairs:
            if db.exists_two_view_geometry(ids[a], ids[b]):
                db.delete_two_view_geometry(ids[a], ids[b])
