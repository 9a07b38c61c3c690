"""Labelling on the development captures (docs/devset.md): does ``reloc.label`` label places it was not
tuned on, as a user would run it?

    python pipelines/label_devset.py [--root /work/devdata] [--names beer_video,fox,desk_bottle,beer]
    python pipelines/label_devset.py --names lab_room      # the held-out capture: once, after tuning
    ... --pycolmap     # also plain pycolmap (extract, exhaustive matching, incremental mapping) on each
                       # image folder, in the same run: the baseline a ring of stills must reach

Each capture is labelled with the default options (intrinsics estimated) into ``--out/NAME``; its poses are
aligned to the capture's reference poses by a similarity (Umeyama) and reported as frames registered,
camera-centre RMSE in % of the extent (largest side of the reference centres' bounding box), frames within
2 % of it, rotation difference median / max, and wall time; a refusal is reported with its reason. The
video (``beer_video``: ``Beer.mp4`` of the beer capture's repository, 30 fps, whose reference images are its
frames 0, 10, 20, ...) is compared at each keyframe's frame number, the reference interpolated between its
two nearest images (a third of a second apart), and also at the keyframes that are reference images
themselves (the interpolation's own error: the reference interpolated across 20 frames misses its own
middle image by 0.96° (median) on beer). Acceptance (issue 31): >= 95 % registered, RMSE <= 1 %,
rotation median <= 1°.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

import numpy as np
from common import ROOT, cpu_model

from reloc.datasets import open_dataset
from reloc.geometry import Pose, pose_from_world_to_camera, rotation_error_deg, umeyama_sim3
from reloc.label.densify import frame_number
from reloc.label.keyframes import IMAGE_SUFFIXES, natural_key
from reloc.label.pipeline import LabelConfig, LabelError, label

TUNING = ("beer_video", "fox", "desk_bottle", "beer", "temple_ring", "temple_sparse_ring")
HELD_OUT = ("lab_room", "dino_ring", "dino_sparse_ring")


@dataclass(frozen=True)
class Capture:
    source: str  # the input, relative to --root: a video or an image folder
    reference: str  # the folder with the reference poses (docs/devset.md)
    kind: str
    reference_frame_step: int = 0  # a video: reference image k is video frame k * step
    middlebury: bool = False  # the reference is a Middlebury *_par.txt in the image folder (K, R, t per image)


CAPTURES = {
    "beer_video": Capture("beer_video/Beer.mp4", "beer", "phone video of an object, 720x1280, 30 fps", 10),
    "fox": Capture("fox/images", "fox", "orbit of stills (video frames), 1080x1920"),
    "desk_bottle": Capture("desk_bottle/images", "desk_bottle", "arc of stills (video frames), 946x532"),
    "beer": Capture("beer/images", "beer", "orbit of stills (every 10th video frame), 720x1280"),
    # the 170 photos as taken (input/): the reference's 128 undistorted copies (images/) differ in size
    "lab_room": Capture("lab_room/input", "lab_room", "indoor walk in bursts of stills, 1109x1479"),
    # Middlebury multi-view stereo rings (Seitz et al. 2006; /work/devdata/RING_SOURCES.md): a gantry's
    # photos on a ring around a small object, 640x480; the sparse rings are 16 of the full rings' photos
    "temple_ring": Capture("temple_ring", "temple_ring", "ring of 47 stills of a plaster temple, 640x480",
                           middlebury=True),
    "temple_sparse_ring": Capture("temple_sparse_ring", "temple_sparse_ring",
                                  "ring of 16 stills of the temple, 640x480", middlebury=True),
    "dino_ring": Capture("dino_ring", "dino_ring", "ring of 48 stills of a textureless dinosaur, 640x480",
                         middlebury=True),
    "dino_sparse_ring": Capture("dino_sparse_ring", "dino_sparse_ring", "ring of 16 stills of the dinosaur",
                                middlebury=True),
}


def reference_poses(root: Path, capture: Capture) -> dict[str, Pose]:
    if capture.middlebury:
        return middlebury_poses(root / capture.reference)
    return {Path(f.name).name: f.pose for f in open_dataset(root / capture.reference, "all").frames}


def middlebury_poses(folder: Path) -> dict[str, Pose]:
    """``NAME_par.txt``: a count, then per image ``name k11..k33 r11..r33 t1 t2 t3`` with x = K [R t] X."""
    (par,) = folder.glob("*_par.txt")
    poses = {}
    for line in par.read_text().split("\n")[1:]:
        if line.strip():
            name, *v = line.split()
            v = np.array(v, float)
            poses[name] = pose_from_world_to_camera(v[9:18].reshape(3, 3), v[18:21])
    return poses


def interpolated(a: Pose, b: Pose, t: float) -> Pose:
    """Position lerp and rotation slerp between two reference poses."""
    qa, qb = a.quaternion, b.quaternion if a.quaternion @ b.quaternion >= 0 else -b.quaternion
    angle = np.arccos(np.clip(qa @ qb, -1.0, 1.0))
    if angle < 1e-9:
        q = qa
    else:
        q = (np.sin((1 - t) * angle) * qa + np.sin(t * angle) * qb) / np.sin(angle)
    return Pose((1 - t) * a.position + t * b.position, q)


def video_reference(reference: dict[str, Pose], step: int, names: list[str]) -> dict[str, Pose]:
    """Reference poses at our keyframes' frame numbers (``frame_000123.jpg``), where two reference images
    surround them."""
    by_frame = {int(Path(n).stem) * step: p for n, p in reference.items()}
    out = {}
    for name in names:
        f = frame_number(name)
        before, after = f - f % step, f - f % step + step
        if f in by_frame:
            out[name] = by_frame[f]
        elif before in by_frame and after in by_frame:
            out[name] = interpolated(by_frame[before], by_frame[after], (f - before) / step)
    return out


def reference_pieces(reference: dict[str, Pose], fold_deg: float = 90.0) -> list[list[str]]:
    """The reference in name (= time) order, cut where two consecutive images turn more than ``fold_deg``:
    beer's own COLMAP model turns 167-174° three times between video frames a third of a second apart
    (the can looks the same from opposite sides), so its pieces are compared each on its own."""
    names = sorted(reference, key=natural_key)
    pieces = [[names[0]]]
    for a, b in pairwise(names):
        if rotation_error_deg(reference[a], reference[b]) > fold_deg:
            pieces.append([])
        pieces[-1].append(b)
    return pieces


def frames_between(piece: list[str], step: int) -> set[str]:
    """Our keyframe names of the video frames a reference piece spans."""
    first, last = (int(Path(n).stem) * step for n in (piece[0], piece[-1]))
    return {f"frame_{f:06d}.jpg" for f in range(first, last + 1)}


def compare(ours: dict[str, Pose], reference: dict[str, Pose], frames: int,
            pieces: list[list[str]] | None = None, extent: float | None = None,
            exact: set[str] | None = None) -> dict:
    """Our poses against the reference after a similarity over the frames both have (one per piece of a
    reference that folds, pieces with fewer than 3 common frames left out). ``exact``: the frames whose
    reference pose is a reference image's own (a video's others are interpolated), also reported alone."""
    err, rot, names = [], [], []
    for piece in pieces or [sorted(reference)]:
        common = sorted(set(ours) & set(piece))
        if len(common) < 3:
            continue
        A = np.array([ours[n].position for n in common])
        B = np.array([reference[n].position for n in common])
        sim = umeyama_sim3(A, B)
        err += list(np.linalg.norm(sim.apply_points(A) - B, axis=1))
        rot += [rotation_error_deg(sim.apply_pose(ours[n]), reference[n]) for n in common]
        names += common
    err, rot = np.array(err), np.array(rot)
    extent = extent or float(np.ptp(np.array([p.position for p in reference.values()]), axis=0).max())
    rmse = float(np.sqrt((err**2).mean()))
    out = {"frames": frames, "registered": len(ours), "compared": len(names),
           "reference_pieces": len(pieces or [0]),
           "registered_pct": 100 * len(ours) / frames, "rmse_pct_extent": 100 * rmse / extent,
           "within_2pct": int((err <= 0.02 * extent).sum()), "extent": extent,
           "rotation_median_deg": float(np.median(rot)), "rotation_max_deg": float(rot.max())}
    out["pass"] = bool(out["registered_pct"] >= 95 and out["rmse_pct_extent"] <= 1
                       and out["rotation_median_deg"] <= 1)
    if exact is not None:
        at = [r for r, n in zip(rot, names) if n in exact]
        out["at_reference_images"] = len(at)
        out["rotation_median_at_reference_images_deg"] = float(np.median(at)) if at else None
    return out


def label_capture(root: Path, name: str, out: Path, cfg: LabelConfig) -> dict:
    capture = CAPTURES[name]
    t0 = time.perf_counter()
    try:
        report = label(root / capture.source, out, cfg)
    except LabelError as e:
        return {"name": name, "refused": str(e), "seconds": time.perf_counter() - t0}
    original = {new: old for old, new in report.get("renamed", {}).items()}  # back to the reference's names
    ours = {}
    for frame in open_dataset(out, "all").frames:
        photo = Path(frame.name).name
        ours[original.get(photo, photo)] = frame.pose
    reference = reference_poses(root, capture)
    pieces, extent = None, float(np.ptp(np.array([p.position for p in reference.values()]), axis=0).max())
    exact = None
    if capture.reference_frame_step or name == "beer":
        pieces = reference_pieces(reference)
    if capture.reference_frame_step:
        keyframes = [p.name for p in sorted((out / "images").iterdir()) if p.is_file()]
        step = capture.reference_frame_step
        pieces = [sorted(video_reference(reference, step, keyframes).keys() & frames_between(piece, step))
                  for piece in pieces]
        exact = {n for n in keyframes if frame_number(n) % step == 0}
        reference = video_reference(reference, step, keyframes)
    result = compare(ours, reference, report["frames"], pieces, extent, exact)
    return {"name": name, **result, "seconds": time.perf_counter() - t0, "stages": report["seconds"],
            "checks": {k: report["checks"].get(k) for k in ("consistent", "stretched_runs_regrown",
                                                            "chain_model_used", "densified", "second_opinion")
                       if k in report["checks"]}}


def plain_pycolmap(root: Path, name: str, work: Path, threads: int) -> dict:
    """COLMAP as a user would run it on the folder: SIFT, exhaustive matching, incremental mapping, one
    camera; the largest model compared like ours."""
    import pycolmap

    capture = CAPTURES[name]
    images = root / capture.source
    work.mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    t0 = time.perf_counter()
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    pycolmap.extract_features(str(db), str(images), camera_mode=pycolmap.CameraMode.SINGLE,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    pycolmap.match_exhaustive(str(db), matching_options=matching, device=pycolmap.Device.cpu)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = threads
    models = pycolmap.incremental_mapping(str(db), str(images), str(work / "sparse"), options=options)
    seconds = time.perf_counter() - t0
    frames = sum(1 for p in images.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not models:
        return {"name": f"{name} (pycolmap)", "refused": "no model", "seconds": seconds}
    largest = max(models.values(), key=lambda r: r.num_reg_images())
    from reloc.colmap import camera_poses

    result = compare(camera_poses(largest), reference_poses(root, capture), frames)
    return {"name": f"{name} (pycolmap)", **result, "seconds": seconds,
            "models": sorted((r.num_reg_images() for r in models.values()), reverse=True)}


def row(r: dict) -> str:
    if "refused" in r:
        why = r["refused"].splitlines()[0][:110]
        return f"| {r['name']} | refused: {why} | | | | | {r['seconds']:.0f} |"
    return (f"| {r['name']} | {r['registered']} / {r['frames']} ({r['registered_pct']:.0f} %) | "
            f"{r['rmse_pct_extent']:.2f} % | {r['within_2pct']} | {r['rotation_median_deg']:.2f}° / "
            f"{r['rotation_max_deg']:.1f}°{at_reference_images(r)} | {'pass' if r['pass'] else 'FAIL'} | "
            f"{r['seconds']:.0f} |")


def at_reference_images(r: dict) -> str:
    """A video's rotation median over the keyframes that are reference images themselves (no interpolation)."""
    if r.get("rotation_median_at_reference_images_deg") is None:
        return ""
    return f" ({r['rotation_median_at_reference_images_deg']:.2f}° at the {r['at_reference_images']} reference images)"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=Path("/work/devdata"))
    p.add_argument("--names", default=",".join(TUNING), help=f"of {', '.join(CAPTURES)}")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "label-devset")
    p.add_argument("--threads", type=int, help="reloc.label --threads (default: its own)")
    p.add_argument("--pycolmap", action="store_true", help="also plain pycolmap on each image folder")
    args = p.parse_args()
    names = [n for n in args.names.split(",") if n]
    unknown = [n for n in names if n not in CAPTURES]
    if unknown:
        p.error(f"unknown capture {unknown[0]} (known: {', '.join(CAPTURES)})")
    cfg = LabelConfig(overwrite=True)
    if args.threads:
        cfg.sfm.threads = args.threads
    print(f"CPU: {cpu_model()}, {time.strftime('%Y-%m-%d')}")
    print("| capture | registered | centre RMSE (% extent) | within 2 % | rotation median / max | "
          "acceptance | seconds |\n|---|---|---|---|---|---|---|", flush=True)
    results = []
    for name in names:
        results.append(label_capture(args.root, name, args.out / name, cfg))
        print(row(results[-1]), flush=True)
        if args.pycolmap and (args.root / CAPTURES[name].source).is_dir():
            work = Path(tempfile.mkdtemp(prefix=f"pycolmap-{name}-"))
            try:
                results.append(plain_pycolmap(args.root, name, work, cfg.sfm.threads))
            finally:
                shutil.rmtree(work, ignore_errors=True)
            print(row(results[-1]), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
