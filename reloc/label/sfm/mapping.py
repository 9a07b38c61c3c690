"""Stage 4: global mapping, registering more frames into a model, and why frames stayed out."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from reloc.colmap import TO_OPENCV, load_pycolmap, observed_point_ids, reset_random_state
from reloc.label.sfm import SfmError, SfmOptions
from reloc.label.sfm.database import with_every_verified_pair
from reloc.label.sfm.extract import keypoint_counts
from reloc.label.sfm.match import verified_name_pairs

# Mapping, registration and bundle adjustment run on one thread whatever SfmOptions.threads says: with two,
# Ceres and GLOMAP split their sums across threads as the threads come free, and the small rooftop walk of
# the tests came out as another model on each of five runs in one process (docs/experiments.md).
MAPPING_THREADS = 1


def _shared_options(options, opts: SfmOptions, names: Sequence[str] | None):
    """What the incremental (registration) and the global (mapping) pipeline options have in common."""
    options.num_threads = MAPPING_THREADS
    options.random_seed = opts.seed
    options.min_num_matches = opts.min_num_matches
    if names:
        options.image_names = list(names)
    return options


def _pipeline_options(opts: SfmOptions, names: Sequence[str] | None):
    options = _shared_options(load_pycolmap().IncrementalPipelineOptions(), opts, names)
    options.mapper.num_threads = MAPPING_THREADS  # as in _global_options: the stages' own seeds and threads
    options.mapper.random_seed = options.triangulation.random_seed = opts.seed
    # COLMAP 4's fallback registers frames from 2D-2D geometry alone; on low-parallax video it let
    # badly scaled poses into the model, so every frame here must see triangulated points.
    options.structure_less_registration_fallback = False
    if opts.camera_params:  # known intrinsics stay as given
        options.ba_refine_focal_length = False
        options.ba_refine_extra_params = False
    return options


def _global_options(opts: SfmOptions, names: Sequence[str] | None):
    options = _shared_options(load_pycolmap().GlobalPipelineOptions(), opts, names)
    # the top-level seed and thread count do not reach the stages' own options (pycolmap 4.2: all -1,
    # i.e. a random seed and every core); set each so that reruns make the same choices
    mapper = options.mapper
    mapper.num_threads = mapper.bundle_adjustment.ceres.solver_options.num_threads = MAPPING_THREADS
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
    pycolmap = load_pycolmap()
    options = pycolmap.ViewGraphCalibrationOptions()
    options.random_seed = opts.seed
    if not pycolmap.calibrate_view_graph(str(database), options):
        raise SfmError("the focal length could not be estimated from the frame pairs (too few verified "
                       "pairs); give the intrinsics with --camera-params")


def reconstruct(database: Path, image_dir: Path, out_dir: Path, opts: SfmOptions,
                names: Sequence[str] | None = None, progress: Callable[[int], None] | None = None,
                calibrate: bool = True):
    """Map ``names`` (default: every image of the database) by global SfM (GLOMAP: rotation averaging,
    then all positions at once; COLMAP's incremental mapper let wrong registrations grow into broken
    rooftop models, 81 % registered at 29 % of the extent: docs/experiments.md). Returns ``(largest,
    models)``: the reconstruction with most registered images and all models found, largest first.
    ``calibrate``: estimate the focal length from the view graph first (unknown intrinsics). Raises
    SfmError when no model could be started."""
    pycolmap = load_pycolmap()
    out_dir.mkdir(parents=True, exist_ok=True)
    reset_random_state(opts.seed)
    if calibrate and not opts.camera_params:
        calibrate_focal_lengths(database, opts)
    models = pycolmap.global_mapping(str(database), str(image_dir), str(out_dir),
                                     options=_global_options(opts, names))
    if not models:
        raise SfmError("no initial image pair could be reconstructed (too little overlap or parallax "
                       "between the frames, or too few features)")
    ranked = sorted(models.values(), key=lambda r: r.num_reg_images(), reverse=True)
    if progress:
        progress(ranked[0].num_reg_images())
    return ranked[0], ranked


def incremental_models(database: Path, image_dir: Path, out_dir: Path, opts: SfmOptions,
                       names: Sequence[str] | None = None) -> list:
    """COLMAP's incremental mapper on ``database``: the models it found, largest first (none where no
    initial pair holds). Photos in no order get it as a second opinion
    (``reloc.label.second_opinion``): it registers by PnP on triangulated points, where global mapping
    places every camera at once from the pairs' directions."""
    pycolmap = load_pycolmap()
    out_dir.mkdir(parents=True, exist_ok=True)
    reset_random_state(opts.seed)
    models = pycolmap.incremental_mapping(str(database), str(image_dir), str(out_dir),
                                          options=_pipeline_options(opts, names))
    return sorted(models.values(), key=lambda r: r.num_reg_images(), reverse=True)


def add_unregistered_images(model, database: Path) -> None:
    """Give ``model`` every image of ``database`` it lacks, unregistered, with its keypoints: a model
    written to disk holds its registered images only, and growing or joining frames needs the others
    (global mapping's own models hold them all)."""
    pycolmap = load_pycolmap()
    with pycolmap.Database.open(str(database)) as db:
        for image in db.read_all_images():
            if model.exists_image(image.image_id):
                continue
            if not model.exists_camera(image.camera_id):
                model.add_camera_with_trivial_rig(db.read_camera(image.camera_id))
            keypoints = np.asarray(db.read_keypoints(image.image_id)[:, :2], dtype=np.float64)
            model.add_image_with_trivial_frame(pycolmap.Image(name=image.name, keypoints=keypoints,
                                                              camera_id=image.camera_id, image_id=image.image_id))


# The two focal lengths of the OPENCV lens may differ this much: resized frames' pixels are not square
# (desk_bottle: 813 / 848 px, its reference 813 / 857), but a narrow-angle ring does not fix the two
# apart (the temple rings: 1,279 / 1,533 and 1,180 / 1,534 px, truth 1,520 / 1,526): then one focal length
FOCAL_ASPECT_GAP = 0.10


def refine_lens(model, opts: SfmOptions) -> None:
    """Give each camera of ``model`` the OPENCV lens (two focal lengths, k1, k2, p1, p2; the principal
    point stays at the centre) and bundle-adjust the model with it, in place. Global mapping is steadier
    with SIMPLE_RADIAL's one distortion term, but one term cannot take up a phone lens: on rooftop
    (true k1 0.088, k2 -0.181) the estimated-intrinsics models kept k 0.02 and were bent by ~1.1 % of the
    extent; this pass recovers the lens (k1 0.089, k2 -0.187) and straightens them to 0.74 / 0.68 %
    (folder / video, docs/experiments.md). A camera whose two focal lengths come apart by more than
    ``FOCAL_ASPECT_GAP`` gets RADIAL (one focal length, k1, k2) and a second adjustment instead."""
    pycolmap = load_pycolmap()
    converted = [camera for camera in model.cameras.values() if TO_OPENCV.get(camera.model.name)]
    for camera in converted:  # other lens families were chosen with --camera-model: kept
        set_lens(model, camera, pycolmap.CameraModelId.OPENCV, TO_OPENCV[camera.model.name](*camera.params))
    lens_adjustment(model)
    apart = [camera for camera in (model.cameras[c.camera_id] for c in converted)
             if abs(camera.params[0] / camera.params[1] - 1) > FOCAL_ASPECT_GAP]
    for camera in apart:
        fx, fy, cx, cy, k1, k2 = camera.params[:6]
        set_lens(model, camera, pycolmap.CameraModelId.RADIAL, [0.5 * (fx + fy), cx, cy, k1, k2])
    if apart:
        lens_adjustment(model)


def set_lens(model, camera, family, params) -> None:
    camera.model = family
    camera.params = params
    model.cameras[camera.camera_id] = camera


def lens_adjustment(model) -> None:
    """Bundle adjustment with the focal lengths and distortion refined, the principal point fixed."""
    pycolmap = load_pycolmap()
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = options.refine_extra_params = True
    options.refine_principal_point = False
    options.print_summary = False
    options.ceres.solver_options.num_threads = MAPPING_THREADS
    pycolmap.bundle_adjustment(model, options)


def store_cameras(database: Path, model) -> None:
    """Write ``model``'s cameras (their lens models and parameters) into the database, so that COLMAP's
    mappers, which require the two to agree, can grow the model."""
    with load_pycolmap().Database.open(str(database)) as db:
        for camera in model.cameras.values():
            db.update_camera(camera)


def register_images(database: Path, image_dir: Path, model, new_names: Sequence[str], work_dir: Path,
                    opts: SfmOptions, progress: Callable[[int], None] | None = None):
    """Register ``new_names`` (images of the database) into ``model`` with the model's existing poses held
    fixed, so they stay the ground truth frame of the first sequence. Images that cannot be registered
    are left out; no other database image is added. Returns the extended reconstruction."""
    pycolmap = load_pycolmap()
    input_dir, out_dir = Path(work_dir) / "register_in", Path(work_dir) / "register_out"
    input_dir.mkdir(parents=True, exist_ok=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    model.write(str(input_dir))
    store_cameras(database, model)
    registered = [im.name for im in model.images.values() if im.has_pose]
    options = _pipeline_options(opts, registered + list(new_names))
    options.fix_existing_frames = True
    options.multiple_models = False  # grow the given model only
    callback = (lambda: progress(1)) if progress else None
    reset_random_state(opts.seed)
    models = pycolmap.incremental_mapping(str(database), str(image_dir), str(out_dir), options=options,
                                          input_path=str(input_dir), next_image_callback=callback)
    return max(models.values(), key=lambda r: r.num_reg_images(), default=model)


# the smallest angle a new point is triangulated under: COLMAP's default, then a second try for the frames
# still missing (walking straight ahead, consecutive frames see the scene under less than 1.5°)
TRIANGULATION_ANGLES_DEG = (1.5, 0.5)


def register_missing(database: Path, model, names_in_order: Sequence[str], opts: SfmOptions,
                     progress: Callable[[int], None] | None = None, reach: int = 2,
                     max_sweeps: int = 3, angles_deg: Sequence[float] = TRIANGULATION_ANGLES_DEG,
                     photos: bool = False) -> list[str]:
    """Register the frames of one video that ``model`` lacks, growing from their registered neighbours
    (at most ``reach`` frames away) backwards and forwards by PnP on the model's points, triangulating
    each new frame's points for the next; then retriangulate and bundle-adjust everything. This recovers
    frames that global mapping left out or that :func:`reject_jumps` removed (rooftop: the first 18
    stairs frames see too few 3D points until their neighbours' points are triangulated). Frames still
    missing get another try for each further angle of ``angles_deg``, with points triangulated under
    angles down to it (the rooftop video's first 18 frames grew back only at 0.5°). ``photos`` (a folder,
    whose neighbours in name order may be far apart): the matches of every verified pair count
    (``database.with_every_verified_pair``), and every photo still missing gets a last try wherever its
    registered neighbours are (the temple ring's photos 40 and 41 lie 61° and 161° from theirs and see the
    points of photos taken on another turn of the ring). Modifies ``model`` in place; returns the names
    added."""
    pycolmap = load_pycolmap()
    ids = {im.name: im.image_id for im in model.images.values()}
    order = [n for n in names_in_order if n in ids]
    position = {n: k for k, n in enumerate(order)}
    missing = [n for n in order if not model.images[ids[n]].has_pose]
    if not missing:
        return []
    if photos:
        database = with_every_verified_pair(database, database.with_name("registration.db"), opts.min_num_matches)
    mapper, options = incremental_mapper(database, model, opts)
    if photos:
        database.unlink()  # the mapper holds its correspondences

    def registered(k: int) -> bool:
        return 0 <= k < len(order) and model.images[ids[order[k]]].has_pose

    def grow(triangulation, reach: int | None) -> list[str]:
        for image in list(model.images.values()):  # more points for the missing frames to see
            if image.has_pose:
                mapper.triangulate_image(triangulation, image.image_id)
        added: list[str] = []
        for _ in range(max_sweeps):
            before = len(added)
            for name in list(reversed(missing)) + missing:  # backwards from later frames, then forwards
                k = position[name]
                if registered(k) or (reach is not None and
                                     not any(registered(k + d) for d in range(-reach, reach + 1) if d)):
                    continue
                if mapper.register_next_image(options, ids[name]):
                    mapper.triangulate_image(triangulation, ids[name])
                    added.append(name)
                    if progress:
                        progress(1)
            if len(added) == before:
                break
        return added

    def triangulation_down_to(angle: float):
        triangulation = pycolmap.IncrementalTriangulatorOptions()
        triangulation.min_angle = angle
        return triangulation

    added: list[str] = []
    for angle in angles_deg:
        if len(added) == len(missing):
            break
        added += grow(triangulation_down_to(angle), reach)
    if photos and len(added) < len(missing):
        added += grow(triangulation_down_to(min(angles_deg)), None)
    if added:
        refine_grown(mapper, options, opts)
    mapper.end_reconstruction(False)
    return added


def incremental_mapper(database: Path, model, opts: SfmOptions):
    """COLMAP's incremental mapper on ``model`` (matches from ``database``) and its options, seeded."""
    pycolmap = load_pycolmap()
    with pycolmap.Database.open(str(database)) as db:
        cache_options = pycolmap.DatabaseCacheOptions()
        cache_options.min_num_matches = opts.min_num_matches
        cache = pycolmap.DatabaseCache.create(db, cache_options)
    mapper = pycolmap.IncrementalMapper(cache)
    mapper.begin_reconstruction(model)
    reset_random_state(opts.seed)
    options = pycolmap.IncrementalMapperOptions()
    options.num_threads, options.random_seed = MAPPING_THREADS, opts.seed
    options.abs_pose_min_num_inliers = opts.reregister_min_inliers
    known = bool(opts.camera_params)
    options.abs_pose_refine_focal_length = options.abs_pose_refine_extra_params = not known
    return mapper, options


def refine_grown(mapper, options, opts: SfmOptions) -> None:
    """After frames were added to the mapper's model: merge and complete the tracks, retriangulate and
    bundle-adjust the whole model (COLMAP's defaults for the triangulation; given intrinsics stay)."""
    pycolmap = load_pycolmap()
    bundle = pycolmap.BundleAdjustmentOptions()
    bundle.ceres.solver_options.num_threads = MAPPING_THREADS
    bundle.refine_principal_point = False
    bundle.refine_focal_length = bundle.refine_extra_params = not opts.camera_params
    triangulation = pycolmap.IncrementalTriangulatorOptions()
    mapper.complete_and_merge_tracks(triangulation)
    mapper.retriangulate(triangulation)
    mapper.iterative_global_refinement(5, 0.0005, options, bundle, triangulation, False)


# a smaller model joins the largest when at least this many, and this share, of the 3D points both see
# agree on one similarity, within MERGE_MAX_ERROR of the largest model's scene size (the median distance
# of its points from their centroid); two halves of a walk agreed on 99 %, a piece with shuffled points
# (a wrong piece) on 10 % at most (tests/label)
MERGE_MIN_INLIERS = 30
MERGE_MIN_SHARE = 0.5
MERGE_MAX_ERROR = 0.02


def common_points(database: Path, model, piece) -> tuple[np.ndarray, np.ndarray]:
    """3D points of ``piece`` and of ``model`` (two models of ``database``) that the same features see:
    for every verified pair of a frame registered in ``model`` and a frame registered in ``piece`` only,
    each inlier match whose two keypoints observe a point in their own model. Returns (piece xyz, model
    xyz), one row per pair of points."""
    pycolmap = load_pycolmap()
    in_model = {i: observed_point_ids(im) for i, im in model.images.items() if im.has_pose}
    in_piece = {i: observed_point_ids(im) for i, im in piece.images.items() if im.has_pose and i not in in_model}
    with pycolmap.Database.open(str(database)) as db:
        pair_ids, geometries = db.read_two_view_geometries()
    pairs: dict[tuple[int, int], None] = {}  # (piece point, model point), in the order first seen
    for pair_id, geometry in zip(pair_ids, geometries):
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        matches = np.asarray(geometry.inlier_matches)
        if a in in_piece and b in in_model:
            a, b, matches = b, a, matches[:, ::-1]
        elif not (a in in_model and b in in_piece) or len(matches) == 0:
            continue
        ids_model, ids_piece = in_model[a][matches[:, 0]], in_piece[b][matches[:, 1]]
        both = (ids_model >= 0) & (ids_piece >= 0)
        pairs |= dict.fromkeys(zip(ids_piece[both].tolist(), ids_model[both].tolist()))
    return (np.array([piece.points3D[i].xyz for i, _ in pairs]).reshape(-1, 3),
            np.array([model.points3D[j].xyz for _, j in pairs]).reshape(-1, 3))


def merge_pieces(database: Path, model, pieces: Sequence, opts: SfmOptions,
                 progress: Callable[[int], None] | None = None) -> list[dict]:
    """Join the smaller models that mapping found in ``database`` (``pieces``, moved in place) to
    ``model``, in place. Global mapping splits a ring of photos where few pairs join two stretches of it,
    and PnP cannot bring the frames of one piece into the other one by one (each sees too few of the
    other's points); together the pairs between the two show many points of both. A similarity fitted to
    those (LO-RANSAC) carries the piece's cameras into the model; their points are then triangulated again
    and the whole model bundle-adjusted. Returns, per piece joined, its size and the points that agreed."""
    pycolmap = load_pycolmap()
    joined, added_ids = [], []
    for piece in pieces:
        if piece is model or piece.num_reg_images() < 2:
            continue
        source, target = common_points(database, model, piece)
        if len(source) < MERGE_MIN_INLIERS:
            continue
        size = float(np.median(np.linalg.norm(target - np.median(target, axis=0), axis=1)))
        ransac = pycolmap.RANSACOptions()
        ransac.max_error, ransac.random_seed = MERGE_MAX_ERROR * size, opts.seed
        answer = pycolmap.estimate_sim3d_robust(source, target, ransac)
        if answer is None or answer["num_inliers"] < max(MERGE_MIN_INLIERS, MERGE_MIN_SHARE * len(source)):
            continue
        model_from_piece, inliers = answer["tgt_from_src"], answer["num_inliers"]
        piece.transform(model_from_piece)
        added = len(added_ids)
        for image_id, image in piece.images.items():
            mine = model.images[image_id]
            if not image.has_pose or mine.has_pose:
                continue
            frame = model.frames[mine.frame_id]
            frame.set_cam_from_world(mine.camera_id, image.cam_from_world())
            model.register_frame(mine.frame_id)
            added_ids.append(image_id)
        joined.append({"frames": len(added_ids) - added, "common_points": len(source), "agreeing": inliers})
        if progress:
            progress(joined[-1]["frames"])
    if joined:
        mapper, options = incremental_mapper(database, model, opts)
        triangulation = pycolmap.IncrementalTriangulatorOptions()
        for image_id in added_ids:
            mapper.triangulate_image(triangulation, image_id)
        refine_grown(mapper, options, opts)
        mapper.end_reconstruction(False)
    return joined


def unregistered_reasons(database: Path, names: Sequence[str], model, other_models: Sequence,
                         opts: SfmOptions, min_features: int = 100) -> dict[str, str]:
    """Why each of ``names`` is not in ``model``: the first cause that applies, in pipeline order."""
    registered = {im.name for im in model.images.values() if im.has_pose}
    elsewhere = {im.name: len(r.images) for r in other_models if r is not model
                 for im in r.images.values() if im.has_pose}
    features = keypoint_counts(database)
    paired = {name for pair in verified_name_pairs(database, opts.min_num_matches) for name in pair}
    reasons = {}
    for name in names:
        if name in registered:
            continue
        if features.get(name, 0) < min_features:
            reasons[name] = f"too few SIFT features ({features.get(name, 0)}): blurred, dark or textureless"
        elif name not in paired:
            reasons[name] = "no verified match with any other frame"
        elif name in elsewhere:
            reasons[name] = (f"in a separate, smaller model ({elsewhere[name]} frames) not connected to "
                             "the largest")
        else:
            reasons[name] = "its pose could not be estimated from the 3D points it sees"
    return reasons


def transform_model(rec, scale: float, rotation: np.ndarray, translation: np.ndarray) -> None:
    """Apply x -> scale * R x + t to a reconstruction in place (points and camera poses)."""
    pycolmap = load_pycolmap()
    rec.transform(pycolmap.Sim3d(float(scale), pycolmap.Rotation3d(np.asarray(rotation, float)),
                                 np.asarray(translation, float)))
