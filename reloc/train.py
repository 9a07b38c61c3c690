"""Train PoseNet on a dataset folder: ``python -m reloc.train DATASET --out runs/NAME``.

Data flow: dataset frames -> images resized once (squashed to 184x184) and kept in memory -> per step a
synthetic camera turn (ViewRotation) + random 160 crop + photometric jitter -> PoseNet -> beta (or
learned) loss, plus the anchor classification loss of the default anchor head -> optimiser.
The checkpoint ``OUT/model.pt`` is rewritten atomically after every epoch; ``--resume`` continues it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

import reloc
from reloc.checkpoint import Checkpoint, CheckpointError, load_checkpoint, read_payload, save_checkpoint
from reloc.cli import (
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    run_main,
    unit_interval,
)
from reloc.datasets import Dataset, DatasetError, Intrinsics, MissingSplitError, open_dataset
from reloc.geometry import (
    crop_camera_rotation,
    pose_errors,
    quat_multiply,
    quat_to_rotmat,
    random_view_rotation,
)
from reloc.losses import make_loss
from reloc.model import AUX_WEIGHT, BACKBONES, PoseNet
from reloc.novel_views import NovelViewConfig, NovelViews
from reloc.predict import Predictor, autocast, native_bf16
from reloc.preprocess import (
    ImageReadError,
    PreprocessConfig,
    Preprocessor,
    crop_centre_shift,
    focal_in_resized,
    load_rgb,
    mean_image,
    random_offset,
    rotate_view,
)
from reloc.view_bank import ViewBank


@dataclass
class TrainConfig:
    backbone: str = "efficientnet_lite0"
    pretrained: bool = True
    epochs: int = 90
    batch_size: int = 16
    optimizer: str = "adam"  # or "sgd" (paper: momentum 0.9)
    lr: float = 1e-3  # head; the backbone gets lr * backbone_lr_factor
    backbone_lr_factor: float = 0.3
    lr_step: int = 0  # divide the lr by 10 every lr_step epochs (paper: 80); 0 = at 2/3 and 9/10 of training
    weight_decay: float = 1e-5
    loss: str = "beta"  # or "learned" (Kendall & Cipolla 2017)
    beta: float = 0.0  # 0 = derived from the scene: beta_per_unit_extent * spatial extent
    beta_per_unit_extent: float = 0.6  # rooftop: extent 13.6 units -> beta 8
    freeze: int = 8  # freeze the stem and the first N of 16 MBConv blocks (efficientnet_lite0)
    # bfloat16 autocast: 1.5x faster steps on a CPU with AMX, 1.2x slower on one without: on where it helps
    bf16: bool = field(default_factory=native_bf16)
    dropout: float = 0.2
    bn_momentum: float = 0.1
    spatial_grid: int = 0  # 0 = global average pooling (paper); k = keep a k x k grid of the feature map
    # position = the most likely of this many anchors spread over the training cameras (AnchorPositionHead;
    # at most one per camera: rooftop's 232 training cameras are all anchors); 0 = affine regressor (paper)
    anchors: int = 256
    anchor_sigma: float = 0.0  # soft anchor targets: Gaussian this many anchor spacings wide; 0 = nearest only
    anchor_offsets: bool = False  # refine the chosen anchor by a regressed offset (Saha et al.): it overfits
    anchor_smoothing: float = 0.2  # label smoothing of the anchor classification (caps over-confident logits)
    ema: float = 0.0  # publish an exponential moving average of the weights with this decay per step; 0 = off
    feature_norm: bool = False  # regress from the unit-length localization feature (see PoseRegressor)
    jitter: float = 0.2  # brightness/contrast/saturation jitter strength (0 = off)
    zoom: float = 1.0  # random focal-length change of the training crops, up to this factor either way; 1 = off
    mean_image: bool = False  # subtract the per-scene mean image (paper) instead of the ImageNet mean
    # 184/160 instead of the paper's 256/224: a step costs half as much, which is what lets 90 epochs fit
    # in 20 minutes on a 2-core CPU without AMX (see docs/experiments.md)
    short_side: int = 184
    crop_size: int = 160
    squash: bool = True  # keep the whole field of view (see PreprocessConfig.squash)
    crop_rotation: bool = False  # label off-centre crops with the rotated virtual camera (needs intrinsics)
    novel_views: int = 0  # synthetic views per training frame from other positions (reloc.novel_views)
    view_rotation: float = 20.0  # synthetic camera turns up to this many degrees of yaw (see ViewRotation)
    view_bank: int = 0  # augmented views per frame run once through the frozen blocks (reloc.view_bank); 0 = off
    val_every: int = 5
    seed: int = 0
    max_steps: int = 0  # stop after this many steps (tests, smoke runs); 0 = no limit
    threads: int = 0  # torch threads; 0 = torch's default


# ----------------------------------------------------------------------------- data
def load_images(dataset: Dataset, preprocessor: Preprocessor, desc: str) -> list[np.ndarray]:
    """Resize once and keep uint8 images in memory (232 rooftop frames: ~80 MB)."""
    return [preprocessor.resize(load_rgb(f.image_path)) for f in tqdm(dataset.frames, desc=desc, leave=False)]


def photometric_jitter(crop: np.ndarray, strength: float, rng: np.random.Generator) -> np.ndarray:
    """Random brightness, contrast and saturation (geometry untouched: flips or rotations change the pose)."""
    if strength <= 0:
        return crop
    x = crop.astype(np.float32)
    gray = x.mean(axis=2, keepdims=True)
    x = gray + (x - gray) * rng.uniform(1 - strength, 1 + strength)  # saturation
    x = x.mean() + (x - x.mean()) * rng.uniform(1 - strength, 1 + strength)  # contrast
    x = x * rng.uniform(1 - strength, 1 + strength)  # brightness
    return np.clip(x, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class ViewRotation:
    """Synthetic turns of the training cameras: each training image is re-rendered as seen by the same
    camera turned by a random rotation (exact for any scene, see preprocess.rotate_view) and labelled
    with that rotated orientation. Test views of a walk often look in directions no training frame
    looked in at that place; this shows the network such views, and that turning does not move it."""

    max_deg: float
    fx: float  # intrinsics of the resized training images
    fy: float
    cx: float
    cy: float

    def apply(self, img: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        q = random_view_rotation(self.max_deg, rng)
        return rotate_view(img, quat_to_rotmat(q), self.fx, self.fy, self.cx, self.cy), q


ASSUMED_HFOV_DEG = 60.0  # for datasets without intrinsics (e.g. Cambridge Landmarks' text files)


def intrinsics_or_assumed(dataset: Dataset) -> Intrinsics:
    """The dataset's intrinsics, or a pinhole with a 60 degree field of view when it has none."""
    if dataset.intrinsics is not None:
        return dataset.intrinsics
    h, w = load_rgb(dataset.frames[0].image_path).shape[:2]
    f = 0.5 * w / np.tan(np.radians(ASSUMED_HFOV_DEG) / 2)
    return Intrinsics(f, f, w / 2, h / 2, w, h)


def view_rotation_for(dataset: Dataset, resized_shape: tuple[int, ...], max_deg: float) -> ViewRotation | None:
    if max_deg <= 0:
        return None
    k = intrinsics_or_assumed(dataset).scaled_to(resized_shape[1], resized_shape[0])
    return ViewRotation(max_deg, k.fx, k.fy, k.cx, k.cy)


def make_batch(images, idx, preprocessor: Preprocessor, jitter: float, rng,
               view_rotation: ViewRotation | None = None, zoom: float = 1.0) -> tuple[torch.Tensor, list, np.ndarray]:
    """Random crops with photometric jitter; each crop's (dx, dy) shift from the image centre; and the
    rotation (w, x, y, z; identity without ``view_rotation``) by which its camera was turned.
    ``zoom`` > 1: each crop is cut up to that factor smaller or larger than the input size and resized to
    it, i.e. seen with another focal length; the pose label is unchanged, which is exact."""
    c = preprocessor.config.crop_size
    tensors, shifts, turns = [], [], []
    for i in idx:
        img = images[i]
        turn = np.array([1.0, 0.0, 0.0, 0.0])
        if view_rotation is not None:
            img, turn = view_rotation.apply(img, rng)
        turns.append(turn)
        side = zoomed_crop_side(c, zoom, img.shape, rng)
        y, x = random_offset(img.shape, side, rng)
        crop = img[y:y + side, x:x + side]
        if side != c:
            crop = cv2.resize(crop, (c, c), interpolation=cv2.INTER_AREA if side > c else cv2.INTER_LINEAR)
        crop = photometric_jitter(crop, jitter, rng)
        # the mean image (if any) is cut at the input size around the same centre
        centred = [tuple(min(max(o + (side - c) // 2, 0), n - c) for o, n in zip((y, x), img.shape[:2]))]
        tensors.append(preprocessor.normalize(crop[None], img.shape, centred))
        shifts.append(crop_centre_shift((y, x), img.shape, side))
    return torch.cat(tensors), shifts, np.stack(turns)


def zoomed_crop_side(crop: int, zoom: float, shape: tuple[int, ...], rng: np.random.Generator) -> int:
    """Side of a crop that, resized to ``crop``, magnifies by a log-uniform factor in [1/zoom, zoom]
    (as far as the image allows)."""
    if zoom <= 1.0:
        return crop
    side = round(crop / np.exp(rng.uniform(-np.log(zoom), np.log(zoom))))
    return int(min(max(side, 8), shape[0], shape[1]))


def render_novel_views(dataset: Dataset, images: list[np.ndarray], n: int, rng, quiet: bool) -> NovelViews | None:
    if n <= 0:
        return None
    grays = [cv2.cvtColor(load_rgb(f.image_path), cv2.COLOR_RGB2GRAY) for f in dataset.frames]
    return NovelViews.render(images, grays, [f.pose for f in dataset.frames], intrinsics_or_assumed(dataset),
                             rng, NovelViewConfig(views_per_frame=n), quiet)


def pick_views(images, positions: np.ndarray, quaternions: np.ndarray, idx, views: NovelViews | None, rng):
    """For each training frame in ``idx``: the frame itself or, equally likely, one of its novel views."""
    picked, pos, quat = [], [], []
    for i in idx:
        j = int(rng.integers(0, len(views.images[i]) + 1)) if views is not None else 0
        if j == 0:
            picked.append(images[i])
            pos.append(positions[i])
            quat.append(quaternions[i])
        else:
            picked.append(views.images[i][j - 1])
            pos.append(views.poses[i][j - 1].position)
            quat.append(views.poses[i][j - 1].quaternion)
    return picked, np.stack(pos).astype(np.float32), np.stack(quat).astype(np.float32)


def augmented_batch(images, positions, quaternions, idx, rng, *, preprocessor: Preprocessor, jitter: float,
                    view_rotation: ViewRotation | None, novel_views: NovelViews | None,
                    crop_focal: tuple[float, float] | None,
                    zoom: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One training batch for the frames ``idx``: (images, positions, quaternions), every augmentation
    applied and every label made to match it (turned views, crop rotation)."""
    picked, pos_t, quat_t = pick_views(images, positions, quaternions, idx, novel_views, rng)
    batch, shifts, turns = make_batch(picked, range(len(idx)), preprocessor, jitter, rng, view_rotation, zoom)
    if view_rotation is not None:
        quat_t = np.stack([quat_multiply(q, t) for q, t in zip(quat_t, turns)])
    if crop_focal is not None:
        quat_t = crop_rotation_targets(quat_t, shifts, crop_focal)
    return batch, torch.from_numpy(pos_t), torch.tensor(np.asarray(quat_t), dtype=torch.float32)


def crop_rotation_targets(quats: np.ndarray, shifts: list, focal: tuple[float, float]) -> np.ndarray:
    """Orientation labels of the virtual cameras that look through off-centre crops: a crop shifted
    by dx pixels is (nearly) the view of the camera turned by atan(dx / f), so labelling it with the
    original orientation would teach the network that a 10-degree turn changes nothing."""
    return np.stack([quat_multiply(q, crop_camera_rotation(dx, dy, *focal)) for q, (dx, dy) in zip(quats, shifts)])


# ----------------------------------------------------------------------------- scene statistics
def scene_statistics(positions: np.ndarray) -> dict:
    center = positions.mean(0)
    scale = np.maximum(positions.std(0), 1e-6 + 1e-3 * positions.std(0).max())
    extent = float(np.linalg.norm(np.ptp(positions, axis=0)))
    return {"center": center.tolist(), "scale": scale.tolist(), "extent": extent}


def default_beta(cfg: TrainConfig, extent: float) -> float:
    return cfg.beta if cfg.beta > 0 else cfg.beta_per_unit_extent * extent


# ----------------------------------------------------------------------------- optimisation
def set_bn_momentum(model: torch.nn.Module, momentum: float) -> None:
    """EfficientNet's BN momentum (0.01) is tuned for long ImageNet runs; fine-tuning for a few hundred
    steps needs the running statistics to follow the changing weights faster."""
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = momentum


def make_optimizer(model: PoseNet, loss_fn: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    backbone = [p for p in model.backbone.parameters() if p.requires_grad]
    heads = [p for name, p in model.named_parameters() if not name.startswith("backbone.")]
    heads += list(loss_fn.parameters())
    factor = cfg.backbone_lr_factor if cfg.pretrained else 1.0  # from scratch: one learning rate
    groups = [{"params": heads, "lr": cfg.lr}, {"params": backbone, "lr": cfg.lr * factor}]
    if cfg.optimizer == "adam":
        # fused Adam is ~3x faster on this CPU than the per-tensor loop
        return torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(groups, lr=cfg.lr, momentum=0.9, weight_decay=cfg.weight_decay)
    raise ValueError(f"unknown optimizer {cfg.optimizer!r}; expected 'adam' or 'sgd'")


def lr_milestones(cfg: TrainConfig) -> list[int]:
    if cfg.lr_step > 0:
        return list(range(cfg.lr_step, cfg.epochs, cfg.lr_step))
    return sorted({max(1, round(cfg.epochs * 2 / 3)), max(1, round(cfg.epochs * 0.9))})


def anchor_targets(dist: torch.Tensor, sigma: float) -> torch.Tensor:
    """Class targets for the anchor head: the nearest anchor (sigma = 0) or a Gaussian over the anchors
    by distance (sigma in scene units), so that nearby anchors count as nearly right."""
    if sigma <= 0:
        return dist.argmin(1)
    return torch.softmax(-0.5 * (dist / sigma) ** 2, dim=1)


def anchor_position_and_loss(model, out, pos_t, sigma_spacings: float,
                             smoothing: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The position of the true anchor's offset (the regression target) and the classification loss
    that teaches the head to pick that anchor."""
    dist = model.anchor_distances(pos_t)
    nearest = dist.argmin(1)
    sigma = sigma_spacings * model.anchor_spacing() if sigma_spacings > 0 else 0.0
    loss = F.cross_entropy(out["anchor_logits"], anchor_targets(dist, sigma), label_smoothing=smoothing)
    return out["anchor_positions"][torch.arange(len(nearest)), nearest], loss


def training_loss(model, loss_fn, batch, pos_t, quat_t, cfg: TrainConfig, from_frozen: bool = False):
    """``from_frozen``: ``batch`` holds the frozen blocks' output (a ViewBank batch), not images."""
    with autocast(cfg.bf16):
        out = model.forward_from_frozen(batch) if from_frozen else model(batch)
    if "anchor_logits" not in out:
        loss, parts = loss_fn(out["position"], out["quaternion"], pos_t, quat_t)
    else:
        position, anchor_loss = anchor_position_and_loss(model, out, pos_t, cfg.anchor_sigma, cfg.anchor_smoothing)
        loss, parts = loss_fn(position, out["quaternion"], pos_t, quat_t)
        loss = loss + anchor_loss
        parts["l_anchor"] = anchor_loss.item()
    for ax, aq in out.get("aux", []):  # GoogLeNet's auxiliary regressors, training only
        aux_loss, _ = loss_fn(ax, aq, pos_t, quat_t)
        loss = loss + AUX_WEIGHT * aux_loss
    return loss, parts


def weight_average(model: PoseNet, decay: float, resume_from: Path | None):
    """An exponential moving average of the weights (BatchNorm statistics included), or None. Averaged
    weights sit in a flatter part of the loss than the last step's, which matters for views between the
    training frames. On --resume the average restarts from the published checkpoint."""
    if decay <= 0:
        return None
    averaged = torch.optim.swa_utils.AveragedModel(
        model, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(decay), use_buffers=True)
    if resume_from is not None:
        averaged.module.load_state_dict(load_checkpoint(resume_from).model.state_dict())
        averaged.n_averaged.fill_(1)
    return averaged


# ----------------------------------------------------------------------------- validation
def validate(model, preprocessor, images, dataset: Dataset, bf16: bool) -> tuple[float, float]:
    model.eval()
    predictor = Predictor(model, preprocessor, bf16)
    preds = []
    for i in range(0, len(images), 32):
        chunk = images[i:i + 32]
        preds += predictor.predict_center(chunk)
    model.train()
    pos, rot = pose_errors([p.pose for p in preds], [f.pose for f in dataset.frames])
    return float(np.median(pos)), float(np.median(rot))


def compute_features(model, preprocessor, images, bf16: bool) -> np.ndarray:
    predictor = Predictor(model, preprocessor, bf16)
    feats = [p.feature for i in range(0, len(images), 32) for p in predictor.predict_center(images[i:i + 32])]
    return np.stack(feats).astype(np.float32)


# ----------------------------------------------------------------------------- main loop
def train(dataset_path: str | Path, out_dir: str | Path, cfg: TrainConfig = TrainConfig(),
          val_split: str | None = "test", resume: bool = False, quiet: bool = False) -> Path:
    """Train and return the path of the checkpoint. Raises DatasetError/CheckpointError on bad input."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out_dir = Path(out_dir)
    ckpt_path = out_dir / "model.pt"
    if cfg.backbone not in BACKBONES:
        raise ValueError(f"unknown backbone {cfg.backbone!r}; expected one of {', '.join(BACKBONES)}")
    if cfg.backbone == "googlenet" and cfg.pretrained:
        raise ValueError("no GoogLeNet ImageNet weights exist here: use --no-pretrained with googlenet")

    train_set = open_dataset(dataset_path, "train")
    if len(train_set) < 2:
        raise DatasetError(f"{dataset_path}: the train split has {len(train_set)} frame(s); need at least 2")
    val_set = None
    if val_split:
        try:
            val_set = open_dataset(dataset_path, val_split)
        except MissingSplitError:
            val_set = None  # no such split: train without validation (a broken one is an error)

    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    pcfg = PreprocessConfig(cfg.short_side, cfg.crop_size, squash=cfg.squash)
    images = load_images(train_set, Preprocessor(pcfg), "loading train images")
    mean_img = mean_image(images) if cfg.mean_image else None
    preprocessor = Preprocessor(pcfg, mean_img)
    val_images = load_images(val_set, preprocessor, "loading val images") if val_set else None

    stats = scene_statistics(train_set.positions)
    beta = default_beta(cfg, stats["extent"])
    n_anchors = min(cfg.anchors, len(train_set))  # a handful of training frames: one anchor each
    model = PoseNet(cfg.backbone, cfg.pretrained, cfg.dropout, stats["center"], stats["scale"], cfg.spatial_grid,
                    cfg.feature_norm, n_anchors, cfg.anchor_offsets)
    if n_anchors:
        model.set_anchors(train_set.positions)
    model.freeze_backbone_blocks(cfg.freeze if cfg.pretrained else 0)  # frozen random weights teach nothing
    set_bn_momentum(model, cfg.bn_momentum)
    loss_fn = make_loss(cfg.loss, beta, float(np.mean(stats["scale"])))
    optimizer = make_optimizer(model, loss_fn, cfg)
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, lr_milestones(cfg), gamma=0.1)
    start_epoch, history, train_seconds = 0, [], 0.0

    state_path = out_dir / "train_state.pt"  # optimiser state for --resume, kept out of model.pt
    if resume:
        if not (ckpt_path.is_file() and state_path.is_file()):
            raise CheckpointError(f"--resume: no {ckpt_path} with {state_path.name} beside it to continue")
        state = read_payload(state_path)["extra"]
        model.load_state_dict(state.get("model") or load_checkpoint(ckpt_path).model.state_dict())
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        loss_fn.load_state_dict(state["loss"])
        start_epoch, history, train_seconds = state["epoch"], json.loads(state["history"]), state["train_seconds"]

    crop_focal = None
    if cfg.crop_rotation:
        k = train_set.intrinsics
        if k is None:
            raise DatasetError(f"{dataset_path}: --crop-rotation needs camera intrinsics, which this dataset lacks")
        crop_focal = focal_in_resized(k.fx, k.fy, k.width, k.height, images[0].shape)
    view_rotation = view_rotation_for(train_set, images[0].shape, cfg.view_rotation)
    novel_views = render_novel_views(train_set, images, cfg.novel_views, rng, quiet)
    draw = partial(augmented_batch, images, train_set.positions, train_set.quaternions, preprocessor=preprocessor,
                   jitter=cfg.jitter, zoom=cfg.zoom, view_rotation=view_rotation, novel_views=novel_views,
                   crop_focal=crop_focal)
    bank = None
    if cfg.view_bank > 0 and model.has_frozen_blocks():
        bank = ViewBank.build(model, draw, len(images), cfg.view_bank, cfg.batch_size, rng, cfg.bf16, quiet)
    steps_per_epoch = int(np.ceil(len(images) / cfg.batch_size))
    meta = {
        "backbone": cfg.backbone, "config": asdict(cfg), "beta": beta, "units": train_set.units,
        "dataset": str(dataset_path), "dataset_format": train_set.format, "n_train": len(train_set),
        "scene": stats, "dropout": cfg.dropout, "spatial_grid": cfg.spatial_grid,
        "feature_norm": cfg.feature_norm, "anchors": n_anchors,
        "anchor_offsets": cfg.anchor_offsets, "reloc_version": reloc.__version__,
    }
    averaged = weight_average(model, cfg.ema, ckpt_path if resume else None)
    published = averaged.module if averaged is not None else model  # what validation and model.pt see
    ckpt = Checkpoint(published, pcfg, meta, train_set.positions, train_set.quaternions, train_set.intrinsics, mean_img)
    model.train()
    step = start_epoch * steps_per_epoch
    bar = tqdm(range(start_epoch, cfg.epochs), desc="epochs", disable=quiet, dynamic_ncols=True)
    for epoch in bar:
        t0 = time.perf_counter()
        order = rng.permutation(len(images))
        losses = []
        for b in range(steps_per_epoch):
            idx = order[b * cfg.batch_size:(b + 1) * cfg.batch_size]
            if len(idx) < 2:  # a batch of one breaks BatchNorm statistics
                continue
            batch, pos_t, quat_t = bank.batch(idx, rng) if bank is not None else draw(idx, rng)
            loss, parts = training_loss(model, loss_fn, batch, pos_t, quat_t, cfg, from_frozen=bank is not None)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if averaged is not None:
                averaged.update_parameters(model)
            losses.append(float(loss.detach()))
            step += 1
            if cfg.max_steps and step >= cfg.max_steps:
                break
        scheduler.step()
        train_seconds += time.perf_counter() - t0
        record = {"epoch": epoch + 1, "loss": float(np.mean(losses)) if losses else float("nan"), **parts,
                  "seconds": train_seconds}
        last = epoch + 1 == cfg.epochs or (cfg.max_steps and step >= cfg.max_steps)
        if val_images and (last or (cfg.val_every and (epoch + 1) % cfg.val_every == 0)):
            record["val_position_median"], record["val_rotation_median"] = validate(
                published, preprocessor, val_images, val_set, cfg.bf16)
        history.append(record)
        bar.set_postfix({k: (f"{v:.3g}" if isinstance(v, float) else v) for k, v in record.items()
                         if k in ("loss", "val_position_median", "val_rotation_median")})
        meta.update(epoch=epoch + 1, train_seconds=train_seconds, history=history)
        save_checkpoint(ckpt, ckpt_path)
        save_checkpoint(ckpt, state_path, extra={
            "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
            "loss": loss_fn.state_dict(), "epoch": epoch + 1, "history": json.dumps(history),
            "train_seconds": train_seconds, **({"model": model.state_dict()} if averaged is not None else {})})
        if last:
            break

    # Features of the training images for the nearest-neighbour baseline (computed once, stored).
    published.eval()
    ckpt.train_features = compute_features(published, preprocessor, images, cfg.bf16)
    save_checkpoint(ckpt, ckpt_path)
    (out_dir / "history.json").write_text(json.dumps(history, indent=1))
    return ckpt_path


# ----------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    d = TrainConfig()
    p = argparse.ArgumentParser(
        prog="python -m reloc.train",
        description="Train a PoseNet camera relocalizer on a dataset folder (nerfstudio transforms.json, "
                    "Cambridge Landmarks, 7-Scenes or a COLMAP model). The defaults are the best general "
                    "settings measured on the rooftop scene (see README).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("dataset", help="dataset folder")
    p.add_argument("--out", required=True, help="output folder; the checkpoint is OUT/model.pt")
    p.add_argument("--backbone", choices=BACKBONES, default=d.backbone,
                   help="efficientnet_lite0 (ImageNet-pretrained) or googlenet, the paper's network, which "
                        "has no pretrained weights here and always trains from scratch (needs --no-pretrained)")
    p.add_argument("--no-pretrained", dest="pretrained", action="store_false",
                   help="start from random weights (the transfer-learning comparison)")
    p.add_argument("--epochs", type=positive_int, default=d.epochs)
    p.add_argument("--batch-size", type=positive_int, default=d.batch_size)
    p.add_argument("--optimizer", choices=("adam", "sgd"), default=d.optimizer,
                   help="adam (AdamW) or the paper's SGD with momentum 0.9")
    p.add_argument("--lr", type=positive_float, default=d.lr, help="learning rate of the regression head")
    p.add_argument("--backbone-lr-factor", type=non_negative_float, default=d.backbone_lr_factor,
                   help="backbone learning rate = lr * this (pretrained backbones only)")
    p.add_argument("--lr-step", type=non_negative_int, default=d.lr_step,
                   help="divide the lr by 10 every N epochs (paper: 80); 0 = at 2/3 and 9/10 of training")
    p.add_argument("--weight-decay", type=non_negative_float, default=d.weight_decay)
    p.add_argument("--loss", choices=("beta", "learned"), default=d.loss,
                   help="beta: ||x-x'|| + beta*||q-q'|| (paper); learned: homoscedastic weighting, no beta")
    p.add_argument("--beta", type=non_negative_float, default=d.beta,
                   help="orientation weight in scene units; 0 = beta-per-unit-extent * scene extent")
    p.add_argument("--beta-per-unit-extent", type=float, default=d.beta_per_unit_extent)
    p.add_argument("--freeze", type=non_negative_int, default=d.freeze,
                   help="freeze the first N of 16 backbone blocks (efficientnet_lite0 with ImageNet weights; "
                        "nothing is frozen when training from scratch)")
    p.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=d.bf16,
                   help="bfloat16 autocast on the CPU")
    p.add_argument("--dropout", type=unit_interval, default=d.dropout)
    p.add_argument("--bn-momentum", type=unit_interval, default=d.bn_momentum)
    p.add_argument("--anchors", type=non_negative_int, default=d.anchors, metavar="A",
                   help="predict the position as the most likely of A anchors spread over the training cameras "
                        "(at most one per camera; Saha et al. 2018) instead of the affine regressor (0 = paper)")
    p.add_argument("--anchor-sigma", type=non_negative_float, default=d.anchor_sigma,
                   help="soft anchor targets: a Gaussian over the anchors this many anchor spacings wide "
                        "(0 = the nearest anchor only)")
    p.add_argument("--anchor-offsets", action=argparse.BooleanOptionalAction, default=d.anchor_offsets,
                   help="refine the chosen anchor by a regressed offset (--no-anchor-offsets: the anchor itself)")
    p.add_argument("--anchor-smoothing", type=unit_interval, default=d.anchor_smoothing, metavar="EPS",
                   help="label smoothing of the anchor classification loss (0 = off)")
    p.add_argument("--ema", type=unit_interval, default=d.ema, metavar="DECAY",
                   help="save an exponential moving average of the weights (decay per step, e.g. 0.995; 0 = off)")
    p.add_argument("--feature-norm", action=argparse.BooleanOptionalAction, default=d.feature_norm,
                   help="regress the pose from the L2-normalised 2048-d feature, so that weaker activations "
                        "on unfamiliar views do not pull the pose towards the scene mean")
    p.add_argument("--spatial-grid", type=non_negative_int, default=d.spatial_grid,
                   help="0: global average pooling before the 2048-d layer (paper); k: keep a k x k grid")
    p.add_argument("--jitter", type=non_negative_float, default=d.jitter,
                   help="photometric augmentation strength")
    p.add_argument("--zoom", type=positive_float, default=d.zoom, metavar="Z",
                   help="magnify each training crop by a random factor in [1/Z, Z] (a focal-length change; "
                        "the pose label stays exact); 1 = off")
    p.add_argument("--mean-image", action="store_true",
                   help="subtract the per-scene mean image (paper) instead of the ImageNet mean")
    p.add_argument("--short-side", type=positive_int, default=d.short_side)
    p.add_argument("--crop-size", type=positive_int, default=d.crop_size)
    p.add_argument("--novel-views", type=non_negative_int, default=d.novel_views, metavar="N",
                   help="render N synthetic views per training frame from nearby positions (SIFT depth "
                        "triangulated with the training poses; see reloc/novel_views.py)")
    p.add_argument("--view-rotation", type=non_negative_float, default=d.view_rotation, metavar="DEG",
                   help="train also on synthetic views of each camera turned by up to DEG degrees "
                        "(exact homography; uses the dataset's intrinsics, or a 60 degree field of view)")
    p.add_argument("--view-bank", type=non_negative_int, default=d.view_bank, metavar="K",
                   help="render K augmented views of every training frame once and run the frozen backbone "
                        "blocks on them once (reloc/view_bank.py): steps then cost only the trainable part "
                        "(0 = fresh augmentation through the whole network every step)")
    p.add_argument("--crop-rotation", action="store_true",
                   help="label each random crop with the orientation of the virtual camera looking through it")
    p.add_argument("--squash", action=argparse.BooleanOptionalAction, default=d.squash,
                   help="resize to a square (ignoring the aspect ratio) so crops keep the whole field of view; "
                        "--no-squash: the paper's short-side resize")
    p.add_argument("--val-split", default="test", help="split shown as validation ('' = none); "
                   "monitoring only, never used to pick a checkpoint")
    p.add_argument("--val-every", type=non_negative_int, default=d.val_every)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--max-steps", type=non_negative_int, default=d.max_steps)
    p.add_argument("--threads", type=non_negative_int, default=d.threads)
    p.add_argument("--resume", action="store_true", help="continue OUT/model.pt")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    names = {f.name for f in fields(TrainConfig)}
    cfg = TrainConfig(**{k: v for k, v in vars(args).items() if k in names})
    t0 = time.perf_counter()
    try:
        path = train(args.dataset, args.out, cfg, args.val_split or None, args.resume)
    except (DatasetError, CheckpointError, ImageReadError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\ninterrupted: the last finished epoch is saved in {Path(args.out) / 'model.pt'} "
              "(continue with --resume)", file=sys.stderr)
        return 130
    print(f"saved {path} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
