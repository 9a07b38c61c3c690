"""Stage 1: SIFT keypoints and descriptors into the database."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from reloc.colmap import load_pycolmap
from reloc.label.sfm import SfmError, SfmOptions, chunks
from reloc.label.sfm.workers import run_chunks, worker_count


def extract_features(database: Path, image_dir: Path, names: Sequence[str], opts: SfmOptions,
                     progress: Callable[[int], None] | None = None, camera_id: int | None = None) -> None:
    """SIFT for ``names`` (paths relative to ``image_dir``), all sharing ONE new camera (call it once per
    video), or the database's camera ``camera_id`` (more frames of a video already there). The images are
    entered first, in the given order, so that their ids do not depend on which extraction thread
    finishes first (with two threads they did, and every later stage gave another
    model). Runs in chunks of 16 images (``progress(n_done_in_chunk)`` drives a progress bar), on
    ``opts.workers`` processes (``reloc.label.sfm.workers``: the same features for any number)."""
    pycolmap = load_pycolmap()
    reader = _reader_options(opts, camera_id)
    pycolmap.Database.open(str(database)).close()  # import_images wants an existing database
    pycolmap.import_images(str(database), str(image_dir), camera_mode=pycolmap.CameraMode.SINGLE,
                           image_names=list(names), options=reader)
    with pycolmap.Database.open(str(database)) as db:
        unread = [n for n in names if db.read_image_with_name(n) is None]
    if unread:
        raise SfmError(f"could not read {image_dir / unread[0]}" + (f" and {len(unread) - 1} more"
                                                                   if len(unread) > 1 else ""))
    groups = list(chunks(list(names), 16))
    run_chunks(_extract, groups, database, Path(database).parent / "feature_workers",
               worker_count(opts.workers, len(groups)), _copy_features, (Path(image_dir), opts, camera_id),
               progress)


def _reader_options(opts: SfmOptions, camera_id: int | None):
    reader = load_pycolmap().ImageReaderOptions()
    reader.camera_model = opts.camera_model
    if camera_id is not None:
        reader.existing_camera_id = camera_id
    if opts.camera_params:
        reader.camera_params = opts.camera_params
    return reader


def _extract(database: Path, names: Sequence[str], image_dir: Path, opts: SfmOptions,
             camera_id: int | None) -> None:
    pycolmap = load_pycolmap()
    reader = _reader_options(opts, camera_id)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = opts.threads
    extraction.max_image_size = opts.max_image_size
    extraction.sift.max_num_features = opts.max_num_features
    extraction.sift.peak_threshold = opts.peak_threshold
    pycolmap.extract_features(str(database), str(image_dir), image_names=list(names),
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)


def _copy_features(source, target, names: Sequence[str]) -> None:
    for name in names:
        image_id = source.read_image_with_name(name).image_id
        target.write_keypoints(image_id, source.read_keypoints(image_id))
        target.write_descriptors(image_id, source.read_descriptors(image_id))


def keypoint_counts(database: Path) -> dict[str, int]:
    pycolmap = load_pycolmap()
    with pycolmap.Database.open(str(database)) as db:
        return {im.name: db.num_keypoints_for_image(im.image_id) for im in db.read_all_images()}


def camera_of(database: Path, name: str) -> int:
    """The camera id of image ``name`` in the database."""
    with load_pycolmap().Database.open(str(database)) as db:
        return db.read_image_with_name(name).camera_id
