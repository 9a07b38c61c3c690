"""Stage 2b: loop closures by image retrieval on a visual vocabulary of the scene itself."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from reloc.sfm import SfmOptions, _pycolmap, chunks
from reloc.sfm.match import _matching_options


def build_vocabulary(database: Path, path: Path, opts: SfmOptions, sample: int = 100_000) -> Path:
    """A visual-word vocabulary trained on the scene's own SIFT descriptors, written to ``path`` in
    COLMAP's format. COLMAP's pretrained vocabulary trees are a download; for loop closures within one
    place a small vocabulary of the place itself retrieves just as well."""
    pycolmap = _pycolmap()
    with pycolmap.Database.open(str(database)) as db:
        per_image = [db.read_descriptors(im.image_id).to_float().data
                     for im in db.read_all_images() if db.num_keypoints_for_image(im.image_id)]
    stacked = np.concatenate(per_image)
    # about 8 words per image (a few hundred images: the full vocabulary), 100 descriptors per word
    words = int(min(opts.vocabulary_words, max(64, 8 * len(per_image))))
    rng = np.random.default_rng(opts.seed)
    take = min(sample, 100 * words, len(stacked))
    training = np.ascontiguousarray(stacked[rng.choice(len(stacked), take, replace=False)])
    index = pycolmap.VisualIndex.create(128, 64)
    build = pycolmap.VisualIndex.BuildOptions()
    build.num_visual_words = words
    build.num_iterations, build.num_threads = 20, opts.threads
    index.build(build, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, training))
    index.write(str(path))
    return Path(path)


def match_by_retrieval(database: Path, vocabulary: Path, query_names: Sequence[str], num_images: int,
                       work_dir: Path, opts: SfmOptions,
                       progress: Callable[[int], None] | None = None) -> None:
    """Match every query image with the ``num_images`` database images most similar to it (COLMAP's
    vocabulary-tree matcher); pairs matched before are skipped. Used for loop closures and to tie a
    second video to the first. (pycolmap 4.2's VisualIndex.query returns no scores, so retrieval and
    matching go through COLMAP together.)"""
    pycolmap = _pycolmap()
    matching, verification = _matching_options(opts)
    queries_file = Path(work_dir) / "queries.txt"
    for chunk in chunks(list(query_names), 50):  # COLMAP indexes the database once per call
        queries_file.write_text("".join(f"{n}\n" for n in chunk))
        pairing = pycolmap.VocabTreePairingOptions()
        pairing.vocab_tree_path, pairing.match_list_path = str(vocabulary), str(queries_file)
        pairing.num_images, pairing.num_threads = num_images, opts.threads
        pycolmap.match_vocabtree(str(database), matching_options=matching, pairing_options=pairing,
                                 verification_options=verification, device=pycolmap.Device.cpu)
        if progress:
            progress(len(chunk))
    queries_file.unlink(missing_ok=True)
