"""Stage 2b: which far-apart frames to match (loop closures, a second video tied to the first), by image
retrieval on a bag of visual words of the scene itself (Sivic & Zisserman, ICCV 2003).

    database descriptors ─► RootSIFT ─► k-means vocabulary (a seeded sample) ─► tf-idf word histogram per
    image ─► cosine similarity ─► each query's most similar images ─► pairs for match.match_pairs

Done here in numpy, not by COLMAP's vocabulary-tree matcher: with AVX2 kernels that matcher chose a pair
differently from run to run (178 or 179 pairs for the same 32 frames, in one process and across
processes; docs/experiments.md), and every later stage then gave another model. Here the vocabulary
comes from a fixed seed, similarities are rounded before ranking and ties go to the earlier image, so a
run's pairs depend on its descriptors alone. COLMAP's pretrained vocabularies are a download; within one
place a small vocabulary of the place itself retrieves as well.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from reloc.colmap import load_pycolmap
from reloc.label.sfm import SfmOptions

DESCRIPTORS_PER_WORD = 100  # k-means sample: this many descriptors per visual word
KMEANS_ITERATIONS = 10
CHUNK = 65536  # descriptors quantised at a time (bounds the distance matrix to CHUNK x words floats)


def rootsift(descriptors: np.ndarray) -> np.ndarray:
    """Hellinger-normalised SIFT (Arandjelović & Zisserman, CVPR 2012): better for retrieval than L2."""
    x = descriptors.astype(np.float32)
    return np.sqrt(x / np.maximum(x.sum(axis=1, keepdims=True), 1e-12))


def read_descriptors(database: Path) -> dict[str, np.ndarray]:
    """Image name -> its RootSIFT descriptors, for every image with features, in the database's order."""
    pycolmap = load_pycolmap()
    with pycolmap.Database.open(str(database)) as db:
        return {im.name: rootsift(np.asarray(db.read_descriptors(im.image_id).data))
                for im in db.read_all_images() if db.num_keypoints_for_image(im.image_id)}


def nearest_word(x: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Index of the nearest centre of each row of ``x`` (ties: the lower index)."""
    sq = (centres * centres).sum(axis=1)
    return np.concatenate([np.argmin(sq - 2.0 * x[i:i + CHUNK] @ centres.T, axis=1)
                           for i in range(0, len(x), CHUNK)]) if len(x) else np.zeros(0, int)


def build_vocabulary(descriptors: Sequence[np.ndarray], words: int, seed: int) -> np.ndarray:
    """``words`` centres by Lloyd's k-means on a seeded sample of about DESCRIPTORS_PER_WORD descriptors per
    word, drawn evenly from every image (an empty word keeps its centre)."""
    rng = np.random.default_rng(seed)
    per_image = max(1, -(-DESCRIPTORS_PER_WORD * words // len(descriptors)))
    sample = np.concatenate([d[np.sort(rng.choice(len(d), min(per_image, len(d)), replace=False))]
                             for d in descriptors])
    words = min(words, len(sample))
    centres = sample[np.sort(rng.choice(len(sample), words, replace=False))].copy()
    for _ in range(KMEANS_ITERATIONS):
        labels = nearest_word(sample, centres)
        counts = np.bincount(labels, minlength=words)
        order = np.argsort(labels, kind="stable")  # each word's descriptors together, in sample order
        starts = np.r_[0, np.cumsum(counts)[:-1]]
        filled = counts > 0
        sums = np.add.reduceat(sample[order].astype(np.float64), starts[filled], axis=0)
        centres[filled] = (sums / counts[filled, None]).astype(np.float32)
    return centres


def bags_of_words(descriptors: Sequence[np.ndarray], centres: np.ndarray) -> np.ndarray:
    """Images x words: tf-idf weighted word histograms, each of unit length."""
    counts = np.stack([np.bincount(nearest_word(d, centres), minlength=len(centres)) for d in descriptors])
    idf = np.log(len(counts) / np.maximum((counts > 0).sum(axis=0), 1))
    tf_idf = counts / np.maximum(counts.sum(axis=1, keepdims=True), 1) * idf
    return tf_idf / np.maximum(np.linalg.norm(tf_idf, axis=1, keepdims=True), 1e-12)


def retrieval_pairs(database: Path, query_names: Sequence[str], num_images: int,
                    opts: SfmOptions) -> list[tuple[str, str]]:
    """Each query with its ``num_images`` most similar images of the database (itself excluded)."""
    descriptors = read_descriptors(database)
    names = list(descriptors)
    # about 8 words per image (a few hundred images: the full vocabulary)
    words = int(min(opts.vocabulary_words, max(64, 8 * len(names))))
    centres = build_vocabulary(list(descriptors.values()), words, opts.seed)
    bags = bags_of_words(list(descriptors.values()), centres)
    index = {n: k for k, n in enumerate(names)}
    pairs = []
    for query in query_names:
        if query not in index:
            continue
        similarity = np.round(bags @ bags[index[query]], 6)  # last-bit differences cannot reorder
        similarity[index[query]] = -np.inf
        ranked = np.lexsort((np.arange(len(names)), -similarity))  # most similar first, then lower index
        pairs += [(query, names[k]) for k in ranked[:num_images]]
    return pairs
