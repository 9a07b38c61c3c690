"""Stage 3: SIFT matching and geometric verification of image pairs."""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from reloc.colmap import load_pycolmap
from reloc.label.sfm import SfmError, SfmOptions, chunks
from reloc.label.sfm.workers import run_chunks, worker_count


def _matching_options(opts: SfmOptions):
    pycolmap = load_pycolmap()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = opts.threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.min_num_inliers = opts.min_num_matches
    verification.ransac.random_seed = opts.seed
    verification.detect_watermark = False  # mark_overlays instead
    return matching, verification


# Each chunk of pairs is one COLMAP call, which builds a search index for every image the call touches;
# a frame's pairs reach 10 neighbours and 16-256 frames on, so a chunk of 64 touched 31 images on average.
# The rooftop walk's 3,979 pairs, one process (AMD EPYC): 203 s of CPU in chunks of 64, 157 s in eight,
# 137 s in one call, every match and geometry the same (docs/experiments.md). Eight chunks still move the
# progress bar and leave the two workers one short last chunk each.
MATCH_CHUNKS = 8
MIN_CHUNK_PAIRS = 64


def match_pairs(database: Path, pairs: Sequence[tuple[str, str]], work_dir: Path, opts: SfmOptions,
                progress: Callable[[int], None] | None = None) -> None:
    """SIFT matching + geometric verification of the given pairs, in MATCH_CHUNKS chunks (of at least
    MIN_CHUNK_PAIRS), on ``opts.workers`` processes (``reloc.label.sfm.workers``: the same matches for any
    number)."""
    pairs = list(pairs)
    spaced = next((name for pair in pairs for name in pair if re.search(r"\s", name)), None)
    if spaced is not None:  # COLMAP would cut it in two and drop the pair with a log line only
        raise SfmError(f"image name {spaced!r} holds white space, which COLMAP's pair list cannot hold "
                       "(reloc.label renames such photos: keyframes.dataset_names)")
    groups = list(chunks(pairs, max(MIN_CHUNK_PAIRS, -(-len(pairs) // MATCH_CHUNKS))))
    run_chunks(_match, groups, database, Path(work_dir) / "match_workers", worker_count(opts.workers, len(groups)),
               _copy_matches, (Path(work_dir), opts), progress)


def _match(database: Path, pairs: Sequence[tuple[str, str]], work_dir: Path, opts: SfmOptions) -> None:
    pycolmap = load_pycolmap()
    matching, verification = _matching_options(opts)
    pairs_file = Path(work_dir) / f"pairs_{os.getpid()}.txt"
    pairs_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(pairs_file)
    pycolmap.match_image_pairs(str(database), matching_options=matching, pairing_options=pairing,
                               verification_options=verification, device=pycolmap.Device.cpu)
    pairs_file.unlink(missing_ok=True)
    mark_overlays(database, pairs)


# COLMAP's watermark test (most of a pair's inliers near the border, all moved by one translation) also
# flags a camera panning across a far skyline: 50 of the rooftop walk's 2,836 pairs, among them the only
# links of its first stairs to the rest (frames 16-18 with 19), which global mapping then placed at 0.73x
# the walk's scale (1.31 % RMSE; 0.71 % without the test). An overlay burned into a video (a logo, a
# timestamp) does not move at all: that is what is flagged here, with COLMAP's border and ratio. No pair
# of the rooftop walk, the rooftop video or the development captures has more than 40 % of such inliers.
OVERLAY_BORDER = 0.1  # of the image diagonal
OVERLAY_RATIO = 0.7  # of the pair's inliers
OVERLAY_STILL_PX = 1.0


def overlay_fraction(xy_a: np.ndarray, xy_b: np.ndarray, size_a: tuple[int, int], size_b: tuple[int, int]) -> float:
    """The fraction of a pair's matched pixels (``xy_a[k]`` with ``xy_b[k]``) that stay still within the
    border of both images (``size``: w, h)."""
    def near_border(xy, size):
        w, h = size
        b = OVERLAY_BORDER * np.hypot(w, h)
        return (xy[:, 0] < b) | (xy[:, 1] < b) | (xy[:, 0] > w - b) | (xy[:, 1] > h - b)

    still = np.linalg.norm(xy_a - xy_b, axis=1) < OVERLAY_STILL_PX
    return float(np.mean(still & near_border(xy_a, size_a) & near_border(xy_b, size_b))) if len(xy_a) else 0.0


def mark_overlays(database: Path, pairs: Sequence[tuple[str, str]]) -> None:
    """Mark each verified pair of ``pairs`` whose inliers are mostly an overlay (``overlay_fraction``) as
    a watermark, which mapping ignores."""
    pycolmap = load_pycolmap()
    watermark = pycolmap.TwoViewGeometryConfiguration.WATERMARK
    with pycolmap.Database.open(str(database)) as db:
        images = {im.name: im for im in db.read_all_images()}
        seen: dict[int, tuple[np.ndarray, tuple[int, int]]] = {}  # a frame is in many pairs of a chunk

        def keypoints_and_size(image) -> tuple[np.ndarray, tuple[int, int]]:
            if image.image_id not in seen:
                camera = db.read_camera(image.camera_id)
                seen[image.image_id] = db.read_keypoints(image.image_id)[:, :2], (camera.width, camera.height)
            return seen[image.image_id]

        for a, b in pairs:
            ia, ib = images[a], images[b]
            if not db.exists_two_view_geometry(ia.image_id, ib.image_id):
                continue
            geometry = db.read_two_view_geometry(ia.image_id, ib.image_id)
            m = np.asarray(geometry.inlier_matches)
            if len(m) == 0:
                continue
            (xy_a, size_a), (xy_b, size_b) = keypoints_and_size(ia), keypoints_and_size(ib)
            if overlay_fraction(xy_a[m[:, 0]], xy_b[m[:, 1]], size_a, size_b) >= OVERLAY_RATIO:
                geometry.config = watermark
                db.update_two_view_geometry(ia.image_id, ib.image_id, geometry)


def _copy_matches(source, target, pairs: Sequence[tuple[str, str]]) -> None:
    for a, b in pairs:
        ia, ib = (source.read_image_with_name(n).image_id for n in (a, b))
        if source.exists_matches(ia, ib) and not target.exists_matches(ia, ib):
            target.write_matches(ia, ib, source.read_matches(ia, ib))
        if source.exists_two_view_geometry(ia, ib) and not target.exists_two_view_geometry(ia, ib):
            target.write_two_view_geometry(ia, ib, source.read_two_view_geometry(ia, ib))


def verified_name_pairs(database: Path, min_inliers: int) -> list[tuple[str, str]]:
    """The image names of every verified pair with at least ``min_inliers`` inliers."""
    pycolmap = load_pycolmap()
    with pycolmap.Database.open(str(database)) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, inliers = db.read_two_view_geometry_num_inliers()
    return [tuple(names[i] for i in pycolmap.pair_id_to_image_pair(pair_id))
            for pair_id, n in zip(pair_ids, inliers) if n >= min_inliers]
