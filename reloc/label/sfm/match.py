"""Stage 3: SIFT matching and geometric verification of image pairs."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from reloc.colmap import load_pycolmap
from reloc.label.sfm import SfmOptions, chunks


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
    """SIFT matching + geometric verification of the given pairs, in chunks (for ``progress``)."""
    pycolmap = load_pycolmap()
    matching, verification = _matching_options(opts)
    pairs_file = Path(work_dir) / "pairs.txt"
    for chunk in chunks(list(pairs), 64):
        pairs_file.write_text("".join(f"{a} {b}\n" for a, b in chunk))
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(pairs_file)
        pycolmap.match_image_pairs(str(database), matching_options=matching, pairing_options=pairing,
                                   verification_options=verification, device=pycolmap.Device.cpu)
        if progress:
            progress(len(chunk))
    pairs_file.unlink(missing_ok=True)


def verified_name_pairs(database: Path, min_inliers: int) -> list[tuple[str, str]]:
    """The image names of every verified pair with at least ``min_inliers`` inliers."""
    pycolmap = load_pycolmap()
    with pycolmap.Database.open(str(database)) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, inliers = db.read_two_view_geometry_num_inliers()
    return [tuple(names[i] for i in pycolmap.pair_id_to_image_pair(pair_id))
            for pair_id, n in zip(pair_ids, inliers) if n >= min_inliers]
