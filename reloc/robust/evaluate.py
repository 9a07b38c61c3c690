"""The robustness table: PoseNet (centre crop), PoseNet + Kalman filter, the SIFT peer and PoseNet + map
on every corruption and level of a test split.

Methods (keys of ``results``):
  * ``posenet``: one centre crop per frame, one frame at a time (as in streaming);
  * ``posenet_kalman``: the same predictions through reloc.stream.pose_filter's Kalman filter set up as
    ``reloc.run`` sets it up (incl. PoseNet's per-frame confidence), run along the test split's
    sequential stretches (restarted at each);
  * ``sift``: the structure-based peer: each frame on its own localised against the model's map
    (reloc.stream.refine.MapLocalizer: SIFT, retrieval by PoseNet's feature, PnP); its time per query includes
    the PoseNet forward pass. A query it cannot register counts as a failure with infinite error;
  * ``posenet_map``: PoseNet + map, as reloc.run refines a frame it has no track for: the map's pose
    where the frame registers, PoseNet's where it does not.

Success means within ``SUCCESS`` (1 unit and 10°). Medians with more than half the queries failed
are infinite (``null`` in JSON). ``ms_per_query`` is the median wall time per query, ``cpu_ms_per_query``
the median CPU time of the process (both threads) per query.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from reloc.datasets import open_dataset
from reloc.datasets.lens import Camera
from reloc.geometry import Pose, pose_errors
from reloc.log import progress
from reloc.posenet.checkpoint import Checkpoint, load_checkpoint
from reloc.posenet.predict import Prediction, Predictor
from reloc.posenet.preprocess import load_rgb
from reloc.robust.corruptions import SEVERITIES
from reloc.robust.make import CLEAN, corrupt_clip
from reloc.robust.sequences import frame_numbers, stretches
from reloc.stream.map_store import Map, build_map_for_model, folder_bytes, is_current_map, map_folder_for
from reloc.stream.pose_filter import posenet_noise
from reloc.stream.refine import MapLocalizer

SUCCESS = (1.0, 10.0)  # (position in dataset units, rotation in degrees)


@dataclass
class RobustConfig:
    corruptions: list[str]
    levels: list[int] = field(default_factory=lambda: list(SEVERITIES))
    seed: int = 0
    peer: str | None = "sift"  # or None: PoseNet only
    peer_every: int = 1  # the map methods localise every Nth test frame (they are the slow ones)
    kalman: bool = True
    fps: float = 10.0  # the rate the filter assumes between consecutive frames
    bf16: bool = False
    backend: str = "auto"  # reloc.posenet.predict.BACKENDS
    device: str = "cpu"  # reloc.posenet.device: where PoseNet runs


# ----------------------------------------------------------------------------- statistics
def clock() -> np.ndarray:
    """(wall, CPU) seconds. Wall time per query is what a user waits on a quiet machine; the process's CPU
    time (both threads) is not inflated when other jobs share the CPUs."""
    return np.array([time.perf_counter(), time.process_time()])


def summarize(
    pos: np.ndarray, rot: np.ndarray, times: np.ndarray, registered: np.ndarray | None = None
) -> dict:
    """The stable keys of one (method, corruption, level) cell; failures carry infinite errors.
    ``times``: (n, 2) wall and CPU seconds per query."""
    ok = (pos <= SUCCESS[0]) & (rot <= SUCCESS[1])
    out = {
        "position_median": float(np.median(pos)),
        "rotation_median": float(np.median(rot)),
        "success_rate": float(ok.mean()),
        # Medians: a query preempted by another job on the machine should not set the typical latency.
        "ms_per_query": 1000.0 * float(np.median(times[:, 0])),
        "cpu_ms_per_query": 1000.0 * float(np.median(times[:, 1])),
        "ms_per_query_mean": 1000.0 * float(np.mean(times[:, 0])),
        "n_queries": len(pos),
    }
    if registered is not None:
        out["registration_rate"] = float(registered.mean())
        for key, errors in (("position_median_registered", pos), ("rotation_median_registered", rot)):
            out[key] = float(np.median(errors[registered])) if registered.any() else float("inf")
    return out


def errors_with_failures(poses: list[Pose | None], truth: list[Pose]) -> tuple[np.ndarray, np.ndarray]:
    pos = np.full(len(truth), np.inf)
    rot = np.full(len(truth), np.inf)
    idx = [i for i, p in enumerate(poses) if p is not None]
    if idx:
        pos[idx], rot[idx] = pose_errors([poses[i] for i in idx], [truth[i] for i in idx])
    return pos, rot


# ----------------------------------------------------------------------------- methods
def posenet_predictions(predictor: Predictor, images: list[np.ndarray]) -> tuple[list, np.ndarray]:
    """One frame at a time, timed (preprocessing + forward pass)."""
    preds, times = [], []
    for image in images:
        t0 = clock()
        preds.append(predictor.predict_center([image])[0])
        times.append(clock() - t0)
    return preds, np.array(times)


def kalman_poses(
    ckpt: Checkpoint, preds: list[Prediction], names: list[str], fps: float
) -> tuple[list[Pose], np.ndarray]:
    """Filter each sequential stretch from its own start, as ``reloc.run`` streams it; returns poses and
    (wall, CPU) seconds per frame."""
    from types import SimpleNamespace

    from reloc.stream.relocalize import make_confidence, make_filter

    numbers = frame_numbers(names)
    out: list[Pose] = []
    times = []
    for stretch in stretches(names):
        # exactly as reloc.run sets them up for ``fps`` frames per second (noise from the scene extent, the
        # training walk's motion and each frame's feature distance to the training images)
        pose_filter, confidence = make_filter(ckpt, SimpleNamespace(fps=fps), 1, None), make_confidence(ckpt)
        for pred, n in zip(preds[stretch], numbers[stretch]):
            t0 = clock()
            noise = posenet_noise(pose_filter, pred.confidence, pred.feature, confidence)
            out.append(pose_filter.step(pred.pose, float(n) / fps, noise=noise).pose)
            times.append(clock() - t0)
    return out, np.array(times)


def map_answers(localizer: MapLocalizer, images: list[np.ndarray], preds: list[Prediction],
                camera: Camera) -> list[tuple[Pose | None, np.ndarray]]:
    """Each frame on its own against the map: (pose or None, (wall, CPU) seconds of the localisation)."""
    out = []
    for image, pred in zip(images, preds, strict=True):
        t0 = clock()
        solution, _, _ = localizer.localize(*localizer.working_view(image, camera), pred.feature)
        out.append((None if solution is None else solution.pose, clock() - t0))
    return out


# ----------------------------------------------------------------------------- the run
def run_robustness(
    model_path: str | Path,
    dataset_path: str | Path,
    split: str,
    config: RobustConfig,
    map_dir: str | Path | None = None,
) -> dict:
    model_path, dataset_path = Path(model_path), Path(dataset_path)
    load_at_start, t_start = os.getloadavg()[0], time.perf_counter()
    ckpt = load_checkpoint(model_path)
    test = open_dataset(dataset_path, split)
    predictor = Predictor.from_checkpoint(ckpt, config.bf16, config.backend, model_path, device=config.device)
    names = [f.name for f in test.frames]
    truth = [f.pose for f in test.frames]
    clean_images = [load_rgb(f.image_path) for f in test.frames]

    localizer, peer_info = None, {}
    if config.peer == "sift":
        map_dir = Path(map_dir) if map_dir else map_folder_for(model_path)
        build = {"reused": is_current_map(map_dir)}
        if not build["reused"]:
            t0 = time.perf_counter()
            build_map_for_model(dataset_path, model_path, map_dir)
            build["seconds"] = time.perf_counter() - t0
        the_map = Map.load(map_dir, model_path)
        localizer = MapLocalizer(the_map)
        camera = the_map.camera if test.intrinsics is None else Camera(test.intrinsics, the_map.camera.distortion)
        peer_info = {"map_dir": str(map_dir), "map_build": build, "config": the_map.info.get("config", {}),
                     "map_folder_bytes": folder_bytes(map_dir), "map_ram_bytes": the_map.size_bytes,
                     "map_points3D": len(the_map.points3D), "map_observations": len(the_map.point_index),
                     "retrieve": localizer.config.retrieve}
    peer_idx = np.arange(0, len(test), max(1, config.peer_every))

    results: dict = {}  # method (in the order of ``cells``) -> corruption -> level -> summary
    per_frame: dict = {}
    conditions = [(CLEAN, 0)] + [(c, s) for c in config.corruptions for s in config.levels]
    for corruption, level in progress(conditions, desc="robustness"):
        images, _ = corrupt_clip(clean_images, corruption, level, config.seed, test.intrinsics)
        preds, net_times = posenet_predictions(predictor, images)
        cells = {"posenet": (errors_with_failures([p.pose for p in preds], truth), net_times, None)}
        if config.kalman:
            filtered, filter_times = kalman_poses(ckpt, preds, names, config.fps)
            cells["posenet_kalman"] = (errors_with_failures(filtered, truth), net_times + filter_times, None)
        if localizer is not None:
            answers = map_answers(localizer, [images[i] for i in peer_idx], [preds[i] for i in peer_idx], camera)
            poses = [pose for pose, _ in answers]
            registered = np.array([pose is not None for pose in poses])
            times = np.array([t for _, t in answers]) + net_times[peer_idx]  # retrieval needs PoseNet's feature
            peer_truth = [truth[i] for i in peer_idx]
            cells["sift"] = (errors_with_failures(poses, peer_truth), times, registered)
            fused = [pose or preds[i].pose for pose, i in zip(poses, peer_idx)]
            cells["posenet_map"] = (errors_with_failures(fused, peer_truth), times, registered)
        for method, ((pos, rot), times, registered) in cells.items():
            cell = summarize(pos, rot, times, registered)
            results.setdefault(method, {}).setdefault(corruption, {})[str(level)] = cell
            per_frame.setdefault(method, {}).setdefault(corruption, {})[str(level)] = {
                "position_errors": pos.tolist(),
                "rotation_errors": rot.tolist(),
            }

    n_params = sum(
        t.numel() * t.element_size() for t in list(ckpt.model.parameters()) + list(ckpt.model.buffers())
    )
    return {
        "model": str(model_path),
        "dataset": str(dataset_path),
        "split": split,
        "units": test.units,
        "n_frames": len(test),
        "success_threshold": {"position": SUCCESS[0], "rotation_deg": SUCCESS[1]},
        "config": asdict(config),
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        # Timings are only comparable on a quiet machine: the 1-minute load average says how quiet it was.
        "load_average": {"start": load_at_start, "end": os.getloadavg()[0]},
        "wall_seconds": time.perf_counter() - t_start,
        "stretches": [[s.start, s.stop] for s in stretches(names)],
        "methods": {
            "posenet": {
                "model_file_bytes": model_path.stat().st_size,
                "parameter_bytes": int(n_params),
                "n_queries": len(test),
            },
            **({"posenet_kalman": {"n_queries": len(test)}} if config.kalman else {}),
            **(
                {m: {**peer_info, "n_queries": len(peer_idx), "query_indices": peer_idx.tolist()}
                 for m in ("sift", "posenet_map")}
                if localizer is not None
                else {}
            ),
        },
        "results": results,
        "per_frame": per_frame,
    }


def to_json(result: dict) -> str:
    """JSON with infinite errors written as null (strict JSON has no Infinity)."""

    def clean(x):
        if isinstance(x, float) and not np.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, list):
            return [clean(v) for v in x]
        return x

    return json.dumps(clean(result), indent=1)
