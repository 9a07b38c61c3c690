"""Training PoseNet on a dataset folder; ``TrainConfig`` lists every option (``reloc.train`` is its CLI).

Data flow: dataset frames -> images resized once and kept in memory -> per step a synthetic camera turn
(augment.ViewRotation) + random crop + photometric jitter -> PoseNet -> the orientation loss plus
the position loss of the chosen head (losses.pose_loss) -> optimiser. The checkpoint
``OUT/model.pt`` is rewritten atomically after every epoch; ``resume`` continues it. Where it runs and in
which precision: ``device.py``; under torchrun each process learns from its share of every batch
(``distributed.py``).
"""

from __future__ import annotations

import gc
import json
import time
from dataclasses import MISSING, asdict, dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel

import reloc
from reloc.cli import non_negative_float, non_negative_int, positive_float, positive_int, unit_interval
from reloc.datasets import Dataset, DatasetError, MissingSplitError, open_dataset
from reloc.errors import ConfigError
from reloc.geometry import pose_errors
from reloc.log import configure, logger, progress
from reloc.posenet.augment import ViewRotation, augmented_batch
from reloc.posenet.checkpoint import (
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    read_payload,
    save_checkpoint,
)
from reloc.posenet.device import (
    DEVICE_HELP,
    PRECISION_HELP,
    PRECISIONS,
    autocast,
    device_name,
    grad_scaler,
    resolve_device,
    resolve_precision,
)
from reloc.posenet.distributed import Ranks
from reloc.posenet.losses import make_loss, pose_loss
from reloc.posenet.network import BACKBONES, HEADS, ModelConfig, PoseNet
from reloc.posenet.predict import Predictor
from reloc.posenet.preprocess import PreprocessConfig, Preprocessor, load_rgb, mean_image
from reloc.stream.prefetch import Prefetcher


def option(default=MISSING, help: str = "", factory=MISSING, **cli):
    """A TrainConfig field: its default, its ``--help`` text and argparse keywords (choices, metavar)."""
    return field(default=default, default_factory=factory, metadata={"help": help, **cli})


@dataclass
class TrainConfig:
    backbone: str = option(ModelConfig.backbone, choices=BACKBONES, help=(
        "efficientnet_lite0 (ImageNet-pretrained) or googlenet, the paper's network, which has no pretrained "
        "weights here and trains from scratch (needs --no-pretrained)"))
    pretrained: bool = option(True, "start from ImageNet weights (--no-pretrained: from random weights)")
    head: str = option(ModelConfig.head, choices=HEADS, help=(
        "position head. anchor: the most likely of --anchors anchors placed at the training cameras "
        "(a classifier over places); affine: the paper's regressor"))
    anchors: int = option(ModelConfig.anchors, metavar="A", help=(
        "anchor head: at most A anchors, at most one per training camera, spread by farthest-point sampling"),
        type=positive_int)
    anchor_smoothing: float = option(0.2, metavar="EPS", help=(
        "label smoothing of the anchor classification (caps over-confident logits; 0 = off)"),
        type=unit_interval)
    dropout: float = option(ModelConfig.dropout, "dropout on the 2048-d localization feature",
        type=unit_interval)
    epochs: int = option(90, "passes over the training set", type=positive_int)
    batch_size: int = option(16, "training images per step", type=positive_int)
    optimizer: str = option("adam", choices=("adam", "sgd"), help=(
        "adam: AdamW. sgd: the paper's SGD with momentum 0.9 (with --lr-step 80, its step decay); it trains, "
        "but it is not the measured default"))
    lr: float = option(1e-3, "learning rate of the heads (a pretrained backbone gets lr * --backbone-lr-factor)",
        type=positive_float)
    backbone_lr_factor: float = option(0.3, "backbone learning rate = lr * this (pretrained backbones only)",
        type=non_negative_float)
    lr_step: int = option(0, "divide the lr by 10 every N epochs (paper: 80); 0 = at 2/3 and 9/10 of training",
        type=non_negative_int)
    weight_decay: float = option(1e-5, "weight decay of the optimiser", type=non_negative_float)
    loss: str = option("beta", choices=("beta", "learned"), help=(
        "beta: ||x-x'|| + beta*||q-q'|| (paper); learned: homoscedastic weighting (Kendall & Cipolla 2017)"))
    beta: float = option(0.0, "orientation weight in scene units; 0 = --beta-per-unit-extent * scene extent",
        type=non_negative_float)
    beta_per_unit_extent: float = option(0.6, "beta per unit of the scene's extent (a 13.6-unit scene: beta 8)")
    freeze: int = option(8, "freeze the stem and the first N of 16 blocks (efficientnet_lite0 with ImageNet "
                            "weights; nothing is frozen when training from scratch)", type=non_negative_int)
    device: str = option("auto", DEVICE_HELP, type=device_name)
    precision: str = option("auto", PRECISION_HELP, choices=PRECISIONS)
    bn_momentum: float = option(0.1, "BatchNorm momentum (EfficientNet's 0.01 is tuned for long ImageNet runs)",
        type=unit_interval)
    jitter: float = option(0.2, "brightness/contrast/saturation jitter strength (0 = off)",
        type=non_negative_float)
    appearance: float = option(0.0, metavar="P", help=(
        "blur, exposure, colour cast, noise and JPEG compression, each applied to a crop with probability P; "
        "0 = off. Rooftop, P 0.3: PoseNet alone fails less under blur and at night (defocus 4: 0 -> 24 %% "
        "within 1 u, 10 deg; night 1: 1 -> 19 %%), but its feature retrieves worse and the refined stream is "
        "less precise (0.018 -> 0.064 u): for PoseNet-only use in bad light or motion"), type=unit_interval)
    view_rotation: float = option(20.0, metavar="DEG", help=(
        "train also on synthetic views of each camera turned by up to DEG degrees (exact homography; uses "
        "the dataset's intrinsics, or a 60 degree field of view); 0 = off"), type=non_negative_float)
    mean_image: bool = option(False, "subtract the per-scene mean image (the paper's recipe; not measured "
                                     "here) instead of the ImageNet mean")
    short_side: int = option(PreprocessConfig.short_side, "resize the images to this short side",
        type=positive_int)
    crop_size: int = option(PreprocessConfig.crop_size, "side of the square crops the network sees",
        type=positive_int)
    squash: bool = option(PreprocessConfig.squash, "resize to a square (ignoring the aspect ratio) so crops keep "
                                                   "the whole field of view; --no-squash: the paper's resize")
    val_every: int = option(5, "validate every N epochs (and after the last)", type=non_negative_int)
    seed: int = option(0, "random seed of the initial weights, the batch order and the augmentation")
    max_steps: int = option(0, "stop after this many steps (tests, smoke runs); 0 = no limit",
        type=non_negative_int)
    threads: int = option(0, "torch threads; 0 = torch's default", type=non_negative_int)
    map: bool = option(True, "also build the map beside the model (OUT/map: local features of the training "
                             "images triangulated at their poses), which reloc.run uses to refine PoseNet")

    def model_config(self, n_train: int) -> ModelConfig:
        """The network for a training set of ``n_train`` cameras (a handful of frames: one anchor each)."""
        return ModelConfig(self.backbone, self.head, min(self.anchors, n_train), self.dropout)

    def preprocess_config(self) -> PreprocessConfig:
        return PreprocessConfig(self.short_side, self.crop_size, squash=self.squash)


# ----------------------------------------------------------------------------- data and scene
def training_split(val_split: str | None) -> str:
    """The frames held out as validation are not learned from; validating on another split (or on none),
    the model learns from every training frame of the dataset."""
    return "train" if val_split == "val" else "trainval"


def open_if_present(dataset_path: str | Path, split: str) -> Dataset | None:
    """The split, or None where the dataset has none (a broken one is an error)."""
    try:
        return open_dataset(dataset_path, split)
    except MissingSplitError:
        return None


def open_splits(dataset_path: str | Path, val_split: str | None) -> tuple[Dataset, Dataset | None]:
    """(train, validation) sets; no validation where the split is missing (too few frames to hold out)."""
    open_if_present(dataset_path, "test")  # a broken test listing is named now, not after the training
    val_set = open_if_present(dataset_path, val_split) if val_split else None
    train_set = open_dataset(dataset_path, training_split(val_split if val_set else None))
    if len(train_set) < 2:
        raise DatasetError(f"{dataset_path}: the train split has {len(train_set)} frame(s); need at least 2")
    return train_set, val_set


def load_images(dataset: Dataset, preprocessor: Preprocessor, desc: str) -> list[np.ndarray]:
    """Resize once and keep the uint8 images in memory."""
    return [preprocessor.resize(load_rgb(f.image_path)) for f in progress(dataset.frames, desc=desc, leave=False)]


def scene_statistics(positions: np.ndarray) -> dict:
    center = positions.mean(0)
    scale = np.maximum(positions.std(0), 1e-6 + 1e-3 * positions.std(0).max())
    extent = float(np.linalg.norm(np.ptp(positions, axis=0)))
    return {"center": center.tolist(), "scale": scale.tolist(), "extent": extent}


def build_model(cfg: TrainConfig, train_set: Dataset, stats: dict) -> PoseNet:
    model = PoseNet(cfg.model_config(len(train_set)), cfg.pretrained, stats["center"], stats["scale"])
    if model.anchors is not None:
        model.set_anchors(train_set.positions)
    if cfg.pretrained:  # frozen random weights teach nothing (and only efficientnet_lite0 is pretrained)
        model.backbone.freeze_first(cfg.freeze)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = cfg.bn_momentum  # fine-tuning: the statistics follow the changing weights faster
    return model


# ----------------------------------------------------------------------------- optimisation
def make_optimizer(model: PoseNet, loss_fn: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    backbone = [p for p in model.backbone.parameters() if p.requires_grad]
    heads = [p for name, p in model.named_parameters() if not name.startswith("backbone.")]
    heads += list(loss_fn.parameters())
    factor = cfg.backbone_lr_factor if cfg.pretrained else 1.0  # from scratch: one learning rate
    groups = [{"params": heads, "lr": cfg.lr}, {"params": backbone, "lr": cfg.lr * factor}]
    if cfg.optimizer == "adam":
        return torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)  # fused: faster
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(groups, lr=cfg.lr, momentum=0.9, weight_decay=cfg.weight_decay)
    raise ConfigError(f"unknown optimizer {cfg.optimizer!r}; expected 'adam' or 'sgd'")


def lr_milestones(cfg: TrainConfig) -> list[int]:
    if cfg.lr_step > 0:
        return list(range(cfg.lr_step, cfg.epochs, cfg.lr_step))
    return sorted({max(1, round(cfg.epochs * 2 / 3)), max(1, round(cfg.epochs * 0.9))})


class Objective(nn.Module):
    """PoseNet and its loss as one module, the loss its output: what DistributedDataParallel wraps, so the
    learned loss weights (``--loss learned``) are averaged over the ranks with the network's."""

    def __init__(self, model: PoseNet, loss_fn: nn.Module, anchor_smoothing: float = 0.0, precision: str = "fp32"):
        super().__init__()
        self.model, self.loss_fn = model, loss_fn
        self.anchor_smoothing, self.precision = anchor_smoothing, precision

    def forward(self, batch, pos_t, quat_t) -> tuple[torch.Tensor, dict]:
        with autocast(batch.device, self.precision):
            out = self.model(batch)
        target = self.model.nearest_anchor(pos_t) if self.model.anchors is not None else None
        return pose_loss(out, pos_t, quat_t, self.loss_fn, target, self.anchor_smoothing)


def step(objective: nn.Module, optimizer, batch, pos_t, quat_t, scaler=None) -> tuple[float, dict]:
    """One optimiser step on a batch; ``scaler``: float16's loss scaling."""
    loss, parts = objective(batch, pos_t, quat_t)
    optimizer.zero_grad(set_to_none=True)
    if scaler is None:
        loss.backward()
        optimizer.step()
    else:
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
    return float(loss.detach()), parts


# ----------------------------------------------------------------------------- validation and features
def predict_in_chunks(model, preprocessor, images, bf16: bool):
    predictor = Predictor(model, preprocessor, bf16)
    return [p for i in range(0, len(images), 32) for p in predictor.predict_center(images[i:i + 32])]


def validate(model, preprocessor, images, dataset: Dataset, bf16: bool) -> tuple[float, float]:
    model.eval()
    preds = predict_in_chunks(model, preprocessor, images, bf16)
    model.train()
    pos, rot = pose_errors([p.pose for p in preds], [f.pose for f in dataset.frames])
    return float(np.median(pos)), float(np.median(rot))


# ----------------------------------------------------------------------------- resume
def restore(ckpt_path: Path, state_path: Path, model, optimizer, scheduler, loss_fn, scaler=None) -> dict:
    """Load the weights and optimiser state of an interrupted run; returns its progress."""
    if not (ckpt_path.is_file() and state_path.is_file()):
        raise CheckpointError(f"--resume: no {ckpt_path} with {state_path.name} beside it to continue")
    state = read_payload(state_path)["extra"]
    model.load_state_dict(load_checkpoint(ckpt_path).model.state_dict())
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    loss_fn.load_state_dict(state["loss"])
    if scaler is not None and "scaler" in state:
        scaler.load_state_dict(state["scaler"])
    return {"epoch": state["epoch"], "history": json.loads(state["history"]), "train_seconds": state["train_seconds"]}


# ----------------------------------------------------------------------------- main loop
class Trainer:
    """One training run: the data, model, loss and optimiser built from a TrainConfig; ``run`` trains
    epoch by epoch and rewrites OUT/model.pt (and the optimiser state, for ``resume``) after each."""

    def __init__(self, dataset_path: str | Path, out_dir: str | Path, cfg: TrainConfig,
                 val_split: str | None = "val", resume: bool = False):
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.cfg = cfg
        self.device = resolve_device(cfg.device)
        self.precision = resolve_precision(cfg.precision, self.device)
        self.ranks = Ranks.from_environment()
        self.ranks.check_batch_size(cfg.batch_size)
        if not self.ranks.is_main:
            configure(quiet=True)  # one progress bar and one set of messages: rank 0's
        self.out_dir = Path(out_dir)
        self.ckpt_path, self.state_path = self.out_dir / "model.pt", self.out_dir / "train_state.pt"
        train_set, self.val_set = open_splits(dataset_path, val_split)
        self.rng = np.random.default_rng(cfg.seed)
        torch.manual_seed(cfg.seed)
        stats = scene_statistics(train_set.positions)
        self.model = build_model(cfg, train_set, stats).to(self.device)

        self.images = load_images(train_set, Preprocessor(cfg.preprocess_config()), "loading train images")
        mean_img = mean_image(self.images) if cfg.mean_image else None
        self.preprocessor = Preprocessor(cfg.preprocess_config(), mean_img)
        self.val_images = load_images(self.val_set, self.preprocessor, "loading val images") if self.val_set else None
        self.draw = partial(augmented_batch, self.images, train_set.positions, train_set.quaternions,
                            preprocessor=self.preprocessor, jitter=cfg.jitter, appearance_probability=cfg.appearance,
                            view_rotation=ViewRotation.for_dataset(train_set, self.images[0].shape, cfg.view_rotation))

        beta = cfg.beta if cfg.beta > 0 else cfg.beta_per_unit_extent * stats["extent"]
        self.loss_fn = make_loss(cfg.loss, beta, float(np.mean(stats["scale"])))
        self.loss_fn.to(self.device)
        self.optimizer = make_optimizer(self.model, self.loss_fn, cfg)
        self.scaler = grad_scaler(self.device, self.precision)
        self.scheduler = torch.optim.lr_scheduler.MultiStepLR(self.optimizer, lr_milestones(cfg), gamma=0.1)
        resumed = {"epoch": 0, "history": [], "train_seconds": 0.0}
        if resume:
            resumed = restore(self.ckpt_path, self.state_path, self.model, self.optimizer, self.scheduler,
                              self.loss_fn, self.scaler)
        self.meta = {"config": asdict(cfg), "device": str(self.device), "precision": self.precision,
                     "processes": self.ranks.world_size, "beta": beta, "units": train_set.units, "dataset": str(dataset_path),
                     "dataset_format": train_set.format, "train_split": train_set.split,
                     "val_split": self.val_set.split if self.val_set else None, "n_train": len(train_set), "scene": stats,
                     "reloc_version": reloc.__version__, **resumed}
        self.ckpt = Checkpoint(self.model, self.preprocessor.config, self.meta, train_set.positions,
                               train_set.quaternions, train_set.intrinsics, mean_img)
        self.steps_per_epoch = int(np.ceil(len(self.images) / cfg.batch_size))
        self.n_steps = resumed["epoch"] * self.steps_per_epoch
        self.objective = self.distribute(Objective(self.model, self.loss_fn, cfg.anchor_smoothing, self.precision))

    def distribute(self, objective: Objective) -> nn.Module:
        """The module a step calls: the objective itself, or under torchrun wrapped by DDP (GPUs also
        synchronise BatchNorm, so N GPUs normalise over the whole batch as one would)."""
        if not self.ranks.distributed:
            return objective
        self.ranks.start(self.device)
        if self.device.type == "cuda":
            objective = nn.SyncBatchNorm.convert_sync_batchnorm(objective)
        return DistributedDataParallel(objective, device_ids=[self.device.index] if self.device.type == "cuda" else None)

    def out_of_steps(self) -> bool:
        return bool(self.cfg.max_steps and self.n_steps >= self.cfg.max_steps)

    def epoch_batches(self) -> list[np.ndarray]:
        """The global batches of one pass over the training images in random order; a batch that would
        leave a rank one image is skipped (a batch of one breaks BatchNorm statistics)."""
        order = self.rng.permutation(len(self.images))
        batches = [order[b * self.cfg.batch_size:(b + 1) * self.cfg.batch_size] for b in range(self.steps_per_epoch)]
        return [idx for idx in batches if len(idx) >= 2 * self.ranks.world_size]

    def drawn_batches(self, batches: list[np.ndarray], prefetch: bool | None = None):
        """The augmented batches in order, this rank's share of each, on the device. With ``prefetch``
        (default: on a GPU; on a CPU the cores are the network's) the next ones are drawn in a reader
        thread while the GPU computes (OpenCV and NumPy release the GIL); that one thread alone uses the
        random generator, in the same order, so the batches are the same."""
        gpu = self.device.type == "cuda"

        def draw(idx):
            tensors = [t[self.ranks.share(len(idx))] for t in self.draw(idx, self.rng)]
            return [t.pin_memory() if gpu else t for t in tensors]

        prefetch = gpu if prefetch is None else prefetch
        drawn = Prefetcher(map(draw, batches), depth=1) if prefetch else map(draw, batches)
        try:
            for tensors in drawn:
                yield [t.to(self.device, non_blocking=True) for t in tensors]
        finally:
            if isinstance(drawn, Prefetcher):
                drawn.close()  # stopped early (max_steps): the reader lets go of the generator first

    def run_epoch(self) -> dict:
        """One pass over the training images in random order; the epoch's record for the history
        (losses averaged over the steps and the ranks)."""
        t0 = time.perf_counter()
        losses, parts = [], {}
        for tensors in self.drawn_batches(self.epoch_batches()):
            loss, parts = step(self.objective, self.optimizer, *tensors, self.scaler)
            losses.append(loss)
            self.n_steps += 1
            if self.out_of_steps():
                break
        self.scheduler.step()
        self.meta["train_seconds"] += time.perf_counter() - t0
        self.meta["epoch"] += 1
        means = self.ranks.mean({"loss": float(np.mean(losses)) if losses else float("nan"), **parts})
        return {"epoch": self.meta["epoch"], **means, "seconds": self.meta["train_seconds"]}

    def close(self) -> None:
        """Leave the process group. The DDP wrapper goes first: freed after the group, its C++ Reducer would
        destroy the group while holding the GIL that gloo's threads wait for, and the process would hang
        (pytorch/pytorch#56297; seen here about once in ten runs)."""
        self.objective = None
        gc.collect()  # DDP sits in reference cycles: free it now, not at some later collection
        self.ranks.stop()

    def save(self) -> None:
        save_checkpoint(self.ckpt, self.ckpt_path)
        scaler = {"scaler": self.scaler.state_dict()} if self.scaler else {}
        save_checkpoint(self.ckpt, self.state_path, extra={
            "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
            "loss": self.loss_fn.state_dict(), "epoch": self.meta["epoch"],
            "history": json.dumps(self.meta["history"]), "train_seconds": self.meta["train_seconds"], **scaler})

    def run(self) -> Path:
        """Train to the last epoch; rank 0 validates and writes, the other ranks only learn."""
        self.model.train()
        bf16 = self.precision == "bf16"
        bar = progress(range(self.meta["epoch"], self.cfg.epochs), desc="epochs")
        for _ in bar:
            record = self.run_epoch()
            last = self.meta["epoch"] == self.cfg.epochs or self.out_of_steps()
            every = self.cfg.val_every
            if self.ranks.is_main and self.val_images and (last or (every and self.meta["epoch"] % every == 0)):
                record["val_position_median"], record["val_rotation_median"] = validate(
                    self.model, self.preprocessor, self.val_images, self.val_set, bf16)
            self.meta["history"].append(record)
            bar.set_postfix({k: f"{v:.3g}" for k, v in record.items()
                             if k in ("loss", "val_position_median", "val_rotation_median")})
            if self.ranks.is_main:
                self.save()
            if last:
                break
        self.model.eval()
        if self.ranks.is_main:
            preds = predict_in_chunks(self.model, self.preprocessor, self.images, bf16)
            self.ckpt.train_features = np.stack([p.feature for p in preds]).astype(np.float32)
            save_checkpoint(self.ckpt, self.ckpt_path)  # complete: with the features of the NN baseline
            (self.out_dir / "history.json").write_text(json.dumps(self.meta["history"], indent=1))
        self.ranks.barrier()  # no rank ends before the checkpoint is complete
        return self.ckpt_path


def train(dataset_path: str | Path, out_dir: str | Path, cfg: TrainConfig | None = None,
          val_split: str | None = "val", resume: bool = False) -> Path:
    """Train and return the path of the checkpoint (and with ``cfg.map`` build its map beside it).
    Raises DatasetError/CheckpointError on bad input."""
    cfg = cfg or TrainConfig()
    trainer = Trainer(dataset_path, out_dir, cfg, val_split, resume)
    try:
        ckpt_path = trainer.run()
    finally:
        trainer.close()
    if cfg.map and trainer.ranks.is_main:
        build_map_beside(dataset_path, ckpt_path)
    return ckpt_path


def build_map_beside(dataset_path: str | Path, ckpt_path: Path) -> None:
    """The model's map; a dataset the map cannot be built for (no intrinsics) leaves the model PoseNet-only."""
    from reloc.stream.map_store import MapError, build_map_for_model

    try:
        build_map_for_model(dataset_path, ckpt_path)
    except MapError as e:
        logger(__name__).warning(f"no map built ({e}); reloc.run will use PoseNet alone")
