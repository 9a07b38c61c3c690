"""Evaluate a checkpoint on a dataset split (the library behind ``python -m reloc.evaluate``): median /
mean / p90 position and rotation errors, the fraction of frames within thresholds, frames per second,
and the paper's nearest-neighbour baseline (the pose of the training image whose 2048-d localization
feature is nearest); ``plot_cumulative`` draws the cumulative histograms.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from reloc.datasets import Dataset, open_dataset
from reloc.geometry import Pose, pose_errors
from reloc.log import progress
from reloc.metrics import THRESHOLDS, error_summary, threshold_key
from reloc.outputs import save_figure
from reloc.posenet.checkpoint import Checkpoint, load_checkpoint
from reloc.posenet.predict import Prediction, Predictor
from reloc.posenet.preprocess import load_rgb


def predict_dataset(predictor: Predictor, dataset: Dataset, crops: str, n_crops: int,
                    batch_size: int = 16) -> tuple[list[Prediction], float]:
    """Predictions for every frame and the model's throughput (frames/s, image decoding excluded)."""
    preds: list[Prediction] = []
    seconds = 0.0
    step = batch_size if crops == "center" else 1
    for i in progress(range(0, len(dataset), step), desc=f"evaluating ({crops})", leave=False):
        images = [load_rgb(f.image_path) for f in dataset.frames[i:i + step]]
        t0 = time.perf_counter()
        preds += predictor.predict(images, crops, n_crops)
        seconds += time.perf_counter() - t0
    return preds, len(dataset) / max(seconds, 1e-9)


def nearest_neighbour_poses(query_features: np.ndarray, train_features: np.ndarray,
                            train_positions: np.ndarray, train_quaternions: np.ndarray) -> list[Pose]:
    """Pose of the training image with the nearest (cosine) localization feature."""
    def unit(a):
        return a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)

    nearest = np.argmax(unit(query_features) @ unit(train_features).T, axis=1)
    return [Pose(train_positions[j], train_quaternions[j]) for j in nearest]


def train_features_of(ckpt: Checkpoint, predictor: Predictor, dataset_path: Path):
    """Training features stored in the checkpoint, or computed from the frames it learned from."""
    if ckpt.train_features is not None:
        return ckpt.train_features, ckpt.train_positions, ckpt.train_quaternions
    train_set = open_dataset(dataset_path, ckpt.train_split)
    preds, _ = predict_dataset(predictor, train_set, "center", 1)
    return np.stack([p.feature for p in preds]), train_set.positions, train_set.quaternions


def evaluate(model_path: str | Path, dataset_path: str | Path, split: str = "test", crops: str = "center",
             n_crops: int = 128, baseline: str | None = None, bf16: bool = False,
             backend: str = "auto", device: str = "cpu") -> dict:
    ckpt = load_checkpoint(model_path)
    dataset = open_dataset(dataset_path, split)
    predictor = Predictor.from_checkpoint(ckpt, bf16, backend, model_path, device=device)
    truth = [f.pose for f in dataset.frames]
    preds, fps = predict_dataset(predictor, dataset, crops, n_crops)
    pos, rot = pose_errors([p.pose for p in preds], truth)
    result = {
        "model": str(model_path), "dataset": str(dataset_path), "split": split, "crops": crops,
        "n_crops": n_crops if crops == "dense" else 1, "units": dataset.units, "n_frames": len(dataset),
        "backend": predictor.backend_name,
        **error_summary(pos, rot), "fps": fps, "ms_per_frame": 1000.0 / fps,
        "frames": [{"name": f.name, "position_error": float(p), "rotation_error": float(r)}
                   for f, p, r in zip(dataset.frames, pos, rot)],
    }
    if baseline == "nn":
        feats, tpos, tquat = train_features_of(ckpt, predictor, Path(dataset_path))
        nn_poses = nearest_neighbour_poses(np.stack([p.feature for p in preds]), feats, tpos, tquat)
        npos, nrot = pose_errors(nn_poses, truth)
        result["baseline_nn"] = {**error_summary(npos, nrot),
                                 "position_errors": npos.tolist(), "rotation_errors": nrot.tolist()}
    return result


def format_table(result: dict) -> str:
    u = result["units"]
    rows = [("PoseNet (" + result["crops"] + (f", {result['n_crops']} crops" if result["crops"] == "dense" else "")
             + ")", result)]
    if "baseline_nn" in result:
        rows.insert(0, ("nearest neighbour (2048-d feature)", result["baseline_nn"]))
    head = (f"{'method':38s} {'pos med':>8s} {'rot med':>8s} {'pos mean':>8s} {'rot mean':>8s} "
            f"{'pos p90':>8s} {'rot p90':>8s} " + " ".join(f"{f'{p:g}{u[0]},{r:g}°':>9s}" for p, r in THRESHOLDS))
    lines = [(f"{result['dataset']} [{result['split']}], {result['n_frames']} frames; positions in {u}, "
              "rotations in degrees"), head]
    for name, r in rows:
        lines.append(f"{name:38s} {r['position_median']:8.3f} {r['rotation_median']:8.2f} {r['position_mean']:8.3f} "
                     f"{r['rotation_mean']:8.2f} {r['position_p90']:8.3f} {r['rotation_p90']:8.2f} "
                     + " ".join(f"{100 * r[threshold_key(p, q)]:8.1f}%" for p, q in THRESHOLDS))
    lines.append(f"model speed ({result.get('backend', 'torch')}): {result['fps']:.1f} frames/s "
                 f"({result['ms_per_frame']:.1f} ms/frame, decoding excluded)")
    return "\n".join(lines)


def plot_cumulative(results: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path, units: str) -> Path:
    """Cumulative error histograms (paper Fig. 6 style), position and rotation side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name, (pos, rot) in results.items():
        for ax, err in zip(axes, (pos, rot)):
            e = np.sort(np.asarray(err))
            ax.plot(e, np.arange(1, len(e) + 1) / len(e), label=name)
    axes[0].set_xlabel(f"position error ({units})")
    axes[1].set_xlabel("rotation error (°)")
    for ax in axes:
        ax.set_ylabel("fraction of frames")
        ax.set_ylim(0, 1)
        ax.set_xlim(left=0)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)


