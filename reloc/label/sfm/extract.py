"""Stage 1: SIFT keypoints and descriptors into the database."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from reloc.colmap import load_pycolmap
from reloc.label.sfm import SfmError, SfmOptions, chunks


def extract_features(database: Path, image_dir: Path, names: Sequence[str], opts: SfmOptions,
                     progress: Callable[[int], None] | None = None) -> None:
    """SIFT for ``names`` (paths relative to ``image_dir``), all sharing ONE new camera: call it once per
    video. The images are entered first, in the given order, so that their ids do not depend on which
    extraction thread finishes first (with two threads they did, and every later stage gave another
    model). Runs in chunks so that ``progress(n_done_in_chunk)`` can drive a progress bar."""
    pycolmap = load_pycolmap()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = opts.camera_model
    if opts.camera_params:
        reader.camera_params = opts.camera_params
    pycolmap.Database.open(str(database)).close()  # import_images wants an existing database
    pycolmap.import_images(str(database), str(image_dir), camera_mode=pycolmap.CameraMode.SINGLE,
                           image_names=list(names), options=reader)
    with pycolmap.Database.open(str(database)) as db:
        unread = [n for n in names if db.read_image_with_name(n) is None]
    if unread:
        raise SfmError(f"could not read {image_dir / unread[0]}" + (f" and {len(unread) - 1} more"
                                                                   if len(unread) > 1 else ""))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = opts.threads
    extraction.max_image_size = opts.max_image_size
    extraction.sift.max_num_features = opts.max_num_features
    extraction.sift.peak_threshold = opts.peak_threshold
    for chunk in chunks(list(names), 16):
        pycolmap.extract_features(str(database), str(image_dir), image_names=list(chunk),
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  extraction_options=extraction, device=pycolmap.Device.cpu)
        if progress:
            progress(len(chunk))


def keypoint_counts(database: Path) -> dict[str, int]:
    pycolmap = load_pycolmap()
    with pycolmap.Database.open(str(database)) as db:
        return {im.name: db.num_keypoints_for_image(im.image_id) for im in db.read_all_images()}
