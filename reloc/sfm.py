"""pycolmap wrappers: SIFT features, video-friendly pairs, global mapping, registering more images.

Data flow (all state lives in one COLMAP database file):

    images ──extract_features──► database (keypoints, descriptors, one camera per sequence)
           ──sequential_pairs──► match_pairs ──► verified two-view geometries of video neighbours
           ──build_vocabulary──► visual words of the scene's own descriptors (no download needed)
           ──match_by_retrieval──► loop closures, and pairs between a second video and the first
           ──reconstruct──► largest pycolmap.Reconstruction
           ──register_images──► the same model with more images (poses of the first ones fixed)

Every function takes explicit options and a thread count so that callers (``reloc.label`` and the SIFT
peer of ``reloc.robust``) stay in control of the CPU. Poses leave this module as :class:`reloc.geometry.Pose`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from reloc.geometry import Pose, pose_from_world_to_camera


class SfmError(RuntimeError):
    """Structure from motion could not produce a usable model; the message says why."""


@dataclass
class SfmOptions:
    threads: int = 2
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


# ----------------------------------------------------------------------------- small helpers
def chunks(items: Sequence, size: int) -> Iterable[Sequence]:
    for i in range(0, len(items), size):
        yield items[i:i + size]


def _pycolmap():
    # OpenCV must be loaded before pycolmap: pycolmap's wheel carries its own zlib, and when it is loaded
    # first, cv2.imwrite of a PNG aborts the process (double free in deflateEnd; pycolmap 4.2.1).
    import cv2  # noqa: F401
    import pycolmap

    return pycolmap


def set_colmap_logging(verbose: bool) -> None:
    """COLMAP logs every image at INFO level and Ceres warns of every rejected solver step; keep errors
    only unless ``verbose`` (the report says what registered and why the rest did not)."""
    pycolmap = _pycolmap()
    pycolmap.logging.minloglevel = pycolmap.logging.INFO if verbose else pycolmap.logging.ERROR


def reset_random_state(seed: int) -> None:
    """Seed COLMAP's process-wide random generator (and C's rand). The options' own seeds do not reach
    every draw: without this, a second label() call in one process continues the first call's random
    sequence and gives another model (32 rooftop frames: centres 0.088 units apart; reseeded: identical)."""
    _pycolmap().set_random_seed(seed)


def image_ids_by_name(database: Path) -> dict[str, int]:
    pycolmap = _pycolmap()
    with pycolmap.Database.open(str(database)) as db:
        return {im.name: im.image_id for im in db.read_all_images()}


def camera_pose(image) -> Pose:
    """A registered pycolmap image -> camera-to-world Pose (OpenCV axes, like COLMAP's)."""
    m = image.cam_from_world().matrix()
    return pose_from_world_to_camera(m[:, :3], m[:, 3])


def camera_poses(rec) -> dict[str, Pose]:
    """Name -> Pose of every registered image of a reconstruction."""
    return {im.name: camera_pose(im) for im in rec.images.values() if im.has_pose}


# ----------------------------------------------------------------------------- features
def extract_features(database: Path, image_dir: Path, names: Sequence[str], opts: SfmOptions,
                     progress: Callable[[int], None] | None = None) -> int:
    """SIFT for ``names`` (paths relative to ``image_dir``), all sharing ONE new camera: call it once per
    video. The images are entered first, in the given order, so that their ids do not depend on which
    extraction thread finishes first (with two threads they did, and every later stage gave another
    model). Runs in chunks so that ``progress(n_done_in_chunk)`` can drive a progress bar.
    Returns the camera id."""
    pycolmap = _pycolmap()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = opts.camera_model
    if opts.camera_params:
        reader.camera_params = opts.camera_params
    pycolmap.Database.open(str(database)).close()  # import_images wants an existing database
    pycolmap.import_images(str(database), str(image_dir), camera_mode=pycolmap.CameraMode.SINGLE,
                           image_names=list(names), options=reader)
    with pycolmap.Database.open(str(database)) as db:
        images = [db.read_image_with_name(n) for n in names]
    if unread := [n for n, image in zip(names, images) if image is None]:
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
    return images[0].camera_id


def keypoint_counts(database: Path) -> dict[str, int]:
    pycolmap = _pycolmap()
    with pycolmap.Database.open(str(database)) as db:
        return {im.name: db.num_keypoints_for_image(im.image_id) for im in db.read_all_images()}


# ----------------------------------------------------------------------------- retrieval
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


# ----------------------------------------------------------------------------- pairs and matching
def sequential_pairs(names: Sequence[str], overlap: int, quadratic: bool = True) -> list[tuple[str, str]]:
    """Video neighbours: frame i with i+1..i+overlap, and (quadratic) with i+2^j for j < overlap."""
    steps = set(range(1, overlap + 1))
    if quadratic:
        steps |= {2**j for j in range(overlap)}
    return [(names[i], names[i + s]) for i in range(len(names)) for s in sorted(steps) if i + s < len(names)]


def unique_pairs(pairs: Iterable[tuple[str, str]]) -> list[tuple[str, str]]:
    seen, out = set(), []
    for a, b in pairs:
        key = (a, b) if a < b else (b, a)
        if a != b and key not in seen:
            seen.add(key)
            out.append(key)
    return out


def _matching_options(opts: SfmOptions):
    pycolmap = _pycolmap()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = opts.threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.min_num_inliers = opts.min_num_matches
    verification.ransac.random_seed = opts.seed
    return matching, verification


def match_pairs(database: Path, pairs: Sequence[tuple[str, str]], work_dir: Path, opts: SfmOptions,
                progress: Callable[[int], None] | None = None) -> None:
    """SIFT matching + geometric verification of the given pairs, in chunks (for ``progress``)."""
    pycolmap = _pycolmap()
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


def verified_pair_counts(database: Path, min_inliers: int) -> dict[str, int]:
    """Name -> number of verified pairs with at least ``min_inliers`` inliers."""
    pycolmap = _pycolmap()
    with pycolmap.Database.open(str(database)) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, inliers = db.read_two_view_geometry_num_inliers()
    counts = dict.fromkeys(names.values(), 0)
    for pair_id, n in zip(pair_ids, inliers):
        if n >= min_inliers:
            for image_id in pycolmap.pair_id_to_image_pair(pair_id):
                counts[names[image_id]] += 1
    return counts


def num_verified_pairs(database: Path, min_inliers: int) -> int:
    pycolmap = _pycolmap()
    with pycolmap.Database.open(str(database)) as db:
        _, inliers = db.read_two_view_geometry_num_inliers()
    return int(sum(n >= min_inliers for n in inliers))


# ----------------------------------------------------------------------------- mapping
def _shared_options(options, opts: SfmOptions, names: Sequence[str] | None):
    """What the incremental (registration) and the global (mapping) pipeline options have in common."""
    options.num_threads = opts.threads
    options.random_seed = opts.seed
    options.min_num_matches = opts.min_num_matches
    if names:
        options.image_names = list(names)
    return options


def _pipeline_options(opts: SfmOptions, names: Sequence[str] | None):
    options = _shared_options(_pycolmap().IncrementalPipelineOptions(), opts, names)
    options.mapper.num_threads = opts.threads  # as in _global_options: the stages' own seeds and threads
    options.mapper.random_seed = options.triangulation.random_seed = opts.seed
    # COLMAP 4's fallback registers frames from 2D-2D geometry alone; on low-parallax video it let
    # badly scaled poses into the model, so every frame here must see triangulated points.
    options.structure_less_registration_fallback = False
    if opts.camera_params:  # known intrinsics stay as given
        options.ba_refine_focal_length = False
        options.ba_refine_extra_params = False
    return options


def _global_options(opts: SfmOptions, names: Sequence[str] | None):
    options = _shared_options(_pycolmap().GlobalPipelineOptions(), opts, names)
    # the top-level seed and thread count do not reach the stages' own options (pycolmap 4.2: all -1,
    # i.e. a random seed and every core); set each so that reruns make the same choices
    mapper = options.mapper
    mapper.num_threads = opts.threads
    for stage in (mapper, mapper.rotation_averaging, mapper.global_positioning, mapper.retriangulation):
        stage.random_seed = opts.seed
    options.mapper.global_positioning.use_gpu = False  # CPU build: skip the fallback warnings
    options.mapper.bundle_adjustment.ceres.use_gpu = False
    if opts.camera_params:  # known intrinsics stay as given
        options.mapper.bundle_adjustment.refine_focal_length = False
        options.mapper.bundle_adjustment.refine_extra_params = False
    return options


def calibrate_focal_lengths(database: Path, opts: SfmOptions) -> None:
    """Estimate each camera's focal length from the fundamental matrices of its verified pairs (COLMAP's
    view-graph calibrator) and upgrade the pairs to calibrated geometry. Global mapping needs a good focal
    prior; the default guess (1.2 x the image size) broke the rooftop model (RMSE 26 % of the extent),
    the calibrated one (412 px, true 419) did not."""
    pycolmap = _pycolmap()
    options = pycolmap.ViewGraphCalibrationOptions()
    options.random_seed = opts.seed
    if not pycolmap.calibrate_view_graph(str(database), options):
        raise SfmError("the focal length could not be estimated from the frame pairs (too few verified "
                       "pairs); give the intrinsics with --camera-params")


def copy_cameras_to_database(model, database: Path) -> None:
    """Write the model's (bundle-adjusted) cameras into the database as focal-length priors for a
    second mapping pass."""
    pycolmap = _pycolmap()
    with pycolmap.Database.open(str(database)) as db:
        for camera in model.cameras.values():
            camera.has_prior_focal_length = True
            db.update_camera(camera)


def reconstruct(database: Path, image_dir: Path, out_dir: Path, opts: SfmOptions,
                names: Sequence[str] | None = None, progress: Callable[[int], None] | None = None,
                calibrate: bool = True):
    """Map ``names`` (default: every image of the database) by global SfM (GLOMAP: rotation averaging,
    then all positions at once; COLMAP's incremental mapper let wrong registrations grow into broken
    rooftop models, 81 % registered at 29 % of the extent: docs/experiments.md). Returns ``(largest,
    models)``: the reconstruction with most registered images and all models found, largest first.
    ``calibrate``: estimate the focal length from the view graph first (unknown intrinsics). Raises
    SfmError when no model could be started."""
    pycolmap = _pycolmap()
    out_dir.mkdir(parents=True, exist_ok=True)
    if calibrate and not opts.camera_params:
        calibrate_focal_lengths(database, opts)
    models = pycolmap.global_mapping(str(database), str(image_dir), str(out_dir),
                                     options=_global_options(opts, names))
    if progress and models:
        progress(max(r.num_reg_images() for r in models.values()))
    if not models:
        raise SfmError("no initial image pair could be reconstructed (too little overlap or parallax "
                       "between the frames, or too few features)")
    ranked = sorted(models.values(), key=lambda r: r.num_reg_images(), reverse=True)
    return ranked[0], ranked


def register_images(database: Path, image_dir: Path, model, new_names: Sequence[str], work_dir: Path,
                    opts: SfmOptions, progress: Callable[[int], None] | None = None):
    """Register ``new_names`` (images of the database) into ``model`` with the model's existing poses held
    fixed, so they stay the ground truth frame of the first sequence. Images that cannot be registered
    are left out; no other database image is added. Returns the extended reconstruction."""
    pycolmap = _pycolmap()
    input_dir, out_dir = Path(work_dir) / "register_in", Path(work_dir) / "register_out"
    input_dir.mkdir(parents=True, exist_ok=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    model.write(str(input_dir))
    registered = [im.name for im in model.images.values() if im.has_pose]
    options = _pipeline_options(opts, registered + list(new_names))
    options.fix_existing_frames = True
    options.multiple_models = False  # grow the given model only
    callback = (lambda: progress(1)) if progress else None
    models = pycolmap.incremental_mapping(str(database), str(image_dir), str(out_dir), options=options,
                                          input_path=str(input_dir), next_image_callback=callback)
    if not models:
        return model
    return max(models.values(), key=lambda r: r.num_reg_images())


def register_missing(database: Path, model, names_in_order: Sequence[str], opts: SfmOptions,
                     progress: Callable[[int], None] | None = None, reach: int = 2,
                     max_sweeps: int = 3) -> list[str]:
    """Register the frames of one video that ``model`` lacks, growing from their registered neighbours
    (at most ``reach`` frames away) backwards and forwards by PnP on the model's points, triangulating
    each new frame's points for the next; then retriangulate and bundle-adjust everything. This recovers
    frames that global mapping left out or that :func:`reject_jumps` removed (rooftop: the first 18
    stairs frames see too few 3D points until their neighbours' points are triangulated). Modifies
    ``model`` in place; returns the names added."""
    pycolmap = _pycolmap()
    ids = {im.name: im.image_id for im in model.images.values()}
    order = [n for n in names_in_order if n in ids]
    position = {n: k for k, n in enumerate(order)}
    missing = [n for n in order if not model.images[ids[n]].has_pose]
    if not missing:
        return []
    with pycolmap.Database.open(str(database)) as db:
        cache_options = pycolmap.DatabaseCacheOptions()
        cache_options.min_num_matches = opts.min_num_matches
        cache = pycolmap.DatabaseCache.create(db, cache_options)
    mapper = pycolmap.IncrementalMapper(cache)
    mapper.begin_reconstruction(model)
    options = pycolmap.IncrementalMapperOptions()
    options.num_threads, options.random_seed = opts.threads, opts.seed
    options.abs_pose_min_num_inliers = opts.reregister_min_inliers
    known = bool(opts.camera_params)
    options.abs_pose_refine_focal_length = options.abs_pose_refine_extra_params = not known
    triangulation = pycolmap.IncrementalTriangulatorOptions()
    for image in list(model.images.values()):  # more points for the missing frames to see
        if image.has_pose:
            mapper.triangulate_image(triangulation, image.image_id)

    def registered(k: int) -> bool:
        return 0 <= k < len(order) and model.images[ids[order[k]]].has_pose

    added: list[str] = []
    for _ in range(max_sweeps):
        before = len(added)
        for name in list(reversed(missing)) + missing:  # backwards from later frames, then forwards
            k = position[name]
            if registered(k) or not any(registered(k + d) for d in range(-reach, reach + 1) if d):
                continue
            if mapper.register_next_image(options, ids[name]):
                mapper.triangulate_image(triangulation, ids[name])
                added.append(name)
                if progress:
                    progress(1)
        if len(added) == before:
            break
    if added:
        bundle = pycolmap.BundleAdjustmentOptions()
        bundle.refine_principal_point = False
        bundle.refine_focal_length = bundle.refine_extra_params = not known
        mapper.complete_and_merge_tracks(triangulation)
        mapper.retriangulate(triangulation)
        mapper.iterative_global_refinement(5, 0.0005, options, bundle, triangulation, False)
    mapper.end_reconstruction(False)
    return added


def reconstruction_stats(rec) -> dict:
    return {
        "registered_images": rec.num_reg_images(),
        "points3D": rec.num_points3D(),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "mean_track_length": float(rec.compute_mean_track_length()),
    }


def unregistered_reasons(database: Path, names: Sequence[str], model, other_models: Sequence,
                         opts: SfmOptions, min_features: int = 100) -> dict[str, str]:
    """Why each of ``names`` is not in ``model``: the first cause that applies, in pipeline order."""
    registered = {im.name for im in model.images.values() if im.has_pose}
    elsewhere = {im.name: len(r.images) for r in other_models if r is not model
                 for im in r.images.values() if im.has_pose}
    features, pairs = keypoint_counts(database), verified_pair_counts(database, opts.min_num_matches)
    reasons = {}
    for name in names:
        if name in registered:
            continue
        if features.get(name, 0) < min_features:
            reasons[name] = f"too few SIFT features ({features.get(name, 0)}): blurred, dark or textureless"
        elif pairs.get(name, 0) == 0:
            reasons[name] = "no verified match with any other frame"
        elif name in elsewhere:
            reasons[name] = (f"in a separate, smaller model ({elsewhere[name]} frames) not connected to "
                             "the largest")
        else:
            reasons[name] = "its pose could not be estimated from the 3D points it sees"
    return reasons


# ----------------------------------------------------------------------------- world frame
def up_direction(poses: Sequence[Pose]) -> np.ndarray:
    """World "up" from camera orientations, assuming a camera held without roll: the camera x axes are
    then horizontal, so up is the direction most perpendicular to all of them (smallest eigenvector of
    sum x x^T), signed like the mean camera up (-y in OpenCV axes). Falls back to the mean camera up
    when the x axes barely vary (a camera that never turns leaves that direction undetermined)."""
    R = np.array([p.rotation for p in poses])
    x_axes, up_axes = R[:, :, 0], -R[:, :, 1]
    mean_up = up_axes.mean(0)
    values, vectors = np.linalg.eigh(x_axes.T @ x_axes / len(poses))
    up = vectors[:, 0] if values[1] > 0.05 else mean_up
    up = up / np.linalg.norm(up)
    return up if up @ mean_up >= 0 else -up


def rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` onto unit vector ``b`` (Rodrigues)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-9:  # opposite: turn half way around any axis perpendicular to a
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def transform_model(rec, scale: float, rotation: np.ndarray, translation: np.ndarray) -> None:
    """Apply x -> scale * R x + t to a reconstruction in place (points and camera poses)."""
    pycolmap = _pycolmap()
    rec.transform(pycolmap.Sim3d(float(scale), pycolmap.Rotation3d(np.asarray(rotation, float)),
                                 np.asarray(translation, float)))


def distance(a: Pose, b: Pose) -> float:
    return float(math.dist(a.position, b.position))
