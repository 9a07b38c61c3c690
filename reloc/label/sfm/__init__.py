"""pycolmap wrappers for labelling (pycolmap itself is loaded by reloc.colmap), one module a stage (as hloc's): every function takes explicit options
and a thread count so that ``reloc.label`` stays in control of the CPU; all state lives in one COLMAP
database file; poses leave as :class:`reloc.geometry.Pose`.

    images ──extract.extract_features──► database (keypoints, descriptors, one camera per sequence)
           ──pairs.sequential_pairs──► match.match_pairs ──► verified two-view geometries of neighbours
           ──retrieval.retrieval_pairs──► loop closures, pairs between a second video and the first, by
               a bag of the scene's own visual words (no download) ──► match.match_pairs
           ──mapping.reconstruct──► largest pycolmap.Reconstruction (global mapping)
           ──mapping.register_missing / register_images──► the same model with more images

Known-pose triangulation and localisation against a map (the stream's) are ``reloc.stream.map_store`` and
``reloc.stream.refine``, on OpenCV features.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from reloc.errors import RelocError


class SfmError(RelocError):
    """Structure from motion could not produce a usable model; the message says why."""


@dataclass
class SfmOptions:
    # One thread by default: with two, features and matching ran faster but under a loaded CPU the
    # same input gave poses ~1e-3 units apart (the suite's small walk, docs/experiments.md); labelling
    # must give the same dataset twice. --threads 2 trades that for speed.
    threads: int = 1
    # features and matching run in this many processes of `threads` each (0: one per core), with the same
    # result for any number (reloc.label.sfm.workers)
    workers: int = 0
    max_image_size: int = 1600  # SIFT runs on images downscaled to this longest side
    max_num_features: int = 8192
    # SIFT's default DoG threshold (0.0067) keeps too few low-contrast near-field features at video
    # resolution; with only far-field matches the translations are unobservable and models break up
    # (rooftop, 480x270: default -> broken model; 0.002 -> correct up to ~1.4 % of the extent).
    peak_threshold: float = 0.002
    camera_model: str = "SIMPLE_RADIAL"  # f, cx, cy, k: enough for phone and action cameras at low res
    camera_params: str = ""  # known intrinsics, e.g. "419,240,135,0" (comma separated, camera_model order)
    overlap: int = 10  # each frame is matched with the next `overlap` frames of its sequence
    quadratic_overlap: bool = True  # ...and with the frames 2, 4, 8, ... 2^overlap further on
    loop_period: int = 5  # every loop_period-th frame looks for loop closures by retrieval...
    loop_candidates: int = 10  # ...and is matched with this many most similar far-away frames
    vocabulary_words: int = 1024  # size of the scene's own visual vocabulary
    min_num_matches: int = 15  # verified inliers for a pair to count
    reregister_min_inliers: int = 15  # PnP inliers to re-register a frame next to registered ones
    seed: int = 0  # fixes RANSAC and the mapper's choices, so reruns give the same model


def chunks(items: Sequence, size: int) -> Iterable[Sequence]:
    for i in range(0, len(items), size):
        yield items[i:i + size]
