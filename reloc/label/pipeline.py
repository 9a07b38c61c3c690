"""Label a place automatically: ``python -m reloc.label VIDEO --out datasets/NAME``.

Structure from motion (pycolmap) on a video of the place gives every frame a camera pose; the frames and
poses become a dataset folder that ``reloc.train`` and ``reloc.evaluate`` open directly:

    VIDEO or image folder ─► sharpest frame per 1/fps window ─► SIFT ─► pairs (video neighbours +
    loop closures by retrieval on the scene's own visual words; a folder of <= 50 photos: every pair)
    ─► matching
    [time-ordered: the chain model (frames <= chain_window apart mapped alone) ─► the long-range pairs
     it contradicts deleted, unless the full model (mapped beside it) is plausible and confirms them]
    ─► focal length from the view graph ─► global mapping (largest model kept; smaller ones joined to it
    where the points they share agree on a similarity)
    [time-ordered: stretched runs and frames that jump away from their neighbours dropped ─► grown back
     from their neighbours (PnP) ─► bundle adjustment; a model that folds (neighbours turn against
     their own matches) ─► mapped again with the checked pairs only, else the chain model kept]
    [photos in no order: COLMAP's incremental mapper on the same pairs beside it; photos the two
     models place apart dropped]
    ─► the lens (OPENCV: k1, k2, p1, p2) refined in a last bundle adjustment
    [--test-video ─► its frames registered into the same model, train poses fixed]
    ─► implausible steps left: refused (unless --allow-inconsistent)
    ─► world frame (up = +z, optional metric scale) ─► OUT/ (COLMAP model, images, poses, split)

The checks of the time order live in ``reloc.label.sequence`` (poses) and ``reloc.label.neighbours``
(poses against matches), the second opinion on photos in no order in ``reloc.label.second_opinion``; what
they found is ``Checks``.

Output (written to a temporary folder beside OUT and renamed at the end, so a failure leaves nothing):
    OUT/sparse/0/{cameras,images,points3D,...}.bin  the COLMAP model (COLMAP, pycolmap, nerfstudio read it)
    OUT/images/                 the frames (test-video frames under images/test/)
    OUT/train.txt, OUT/test.txt image names of each split
    OUT/poses.txt               name x y z qw qx qy qz: camera-to-world, OpenCV camera axes
    OUT/intrinsics.json         per camera: COLMAP model and parameters, fx fy cx cy, size, images
    OUT/label.json              the run: inputs, options, registration, reasons, stats, timings, units
    OUT/database.db             COLMAP features and matches (reusable for SIFT localisation)
"""

from __future__ import annotations

import json
import multiprocessing
import os
import resource
import shutil
import tempfile
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from itertools import pairwise
from pathlib import Path

import cv2
import numpy as np

from reloc import log
from reloc.colmap import (
    camera_poses,
    load_pycolmap,
    reconstruction_stats,
    reset_random_state,
    set_colmap_logging,
)
from reloc.errors import RelocError, output_error
from reloc.geometry import Pose, rotation_taking
from reloc.label import densify, neighbours, second_opinion, sequence
from reloc.label.keyframes import (
    KeyframeError,
    count_distinct,
    keyframes,
    names_in_dataset,
    sharpest_in_ranges,
    thumbnail,
)
from reloc.label.sfm import SfmError, SfmOptions, database
from reloc.label.sfm.extract import camera_of, extract_features
from reloc.label.sfm.mapping import (
    add_unregistered_images,
    incremental_models,
    merge_pieces,
    reconstruct,
    refine_lens,
    register_images,
    register_missing,
    store_cameras,
    transform_model,
    unregistered_reasons,
)
from reloc.label.sfm.match import match_pairs, verified_name_pairs
from reloc.label.sfm.pairs import photo_pairs, sequential_pairs, unique_pairs
from reloc.label.sfm.retrieval import retrieval_pairs

DEFAULT_FPS = 2.0
TEST_FOLDER = "test"


class LabelError(RelocError):
    """Input that cannot become a dataset; the message says why."""


@dataclass
class LabelConfig:
    fps: float = DEFAULT_FPS
    max_size: int = 1280  # longest side of the frames written to the dataset (SfM runs on them too)
    min_registered: float = 0.5  # fail below this fraction of frames in the largest model
    test_block: int = 10  # without a test video: blocks of test_block frames...
    test_every: int = 4  # ...of which every test_every-th (the 4th, 8th, ...) is test
    align_up: bool = True
    speed_factor: float = sequence.STEP_FACTOR  # video: a step may move/turn this x the median (0 = off)
    allow_inconsistent: bool = False  # write the dataset even when implausible steps are left
    # the chain model maps pairs at most this many frames apart: near enough that no look-alike is among
    # them (a 20 s orbit of a four-fold symmetric object at 2 Hz repeats every 10 frames; a window of 10
    # let the twins in), far enough for a connected model
    chain_window: int = 3
    min_consecutive_overlap: float = 0.9  # an image folder is time-ordered when this share of neighbours match
    # a video whose steps are still implausible (or whose frames stay unregistered) gets more of its frames
    # there, up to this many times (each halves the gaps: 4 takes 2 Hz keyframes of a 30 fps video to
    # every frame); 0 = off
    densify_rounds: int = 4
    densify_max_factor: float = 4.0  # ...as long as the video keeps at most this many times its keyframes
    scale: float = 1.0
    known_distance: tuple[str, str, float] | None = None  # two frame names and their distance
    units: str | None = None
    keep_database: bool = True
    overwrite: bool = False
    verbose: bool = False  # COLMAP's own log lines
    rrd: str | None = None
    sfm: SfmOptions = field(default_factory=SfmOptions)


# ----------------------------------------------------------------------------- stages
def cpu_time() -> float:
    """CPU seconds of this process and of its finished worker processes (features, matching, chain)."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


class Stages:
    """Wall time and CPU time (all threads) per stage, and a progress bar for each. CPU time is the
    number to compare across runs on a shared machine; wall time depends on the load."""

    def __init__(self):
        self.seconds, self.cpu_seconds = {}, {}

    @contextmanager
    def stage(self, name: str, total: int | None = None, unit: str = "it"):
        bar = log.progress(total=total, desc=f"{name:<10}", unit=unit, leave=True)
        t0, c0 = time.perf_counter(), cpu_time()
        try:
            yield bar
        finally:
            bar.close()
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0
            self.cpu_seconds[name] = self.cpu_seconds.get(name, 0.0) + cpu_time() - c0


def resize_longest(rgb: np.ndarray, max_size: int) -> np.ndarray:
    h, w = rgb.shape[:2]
    if max(h, w) <= max_size:
        return rgb
    s = max_size / max(h, w)
    return cv2.resize(rgb, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)


def write_image(path: Path, rgb: np.ndarray) -> None:
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if path.suffix.lower() in (".jpg", ".jpeg") else []
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params):
        raise output_error(path, RuntimeError("cv2.imwrite failed"))


def write_frames(source: Path, images_dir: Path, prefix: str, cfg: LabelConfig, stages: Stages) -> list[str]:
    """Write the keyframes of a video or image folder under ``images_dir/prefix``; return their names.
    Video frames are named by their frame number; folder images keep their file name."""
    from_video = Path(source).is_file()
    names, thumbs, first_shape = [], [], None
    try:
        frames, expected = keyframes(source, cfg.fps)
        (images_dir / prefix).mkdir(parents=True, exist_ok=True)
        with stages.stage("frames" if not prefix else "frames/test", expected, "frame") as bar:
            for frame in frames:
                rgb = resize_longest(frame.rgb, cfg.max_size)
                name = f"{prefix}frame_{frame.index:06d}.jpg" if from_video else prefix + frame.source_name
                if thumbs and rgb.shape != first_shape:  # one camera per input: one image size
                    raise LabelError(f"{source}: {name} is {rgb.shape[1]}x{rgb.shape[0]}, the first frame "
                                     f"{first_shape[1]}x{first_shape[0]}; the frames of one input share one "
                                     "camera and so one size: label the photos as the camera took them (not "
                                     "undistorted or cropped copies), one camera per folder")
                first_shape = rgb.shape
                write_image(images_dir / name, rgb)
                names.append(name)
                thumbs.append(thumbnail(rgb))
                bar.update(1)
    except KeyframeError as e:
        raise LabelError(str(e)) from None
    if len(names) < 3:
        raise LabelError(f"{source}: only {len(names)} frame(s) at {cfg.fps:g} Hz; structure from motion "
                         "needs at least 3 (use a longer video or a higher --fps)")
    if count_distinct(thumbs) < 3:
        raise LabelError(f"{source}: the {len(names)} frames show (nearly) the same image; the camera must "
                         "move through the place for structure from motion to work")
    return names


def block_split(names: list[str], block: int, every: int,
                times: dict[str, float] | None = None) -> tuple[list[str], list[str]]:
    """Blocks of ``block`` consecutive frames; every ``every``-th block (the last of each group) is test.
    Like the rooftop reference: frames 31-40, 71-80, ... of a 1-based sequence are test. With ``times``
    (keyframe periods; a densified stretch has frames between keyframes) a block is ``block`` periods:
    added frames join the block of the keyframe before them."""
    def period(i: int, n: str) -> int:
        return int(np.floor(times[n] + 1e-9)) if times else i

    test = [n for i, n in enumerate(names) if (period(i, n) // block) % every == every - 1]
    test_set = set(test)
    return [n for n in names if n not in test_set], test


# ----------------------------------------------------------------------------- world frame
def estimated_up(poses: list[Pose]) -> np.ndarray:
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


def world_transform(poses: dict[str, Pose], cfg: LabelConfig) -> tuple[float, np.ndarray, np.ndarray, dict]:
    """Sim3 (scale, R, t) applied to the model: up -> +z, camera centroid -> origin, optional scale."""
    centres = np.array([p.position for p in poses.values()])
    R = np.eye(3)
    info = {"up_axis": None}
    if cfg.align_up:
        up = estimated_up(list(poses.values()))
        R = rotation_taking(up, np.array([0.0, 0.0, 1.0]))
        info = {"up_axis": "+z", "estimated_up_in_sfm_frame": up.round(6).tolist()}
    scale = cfg.scale
    if cfg.known_distance:
        a, b, metres = cfg.known_distance
        missing = [n for n in (a, b) if n not in poses]
        if missing:
            raise LabelError(f"--known-distance: frame {missing[0]} is not registered "
                             f"(registered names look like {next(iter(poses))})")
        d = float(np.linalg.norm(poses[a].position - poses[b].position))
        if d < 1e-9:
            raise LabelError(f"--known-distance: frames {a} and {b} have the same camera centre")
        scale = float(metres) / d
        info["known_distance"] = {"frames": [a, b], "distance": float(metres), "sfm_distance": d}
    info["scale"] = scale
    t = -scale * R @ centres.mean(0)
    return scale, R, t, info


# ----------------------------------------------------------------------------- writing
def write_pose_list(path: Path, poses: dict[str, Pose], units: str) -> None:
    header = ("# name x y z qw qx qy qz -- camera-to-world, OpenCV camera axes (x right, y down, z forward), "
              f"positions in {units}")
    rows = (" ".join([n, *(f"{v:.9f}" for v in (*p.position, *p.quaternion))])
            for n, p in sorted(poses.items()))
    path.write_text("\n".join([header, *rows]) + "\n")


def camera_records(rec) -> list[dict]:
    by_camera: dict[int, list[str]] = {}
    for im in rec.images.values():
        if im.has_pose:
            by_camera.setdefault(im.camera_id, []).append(im.name)
    out = []
    for camera_id, names in sorted(by_camera.items()):
        cam = rec.cameras[camera_id]
        out.append({
            "camera_id": camera_id, "model": cam.model.name, "params": [float(v) for v in cam.params],
            "params_info": cam.params_info, "fx": cam.focal_length_x, "fy": cam.focal_length_y,
            "cx": cam.principal_point_x, "cy": cam.principal_point_y, "width": cam.width,
            "height": cam.height, "num_images": len(names), "first_image": min(names),
        })
    return out


# ----------------------------------------------------------------------------- the pipeline
def has_pose(model, name: str) -> bool:
    image = model.find_image_with_name(name)
    return image is not None and image.has_pose


def match_everything(db: Path, work: Path, names: list[str], test_names: list[str], cfg: LabelConfig,
                     stages: Stages, photos: bool = False) -> tuple[dict, set[tuple[str, str]]]:
    """Video neighbours within each video (``photos``, a small folder of them: every pair, see
    ``sfm.pairs.photo_pairs``), then retrieval: loop closures for every loop_period-th frame, and for every
    test-video frame its most similar frames (which ties the two videos together). Returns the counts and
    every pair matched."""
    o = cfg.sfm
    main, every_pair = (photo_pairs(names, o.overlap, o.quadratic_overlap) if photos else
                        (sequential_pairs(names, o.overlap, o.quadratic_overlap), False))
    pairs = unique_pairs(main + sequential_pairs(test_names, o.overlap, o.quadratic_overlap))
    with stages.stage("matching", len(pairs), "pair") as bar:
        match_pairs(db, pairs, work, o, progress=bar.update)
    loop_queries = [] if every_pair else names[:: max(1, o.loop_period)]  # every pair holds the loops
    queries = loop_queries + test_names if o.loop_candidates > 0 else []
    loops = []
    if queries:
        # the nearest neighbours in time come back first; ask for enough to reach past them
        num_images = o.loop_candidates + 2 * o.overlap
        matched = set(pairs)
        loops = [p for p in unique_pairs(retrieval_pairs(db, queries, num_images, o)) if p not in matched]
        with stages.stage("loops", len(loops), "pair") as bar:
            match_pairs(db, loops, work, o, progress=bar.update)
    counts = {"sequential_pairs": len(pairs), "every_pair": every_pair, "retrieval_queries": len(queries),
              "retrieval_pairs": len(loops),
              "verified_pairs": len(verified_name_pairs(db, o.min_num_matches))}
    return counts, set(pairs) | set(loops)


@dataclass
class Checks:
    """What the checks and repairs found (most of them from the time order): ``label.json`` → ``checks``
    (docs/labelling.md)."""

    time_ordered: bool
    order: str  # "video" or "image folder, name order"
    consecutive_overlap: float | None = None  # image folder: share of consecutive images that match
    unmatched_neighbours: list[list[str]] | None = None  # ...and those that do not: steps not bounded there
    long_range_pairs: dict | None = None  # the chain model's verdict on the loop closures
    pieces_merged: dict[str, list[dict]] = field(default_factory=dict)  # smaller models joined, by pass
    stretched_runs_regrown: dict[str, list[dict]] = field(default_factory=dict)  # by mapping pass
    checked_pairs_model_used: dict | None = None  # the full model folded; the checked pairs' did not
    chain_model_used: dict | None = None  # every model with loop closures folded; the chain was kept
    densified: list[dict] = field(default_factory=list)  # a video's stretches that got more frames, by round
    second_opinion: dict[str, dict] = field(default_factory=dict)  # photos in no order: the incremental mapper's
    implausible_steps: list[dict] = field(default_factory=list)
    consistent: bool = True

    def forget_repair(self, tag: str) -> None:
        """Drop what the repair of pass ``tag`` found: its model was not kept."""
        self.pieces_merged.pop(tag, None)
        self.stretched_runs_regrown.pop(tag, None)

    def as_report(self) -> dict:
        report = {"time_ordered": self.time_ordered, "order": self.order}
        optional = {"consecutive_overlap": self.consecutive_overlap,
                    "unmatched_neighbours": self.unmatched_neighbours, "long_range_pairs": self.long_range_pairs,
                    "checked_pairs_model_used": self.checked_pairs_model_used,
                    "chain_model_used": self.chain_model_used, "densified": self.densified or None}
        report |= {k: v for k, v in optional.items() if v is not None}
        report |= {f"pieces_merged{tag}": joined for tag, joined in self.pieces_merged.items()}
        report |= {f"stretched_runs_regrown{tag}": runs for tag, runs in self.stretched_runs_regrown.items()}
        report |= {f"second_opinion{tag}": verdict for tag, verdict in self.second_opinion.items()}
        return report | {"implausible_steps": self.implausible_steps, "consistent": self.consistent}


@dataclass
class Labelling:
    """What every stage of one labelling shares."""

    images: Path
    work: Path
    names: list[str]  # the main video's frames, in time order
    cfg: LabelConfig
    stages: Stages
    checks: Checks
    # in keyframe periods: a densified video's, or a folder's from the numbers in its names (else rows)
    times: dict[str, float] | None = None
    # a folder's photos: name -> stretch of matching neighbours; steps are bounded within one (video, or
    # photos in no order: None)
    stretches: dict[str, int] | None = None
    photos: bool = False  # an image folder, not a video


@dataclass
class Mapped:
    """A mapping pass: its largest model, every model it found, and the frames it dropped (name: why)."""

    model: object
    models: list
    rejected: dict[str, str]


@dataclass
class ChainModel:
    """The near neighbours mapped alone: its pieces (largest first), their database, and the long-range
    pairs it could not place (kept in the full database, dropped from the checked one)."""

    models: list
    database: Path
    unverifiable: list[tuple[str, str]]


def map_and_repair(run: Labelling, db: Path, out_dir: Path, tag: str = "",
                   calibrate: bool = True) -> Mapped:
    """Map, then :func:`repair`. ``tag`` suffixes the stage names of a second pass; ``calibrate``:
    estimate the focal length first."""
    with run.stages.stage(f"mapping{tag}", len(run.names), "image") as bar:  # SfmError: label() names the source
        model, models = reconstruct(db, run.images, out_dir, run.cfg.sfm, run.names, progress=bar.update,
                                    calibrate=calibrate)
    return Mapped(model, models, repair(run, db, model, models, tag))


def repair(run: Labelling, db: Path, model, models: list, tag: str = "") -> dict[str, str]:
    """Join the smaller models to the largest where the points they share agree; on time-ordered input
    drop the stretched runs and the frames that jump away from their neighbours; grow every missing
    frame back from its registered neighbours; drop those that still jump. Returns {name: reason}; the
    checks get the pieces joined and the stretched runs."""
    names, cfg = run.names, run.cfg
    if run.stretches is not None:
        run.stretches = photo_stretches(run, db)
    if len(models) > 1:
        with run.stages.stage(f"merge{tag}", sum(m.num_reg_images() for m in models[1:]), "image") as bar:
            joined = merge_pieces(db, model, models[1:], cfg.sfm, progress=bar.update)
        if joined:
            run.checks.pieces_merged[tag] = joined
    ordered = run.checks.time_ordered
    jumps = ordered and cfg.speed_factor > 0
    if ordered:
        stretched = sequence.stretched_runs(model, names, times=run.times, stretches=run.stretches)
        run.checks.stretched_runs_regrown[tag] = [{"frames": [r[0], r[-1]], "count": len(r),
                                                   "speed_ratio": round(ratio, 2)} for r, ratio in stretched]
        for r, _ in stretched:
            sequence.deregister(model, r)
    rejected = reject_jumps(run, db, model) if jumps else {}
    missing = sum(not has_pose(model, n) for n in names)
    if missing:  # frames left out or rejected: grow them back from their registered neighbours
        with run.stages.stage(f"reregister{tag}", missing, "image") as bar:
            register_missing(db, model, names, cfg.sfm, progress=bar.update, photos=run.photos)
        if jumps:
            rejected = {n: r for n, r in rejected.items() if not has_pose(model, n)}
            rejected |= reject_jumps(run, db, model)
    return rejected


def photo_stretches(run: Labelling, db: Path) -> dict[str, int]:
    """A folder's stretches of matching neighbours (``neighbours.matched_stretches``), as mapping left
    ``db``: the view-graph calibration drops the pairs whose matches fit no calibrated geometry (the
    temple ring's photos 5 -> 6: 29 matches across a 46° turn). The checks name the unmatched neighbours."""
    stretches = neighbours.matched_stretches(db, run.names, run.cfg.sfm.min_num_matches)
    run.checks.unmatched_neighbours = [[a, b] for a, b in pairwise(run.names) if stretches[a] != stretches[b]]
    return stretches


def reject_jumps(run: Labelling, db: Path, model) -> dict[str, str]:
    """``sequence.reject_jumps`` on the input's frames; photos keep the steps their own matches confirm."""
    return sequence.reject_jumps(model, run.names, run.cfg.speed_factor, run.times, run.stretches,
                                 confirmed_steps(run, db, model))


def confirmed_steps(run: Labelling, db: Path, model) -> set[tuple[str, str]]:
    """A folder's photos: the steps beyond a walking camera's bounds that the two photos' own matches
    confirm (a ring of photos may turn 46-61° between two names in a row). A video's frames come from a
    moving hand-held camera: its bounds hold."""
    if run.stretches is None:
        return set()
    factor = run.cfg.speed_factor or sequence.STEP_FACTOR
    steps = sequence.implausible_steps(model, run.names, factor, run.times, run.stretches)
    return neighbours.confirmed_steps(db, model, run.names, steps, run.cfg.sfm.min_num_matches)


def chain_verdict(snapshot: Path, chain_db: Path, images: Path, out_dir: Path, opts: SfmOptions,
                  names: list[str], window: int) -> dict:
    """In a process of its own: map the chain model (the near neighbours of ``snapshot``, a copy of the
    database before mapping) into ``out_dir/0, 1, ...`` (largest piece first) and judge the long-range
    pairs against it; the verdict is returned."""
    set_colmap_logging(False)
    database.chain_database(snapshot, chain_db, names, window)
    _, chains = reconstruct(chain_db, images, out_dir / "mapping", opts, names)
    write_models(chains, out_dir)
    return neighbours.verify_long_range_pairs(snapshot, chains, names, window)


def map_to_disk(db: Path, images: Path, out_dir: Path, opts: SfmOptions, names: list[str], answer,
                incremental: bool = False) -> None:
    """In a process of its own: global mapping of ``db`` (``incremental``: COLMAP's incremental mapper on
    its pairs as they are), its models written to ``out_dir/0, 1, ...`` (largest first); ``answer`` (a
    pipe) gets None, or the SfmError's message."""
    set_colmap_logging(False)
    try:
        if incremental:
            models = incremental_models(db, images, out_dir / "mapping", opts, names)
            if not models:
                raise SfmError("the incremental mapper found no initial pair")
        else:
            _, models = reconstruct(db, images, out_dir / "mapping", opts, names)
    except SfmError as e:
        answer.send(str(e))
        return
    write_models(models, out_dir)
    answer.send(None)


def write_models(models: list, folder: Path) -> None:
    """Models (largest first) to ``folder/0, 1, ...``, for :func:`read_models` in another process."""
    for k, model in enumerate(models):
        (folder / str(k)).mkdir(parents=True)
        model.write(str(folder / str(k)))


def read_models(folder: Path, database: Path) -> list:
    """The models :func:`write_models` wrote, each with every image of ``database`` (unregistered ones too,
    as global mapping returns them)."""
    pycolmap = load_pycolmap()
    models = [pycolmap.Reconstruction(str(folder / str(k))) for k in range(len(list(folder.glob("[0-9]*"))))]
    for model in models:
        add_unregistered_images(model, database)
    return models


def refold(run: Labelling, db: Path, chain: ChainModel, folds: list) -> tuple[Mapped, list]:
    """The full model folded: consecutive frames turn against the rotation their own matches give. Map
    again with only the long-range pairs the chain confirmed (the unverifiable ones dropped): loop
    closures that hold keep the chain from drifting. That model stands if it does not fold and holds
    --min-registered of the frames, even with fewer frames than the chain (on the rooftop video it held
    282 of 302 frames; the chain, all 302 before its stretched runs were cut out, 61). If it folds too, keep the
    chain model; it has no loop closures and may drift, so its use counts as an inconsistency (the folds
    are returned as steps)."""
    checked_db = database.without_pairs(db, run.work / "checked.db", chain.unverifiable)
    checked = map_and_repair(run, checked_db, run.work / "models_checked", "/checked", calibrate=False)
    again = neighbours.disagreements_with_neighbours(db, checked.model, run.names, run.cfg.sfm.min_num_matches)
    used = {"folds_in_full_model": sequence.steps_report(folds),
            "unverifiable_pairs_dropped": len(chain.unverifiable),
            "checked_pairs_model_folds": sequence.steps_report(again)}
    if not again and checked.model.num_reg_images() >= run.cfg.min_registered * len(run.names):
        run.checks.checked_pairs_model_used = used
        return checked, []
    run.checks.chain_model_used = used
    rejected = repair(run, chain.database, chain.models[0], chain.models, "/chain")
    words = "folds every model with loop closures (the neighbours' chain, which may drift, was kept) by"
    return Mapped(chain.models[0], chain.models, rejected), [replace(f, turn_words=words) for f in folds]


def map_with_second_opinion(run: Labelling, db: Path, tag: str = "") -> Mapped:
    """Photos in no order: global mapping and repair, while COLMAP's incremental mapper maps the same
    pairs in a process beside it; the photos the two place apart are dropped, with the reason
    (``reloc.label.second_opinion``). Where they agree and the second holds more photos, it is the model
    (repaired as the first, its database the database). Where the second mapper fails or covers too few
    photos, the global model stands unchecked."""
    second_db, second_dir = run.work / "second.db", run.work / "second"
    # as matched, before the view-graph calibration: the incremental mapper refines the lens itself, as plain
    # COLMAP does (the temple sparse ring: 13 of 16 photos so, 8 on the calibrated pairs, which the
    # calibration's wrong focal length had marked degenerate)
    shutil.copy(db, second_db)
    second, answer = start_mapping(run, second_db, second_dir, incremental=True)
    try:
        mapped = map_and_repair(run, db, run.work / "models", tag)
        with run.stages.stage(f"second_opinion{tag}", None, "model"):
            try:
                others = mapped_models(second, answer, second_dir, second_db, "incremental mapping")
            except SfmError:  # no second opinion: the global model stands
                others = []
    finally:
        if second.is_alive():
            second.kill()
        second.join()
    other = others[0] if others else None
    verdict = None if other is None else second_opinion.disputed(camera_poses(mapped.model), camera_poses(other))
    larger = verdict == {} and other.num_reg_images() > mapped.model.num_reg_images()
    run.checks.second_opinion[tag] = {"registered": 0 if other is None else other.num_reg_images(),
                                      "judged": verdict is not None, "disputed": len(verdict or {}),
                                      "kept": "incremental" if larger else "global"}
    if larger:
        mapped = Mapped(other, others, repair(run, second_db, other, others, tag))
        os.replace(second_db, db)
    elif verdict:
        sequence.deregister(mapped.model, list(verdict))
        mapped.rejected |= {name: f"global and incremental mapping place it {pct:g} % of the extent and {deg:g}° "
                                  "apart (photos in no order: nothing says which is right)"
                            for name, (pct, deg) in verdict.items()}
    return mapped


def start_mapping(run: Labelling, db: Path, out_dir: Path, incremental: bool = False):
    """:func:`map_to_disk` of ``db`` into ``out_dir``, started in a process of its own: (the process, the
    pipe its answer comes on)."""
    context = multiprocessing.get_context("spawn")  # a fork would inherit this process's COLMAP state
    answer, sender = context.Pipe(duplex=False)
    process = context.Process(target=map_to_disk, args=(db, run.images, out_dir, run.cfg.sfm, run.names, sender,
                                                        incremental))
    process.start()
    return process, answer


def mapped_models(process, answer, folder: Path, database: Path, what: str) -> list:
    """The models (largest first) the mapping ``process`` of :func:`start_mapping` wrote to ``folder``,
    once it is done. SfmError where ``what`` failed or stopped."""
    while not answer.poll(1.0):
        if not process.is_alive():
            raise SfmError(f"{what} stopped (exit code {process.exitcode})")
    failure = answer.recv()
    process.join()
    if failure:
        raise SfmError(failure)
    return read_models(folder, database)


def map_with_checks(run: Labelling, db: Path, tag: str = "") -> tuple[Mapped, list]:
    """Map and repair. On time-ordered input the chain model (the near neighbours alone) is mapped and
    judges the long-range pairs in one process while the full model is mapped in another, on a copy of
    the database. Where the chain contradicts no pair (rooftop: none of 1,181) that model stands; where
    it does, the full model stands only if it confirms them (:func:`confirmed_full_model`: then the chain
    drifted, not the pairs), else the full model is mapped without them. Where the model folds, it is
    mapped once more from the checked pairs. Returns the pass and the folds left."""
    if not run.checks.time_ordered:
        return map_with_second_opinion(run, db, tag), []
    o = run.cfg.sfm
    snapshot, chain_db, guess_db = (run.work / n for n in ("screen.db", "chain.db", "guess.db"))
    shutil.copy(db, snapshot)  # as matched: the chain judges the long-range pairs on this one
    shutil.copy(db, guess_db)  # the full model, mapped before the verdict, on a copy of its own
    guess, answer = start_mapping(run, guess_db, run.work / "models")
    pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
    try:
        with run.stages.stage(f"chain{tag}", None, "model"):  # the chain and its verdict, beside the guess
            verdict = pool.submit(chain_verdict, snapshot, chain_db, run.images, run.work / "chain", o,
                                  run.names, run.cfg.chain_window).result()
            pool.shutdown()
        contradicted = neighbours.contradicted_pairs(verdict)
        try:
            models = full_model(run, guess, answer, guess_db, tag)
        except SfmError:
            if not contradicted:
                raise
            models = None  # mapped again without the contradicted pairs below
        if models is None:
            mapped = None
        elif contradicted:
            mapped = confirmed_full_model(run, guess_db, models, verdict, tag)
        else:
            mapped = Mapped(models[0], models, repair(run, guess_db, models[0], models, tag))
        if mapped is not None:  # the guess is the model; its database (calibrated by the mapping) the database
            os.replace(guess_db, db)
        else:  # the guess mapped pairs that must go: map without them
            guess.kill()  # SIGKILL: glog would print a stack trace on SIGTERM; its database is a copy
            database.delete_pairs(db, contradicted)
            mapped = map_and_repair(run, db, run.work / "models_screened", f"{tag}/screened")
    finally:
        pool.shutdown(cancel_futures=True)
        if guess.is_alive():
            guess.kill()
        guess.join()
    unverifiable = verdict.pop("unverifiable_pairs")  # too many names for label.json
    run.checks.long_range_pairs = verdict
    if verdict.get("kept_by_full_model"):
        return mapped, []  # no fold: confirmed_full_model checked every step
    chain = ChainModel(read_models(run.work / "chain", chain_db), chain_db, unverifiable)
    with run.stages.stage(f"checks{tag}", None, "model"):
        folds = neighbours.disagreements_with_neighbours(db, mapped.model, run.names, o.min_num_matches)
    if folds and chain.models[0].num_reg_images() >= mapped.model.num_reg_images():
        return refold(run, db, chain, folds)
    return mapped, []


def full_model(run: Labelling, guess, answer, guess_db: Path, tag: str) -> list:
    """The models (largest first) the process ``guess`` maps from ``guess_db`` (``answer``: its pipe), once
    it is done. SfmError where the mapping failed."""
    with run.stages.stage(f"mapping{tag}", len(run.names), "image") as bar:
        models = mapped_models(guess, answer, run.work / "models", guess_db, "global mapping")
        bar.update(models[0].num_reg_images())
    return models


def confirmed_full_model(run: Labelling, guess_db: Path, models: list, verdict: dict, tag: str) -> Mapped | None:
    """The full model (mapped with every pair), repaired, where it confirms the long-range pairs the chain
    contradicts: it turns between the two frames of each pair within neighbours.LONG_RANGE_CONFIRM_DEG of
    the rotation the pair's own matches give, and, repaired, every step of it is plausible and in accord
    with the neighbours' own matches. Then the chain drifted (rooftop: right pairs 45-61° off the chain);
    a look-alike the model did not follow is far from its own rotation (fox: 31°), and one it followed
    breaks steps (Beer.mp4). Else None (not repaired where the rotations disagree). ``verdict`` records each
    pair's angle and whether the pairs were kept."""
    pairs = neighbours.contradicted_pairs(verdict)
    gaps = neighbours.rotation_gaps(guess_db, models[0], pairs, run.cfg.sfm.min_num_matches)
    for record, pair in zip(verdict["contradicted_pairs"], pairs):
        record["full_model_against_own_deg"] = round(gaps[pair], 1) if pair in gaps else None
    verdict["kept_by_full_model"] = False
    if not all(gaps.get(p, float("inf")) <= neighbours.LONG_RANGE_CONFIRM_DEG for p in pairs):
        return None
    mapped = Mapped(models[0], models, repair(run, guess_db, models[0], models, tag))
    with run.stages.stage(f"checks{tag}/full", None, "model"):
        steps = steps_left(run, guess_db, mapped.model)
    verdict["full_model_steps_left"] = len(steps)
    if steps:
        run.checks.forget_repair(tag)
        return None
    verdict["kept_by_full_model"] = True
    return mapped


def steps_left(run: Labelling, db: Path, model) -> list:
    """The steps between consecutive frames of a time-ordered input that a hand-held camera cannot make:
    too far or too sharp a turn, or a turn against the neighbours' own matches."""
    factor = run.cfg.speed_factor or sequence.STEP_FACTOR
    confirmed = confirmed_steps(run, db, model)
    return (sequence.implausible_steps(model, run.names, factor, run.times, run.stretches, confirmed)
            + neighbours.disagreements_with_neighbours(db, model, run.names, run.cfg.sfm.min_num_matches))


def registered_names(model) -> set[str]:
    return {im.name for im in model.images.values() if im.has_pose}


def more_frames(run: Labelling, db: Path, source: Path, stretches: list, matched: set,
                keyframes_at_start: int) -> list[str]:
    """Densify a video's troubled stretches (``reloc.label.densify``): the sharpest frame of each gap's
    middle is written, its features extracted with the video's camera, and it is matched with its
    neighbours in time like any keyframe (``matched``: the pairs done so far, updated). ``run.names`` and
    ``run.times`` take the new frames. Returns their names; none when the stretches hold every frame
    already, or the video would keep more than densify_max_factor times its keyframes."""
    ranges = [r for s in stretches for r in densify.frame_ranges_between(run.names, s)]
    if not ranges or len(run.names) + len(ranges) > run.cfg.densify_max_factor * keyframes_at_start:
        return []
    o = run.cfg.sfm
    with run.stages.stage("densify", len(ranges), "frame") as bar:
        times = run.times or {n: float(k) for k, n in enumerate(run.names)}
        added = []
        for frame in sharpest_in_ranges(source, ranges):
            name = f"frame_{frame.index:06d}.jpg"
            write_image(run.images / name, resize_longest(frame.rgb, run.cfg.max_size))
            times[name] = densify.time_between(run.names, times, frame.index)
            added.append(name)
            bar.update(1)
        if not added:
            return []
        extract_features(db, run.images, added, o, camera_id=camera_of(db, run.names[0]))
        run.names[:] = sorted(run.names + added, key=densify.frame_number)
        run.times = times
        pairs = [p for p in unique_pairs(sequential_pairs(run.names, o.overlap, o.quadratic_overlap))
                 if p not in matched]
        match_pairs(db, pairs, run.work, o)
        matched |= set(pairs)
    return added


def time_order(source: Path, db: Path, names: list[str], cfg: LabelConfig) -> Checks:
    """A video is time-ordered; an image folder only when its consecutive images match (the frames of a
    walk, or photos taken in order around an object), since a folder is not assumed to be a walk."""
    if source.is_file():
        return Checks(time_ordered=True, order="video")
    overlap = neighbours.consecutive_overlap(db, names, cfg.sfm.min_num_matches)
    return Checks(time_ordered=overlap >= cfg.min_consecutive_overlap, order="image folder, name order",
                  consecutive_overlap=round(overlap, 3))


def refuse_if_inconsistent(source: Path, steps: list, cfg: LabelConfig) -> None:
    if not steps or cfg.allow_inconsistent:
        return
    listed = "\n".join(f"  {s.describe()}" for s in steps[:20])
    more = f"\n  ... and {len(steps) - 20} more" if len(steps) > 20 else ""
    # a video's failing stretches were densified already; photos may come from a video that can be
    again = ("record the stretch again more slowly" if source.is_file() else
             "label the video the photos come from, if there is one (frames are added where a stretch "
             "fails), or take more photos there")
    raise LabelError(f"{source}: the trajectory has {len(steps)} step(s) between consecutive frames that a "
                     f"hand-held camera cannot make:\n{listed}{more}\nnothing was written; give the "
                     f"intrinsics (--camera-params) if you know them, {again}, "
                     "or write the dataset anyway with --allow-inconsistent (label.json then lists the steps)")


def build_dataset(source: Path, tmp: Path, cfg: LabelConfig, test_source: Path | None,
                  stages: Stages) -> dict:
    images, work = tmp / "images", tmp / "work"
    work.mkdir(parents=True)
    names = write_frames(source, images, "", cfg, stages)
    test_names = write_frames(test_source, images, f"{TEST_FOLDER}/", cfg, stages) if test_source else []
    db = work / "database.db"
    o = cfg.sfm
    with stages.stage("features", len(names) + len(test_names), "image") as bar:
        extract_features(db, images, names, o, progress=bar.update)
        if test_names:  # one camera per video
            extract_features(db, images, test_names, o, progress=bar.update)
    photos = not source.is_file()
    matching, matched = match_everything(db, work, names, test_names, cfg, stages, photos)
    checks = time_order(source, db, names, cfg)
    ordered = checks.time_ordered
    # a folder's photos are timed by the numbers in their names (a gap in the numbering is a gap in time)
    times = sequence.folder_times(names) if ordered and photos else None
    run = Labelling(images, work, names, cfg, stages, checks, times, photos=photos)
    if ordered and photos:  # again after each mapping (repair)
        run.stretches = photo_stretches(run, db)
    mapped, fold_steps = map_with_checks(run, db)
    densified, keyframes_at_start = [], len(names)
    for round_ in range(1, cfg.densify_rounds + 1 if source.is_file() else 1):
        with stages.stage("checks", None, "model"):
            steps = steps_left(run, db, mapped.model) + fold_steps
        stretches = densify.troubled_stretches(run.names, registered_names(mapped.model), steps)
        where = [{"frames": [run.names[s.first], run.names[s.last]], "why": s.why} for s in stretches]
        added = more_frames(run, db, source, stretches, matched, keyframes_at_start)
        if not added:
            break
        densified.append({"round": round_, "frames_added": len(added), "stretches": where})
        run = replace(run, work=work / f"densified_{round_}", checks=time_order(source, db, run.names, cfg))
        run.work.mkdir()
        mapped, fold_steps = map_with_checks(run, db, f"/densified_{round_}")
    names, checks = run.names, run.checks
    checks.densified = densified
    model, models, rejected = mapped.model, mapped.models, mapped.rejected
    n_reg = sum(1 for im in model.images.values() if im.has_pose)
    if n_reg < cfg.min_registered * len(names):
        raise LabelError(f"{source}: structure from motion registered only {n_reg} of {len(names)} frames "
                         f"in its largest model (below --min-registered {cfg.min_registered:g}); the frames "
                         "do not overlap enough to reconstruct one scene, or the focal length estimated from "
                         "them is wrong: give the intrinsics (--camera-params) if you know them")
    if not o.camera_params:  # the final model's lens: k1, k2, p1, p2 where mapping had one term
        with stages.stage("lens", None, "step") as bar:
            refine_lens(model, o)
            bar.update(1)
    if test_names:
        with stages.stage("register", len(test_names), "image") as bar:
            model = register_images(db, images, model, test_names, work / "register", o, progress=bar.update)
        if test_source.is_file() and cfg.speed_factor > 0:  # the test video is time-ordered too
            rejected |= sequence.reject_jumps(model, test_names, cfg.speed_factor)
    factor = cfg.speed_factor or sequence.STEP_FACTOR
    with stages.stage("checks", None, "model"):
        steps = steps_left(run, db, model) + fold_steps if ordered else []
    if test_names and test_source.is_file():
        steps += sequence.implausible_steps(model, test_names, factor)
    checks.implausible_steps = sequence.steps_report(steps)
    checks.consistent = not steps
    refuse_if_inconsistent(source, steps, cfg)

    with stages.stage("write", None, "step") as bar:
        scale, R, t, world = world_transform(camera_poses(model), cfg)
        transform_model(model, scale, R, t)
        poses = camera_poses(model)
        units = cfg.units or ("m" if cfg.known_distance else "scaled units" if cfg.scale != 1.0 else "units")
        if test_names:
            train, test = names, test_names
            split_rule = "train: the frames of the main video; test: the frames of --test-video"
        else:
            train, test = block_split(names, cfg.test_block, cfg.test_every,
                                      run.times if source.is_file() else None)  # a densified video
            split_rule = (f"blocks of {cfg.test_block} consecutive frames (in input order); every "
                          f"{cfg.test_every}th block is test")
        train, test = [n for n in train if n in poses], [n for n in test if n in poses]
        # drop unregistered frames from the dataset folder: every image there has a pose
        for name in set(names + test_names) - set(poses):
            (images / name).unlink()
        model_dir = tmp / "sparse" / "0"
        model_dir.mkdir(parents=True)
        model.write(str(model_dir))
        (tmp / "train.txt").write_text("".join(f"{n}\n" for n in train))
        (tmp / "test.txt").write_text("".join(f"{n}\n" for n in test))
        write_pose_list(tmp / "poses.txt", poses, units)
        (tmp / "intrinsics.json").write_text(json.dumps(camera_records(model), indent=1) + "\n")
        reasons = unregistered_reasons(db, names + test_names, model, models, o) | rejected
        report = {
            "source": str(source), "test_source": str(test_source) if test_source else None,
            "fps": cfg.fps, "frames": len(names), "test_frames": len(test_names),
            "registered": sum(n in poses for n in names),
            "test_registered": sum(n in poses for n in test_names),
            "train": len(train), "test": len(test), "split_rule": split_rule,
            "units": units, "world": world, **reconstruction_stats(model),
            "models_found": [r.num_reg_images() for r in models],
            "cameras": camera_records(model), "intrinsics": "given" if o.camera_params else "estimated",
            "matching": matching, "checks": checks.as_report(), "unregistered": reasons,
            "renamed": {name: new for name, new in photo_names(source, test_source).items() if name != new},
            "options": {k: v for k, v in asdict(cfg).items() if k != "sfm"} | {"sfm": asdict(o)},
        }
        if cfg.rrd:
            from reloc.stream.recording import (
                record_reconstruction,  # rerun only when a recording is asked for
            )

            record_reconstruction(model, poses, cfg.rrd, set(test_names))
        bar.update(1)
    if cfg.keep_database:
        store_cameras(db, model)  # the lenses the model was refined with, for COLMAP tools that join the two
        shutil.move(str(db), str(tmp / "database.db"))
    shutil.rmtree(work)
    return report


def photo_names(source: Path, test_source: Path | None) -> dict[str, str]:
    """{file name: name in the dataset} of every photo of the input folders (a test folder's under test/);
    the two differ where a name held white space (keyframes.dataset_names)."""
    out = {}
    for folder, prefix in ((source, ""), (test_source, f"{TEST_FOLDER}/")):
        if folder is not None and folder.is_dir():
            out |= {prefix + name: prefix + new for name, new in names_in_dataset(folder).items()}
    return out


def known_frames_named_as_in_the_dataset(cfg: LabelConfig, source: Path, test_source: Path | None) -> LabelConfig:
    """``--known-distance`` may name a photo by its file name or by its name in the dataset (renamed where
    it held white space): both become the dataset's. A name the folder does not hold is refused before
    any work (a video's keyframe names are only known once it is sampled)."""
    if not cfg.known_distance or not source.is_dir():
        return cfg
    names = photo_names(source, test_source)
    photos = {new: new for new in names.values()} | names
    a, b, metres = cfg.known_distance
    for name in (a, b):
        if name not in photos:
            raise LabelError(f"--known-distance: {name} is not a photo of {source} (its photos are named "
                             f"like {next(iter(photos), '?')})")
    return replace(cfg, known_distance=(photos[a], photos[b], metres))


def label(source: str | Path, out: str | Path, cfg: LabelConfig | None = None,
          test_source: str | Path | None = None) -> dict:
    """Build the dataset folder ``out`` from a video or image folder; returns the report (also written to
    ``out/label.json``). Raises LabelError; on any failure ``out`` is left as it was."""
    cfg = cfg or LabelConfig()
    source, out = Path(source), Path(out)
    for path in (source, test_source):
        if path is not None and not Path(path).exists():
            raise LabelError(f"video or image folder not found: {path}")
    if out.exists() and not cfg.overwrite:
        raise LabelError(f"{out} already exists (use --overwrite to replace it)")
    if cfg.fps <= 0:
        raise LabelError(f"--fps must be positive, got {cfg.fps:g}")
    cfg = known_frames_named_as_in_the_dataset(cfg, source, Path(test_source) if test_source else None)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        report = build_in_a_new_process(source, tmp, cfg, Path(test_source) if test_source else None)
        report["load_average"] = [round(v, 2) for v in os.getloadavg()]
        (tmp / "label.json").write_text(json.dumps(report, indent=1) + "\n")
        if out.exists():  # --overwrite: swap in the new folder, then drop the old one
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
            os.replace(out, old / out.name)
            os.replace(tmp, out)
            shutil.rmtree(old)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report


def build_in_a_new_process(source: Path, tmp: Path, cfg: LabelConfig, test_source: Path | None) -> dict:
    """:func:`build_dataset` in a Python process of its own, so that every labelling starts from the same
    COLMAP state: its random generators, thread pools and whatever it sets up on first use live for the
    whole process. With AVX2 kernels the second labelling in one process gave another model (0.19 units
    on the small walk of the tests; the retrieval chose one pair differently), while the first labelling
    of every process agreed (docs/experiments.md). Costs a few seconds of start-up. The new process
    shows progress bars when this one would (a spawned process starts with logging unconfigured)."""
    context = multiprocessing.get_context("spawn")  # a fork would inherit the caller's COLMAP state
    with ProcessPoolExecutor(max_workers=1, mp_context=context) as pool:
        return pool.submit(build_and_time, source, tmp, cfg, test_source, log.showing_progress()).result()


def build_and_time(source: Path, tmp: Path, cfg: LabelConfig, test_source: Path | None,
                   show_progress: bool = False) -> dict:
    """:func:`build_dataset` with the process set up for it; the report gets the stages' times."""
    cv2.setNumThreads(max(1, cfg.sfm.threads))
    set_colmap_logging(cfg.verbose)
    log.configure(quiet=not show_progress)
    reset_random_state(cfg.sfm.seed)
    stages = Stages()
    try:
        report = build_dataset(source, tmp, cfg, test_source, stages)
    except (SfmError, RuntimeError) as e:  # pycolmap reports its failures as RuntimeError
        raise LabelError(f"{source}: structure from motion failed: {e}") from None
    for key, t in (("seconds", stages.seconds), ("cpu_seconds", stages.cpu_seconds)):
        report[key] = {k: round(v, 2) for k, v in t.items()} | {"total": round(sum(t.values()), 2)}
    return report


# ----------------------------------------------------------------------------- CLI
def format_report(r: dict, out: Path) -> str:
    lines = [f"wrote {out}",
             f"  frames registered: {r['registered']} / {r['frames']}"
             + (f"   test video: {r['test_registered']} / {r['test_frames']}" if r["test_frames"] else ""),
             f"  split: {r['train']} train / {r['test']} test ({r['split_rule']})",
             (f"  3D points: {r['points3D']}   mean reprojection error: "
              f"{r['mean_reprojection_error_px']:.3f} px   mean track length: {r['mean_track_length']:.2f}"),
             (f"  units: {r['units']}   up: {r['world']['up_axis'] or 'as reconstructed'}"
              f"   models found: {r['models_found']}"),
             *(f"  lens ({r['intrinsics']}, camera {c['camera_id']}): {c['model']} {c['params_info']} = "
               + ", ".join(f"{v:.4g}" for v in c["params"]) for c in r["cameras"]),
             "  wall time: " + ", ".join(f"{k} {v:.1f}s" for k, v in r["seconds"].items()),
             "  CPU time:  " + ", ".join(f"{k} {v:.1f}s" for k, v in r["cpu_seconds"].items())
             + f"   (load average {' '.join(map(str, r['load_average']))})"]
    checks = r["checks"]
    if checks["time_ordered"]:
        pairs, steps = checks["long_range_pairs"], checks["implausible_steps"]
        lines.append(f"  time order ({checks['order']}): of the long-range pairs, {pairs['checked']} "
                     f"checked against the near neighbours and {pairs['contradicted']} that contradicted "
                     f"them removed; {pairs['unverifiable_kept']} could not be checked and "
                     f"{pairs['between_pieces_kept']} join pieces of the chain: kept")
        if "chain_model_used" in checks:
            lines.append("  the full model folded onto itself: the near neighbours' model (no loop closures) "
                         "was written instead")
        for d in checks.get("densified") or []:
            lines.append(f"  densified (round {d['round']}): {d['frames_added']} frame(s) added in "
                         + ", ".join(f"{s['frames'][0]}..{s['frames'][1]}" for s in d["stretches"]))
        lines.append("  every step between consecutive frames is plausible" if not steps else
                     f"  {len(steps)} implausible step(s) left (--allow-inconsistent)")
    else:
        lines.append("  time order: not used (an image folder is not assumed to be a walk)")
    if r.get("renamed"):
        first, new = next(iter(r["renamed"].items()))
        lines.append(f"  {len(r['renamed'])} photo(s) renamed, white space in a name made \"_\" (COLMAP's and the "
                     f"pose lists' fields are separated by spaces), e.g. \"{first}\" -> {new}: label.json -> renamed")
    reasons = r["unregistered"]
    if reasons:
        lines.append(f"  not registered ({len(reasons)}):")
        lines += [f"    {n} x {why}" for why, n in Counter(reasons.values()).most_common()]
    return "\n".join(lines)


