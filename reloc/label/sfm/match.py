"""Stage 3: SIFT matching and geometric verification of image pairs."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

from reloc.colmap import load_pycolmap
from reloc.label.sfm import SfmOptions, chunks
from reloc.label.sfm.workers import run_chunks, worker_count


def _matching_options(opts: SfmOptions):
    pycolmap = load_pycolmap()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = opts.threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.min_num_inliers = opts.min_num_matches
    verification.ransac.random_seed = opts.seed
    return matching, verification


def match_pairs(database: Path, pairs: Sequence[tuple[str, str]], work_dir: Path, opts: SfmOptions,
                progress: Callable[[int], None] | None = None) -> None:
    """SIFT matching + geometric verification of the given pairs, in chunks of 64 (for ``progress``), on
    ``opts.workers`` processes (``reloc.label.sfm.workers``: the same matches for any number)."""
    groups = list(chunks(list(pairs), 64))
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
