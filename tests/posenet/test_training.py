"""A few training steps lower the loss; checkpoints round-trip; evaluate and its CLI work; bad input."""

import json
import shutil

import numpy as np
import pytest
import torch

from reloc import evaluate as evaluate_cli
from reloc import train as train_cli
from reloc.cli import run_main
from reloc.datasets import open_dataset
from reloc.geometry import Pose, quat_to_rotmat, random_view_rotation, rotation_error_deg
from reloc.posenet import evaluate as evaluate_mod
from reloc.posenet import trainer as train_mod
from reloc.posenet.augment import ViewRotation, appearance, augmented_batch, rotate_view
from reloc.posenet.checkpoint import CheckpointError, load_checkpoint, read_payload, save_checkpoint
from reloc.posenet.losses import make_loss
from reloc.posenet.predict import Predictor
from reloc.posenet.trainer import Objective, TrainConfig, build_model, make_optimizer, scene_statistics, step

TINY = {"short_side": 64, "crop_size": 56, "batch_size": 8, "freeze": 10, "jitter": 0.0, "dropout": 0.0, "map": False}


@pytest.mark.parametrize("head, optimizer, lr", [("affine", "adam", 3e-3), ("anchor", "adam", 3e-3),
                                                 ("affine", "sgd", 3e-3)])
def test_a_few_steps_lower_the_loss(rooftop_frames, head, optimizer, lr):
    data, images, pre = rooftop_frames
    cfg = TrainConfig(**TINY, head=head, optimizer=optimizer, lr=lr)
    torch.manual_seed(0)
    model = build_model(cfg, data, scene_statistics(data.positions)).train()
    loss_fn = make_loss("beta", 5.0, 1.0)
    opt = make_optimizer(model, loss_fn, cfg)
    batch = augmented_batch(images, data.positions, data.quaternions, np.arange(8), np.random.default_rng(0), pre)
    losses = [step(Objective(model, loss_fn, cfg.anchor_smoothing), opt, *batch)[0] for _ in range(12)]
    assert losses[-1] < 0.6 * losses[0], losses


@pytest.fixture(scope="module")
def tiny_checkpoint(rooftop, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    cfg = TrainConfig(**TINY, epochs=2, max_steps=3, val_every=1)
    return train_mod.train(rooftop, out, cfg)  # validated on the held-out blocks (default)


def test_train_writes_a_self_contained_checkpoint(tiny_checkpoint, rooftop):
    ckpt = load_checkpoint(tiny_checkpoint)
    # learned from the 192 training frames left after the 40 validation frames were held out
    assert ckpt.meta["model"] == {"backbone": "efficientnet_lite0", "head": "anchor", "anchors": 192, "dropout": 0.0}
    assert (ckpt.meta["train_split"], ckpt.meta["val_split"]) == ("train", "val")
    assert ckpt.meta["n_train"] == 192 and ckpt.preprocess.crop_size == 56
    assert ckpt.train_positions.shape == (192, 3) and ckpt.train_features.shape == (192, 2048)
    assert ckpt.intrinsics.width == 480
    # one anchor per training camera: every anchor is a training camera centre
    d = np.linalg.norm(ckpt.model.anchors.numpy()[:, None] - ckpt.train_positions[None], axis=2)
    assert d.min(1).max() < 1e-5 and len(np.unique(d.argmin(1))) == 192
    history = json.loads((tiny_checkpoint.parent / "history.json").read_text())
    assert "val_position_median" in history[-1] and "l_anchor" in history[-1] and "l_pos" not in history[-1]
    assert (tiny_checkpoint.parent / "train_state.pt").is_file()


def test_checkpoint_round_trip_gives_identical_predictions(tiny_checkpoint, tmp_path):
    ckpt = load_checkpoint(tiny_checkpoint)
    copy = save_checkpoint(ckpt, tmp_path / "copy.pt")
    again = load_checkpoint(copy)
    img = np.random.default_rng(0).integers(0, 255, (270, 480, 3), dtype=np.uint8)
    a = Predictor(ckpt.model, ckpt.preprocessor()).predict_center([img])[0]
    b = Predictor(again.model, again.preprocessor()).predict_center([img])[0]
    np.testing.assert_allclose(a.pose.position, b.pose.position, atol=1e-6)
    np.testing.assert_allclose(a.feature, b.feature, atol=1e-5)
    assert again.meta == ckpt.meta


def test_resume_continues_from_the_saved_epoch(tiny_checkpoint, rooftop, tmp_path):
    run = tmp_path / "resumed"
    shutil.copytree(tiny_checkpoint.parent, run)
    before = load_checkpoint(run / "model.pt").meta["epoch"]
    cfg = TrainConfig(**TINY, epochs=before + 1, max_steps=0, val_every=0)
    train_mod.train(rooftop, run, cfg, resume=True)
    resumed = load_checkpoint(run / "model.pt").meta
    assert resumed["epoch"] == before + 1 and len(resumed["history"]) == before + 1


def test_not_a_checkpoint_or_an_old_one_is_rejected_clearly(tiny_checkpoint, tmp_path):
    bad = tmp_path / "model.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="not a reloc checkpoint"):
        load_checkpoint(bad)
    torch.save({"some": torch.zeros(1)}, bad)
    with pytest.raises(CheckpointError, match="not a reloc checkpoint"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    old = read_payload(tiny_checkpoint) | {"format_version": 1}
    torch.save(old, bad)
    with pytest.raises(CheckpointError, match="format-1 reloc checkpoint; this reloc reads format 2 only: retrain"):
        load_checkpoint(bad)


def test_evaluate_cli_json_baseline_and_plot(tiny_checkpoint, rooftop, tmp_path, capsys):
    out = tmp_path / "eval.json"
    plot = tmp_path / "cdf.png"
    code = evaluate_cli.main([str(tiny_checkpoint), str(rooftop), "--split", "test", "--baseline", "nn",
                              "--json", str(out), "--plot", str(plot)])
    assert code == 0
    result = json.loads(out.read_text())
    for key in ("position_median", "rotation_median", "position_mean", "rotation_mean", "position_p90",
                "rotation_p90", "fps", "n_frames", "frames"):
        assert key in result
    assert result["n_frames"] == 70 and len(result["frames"]) == 70
    assert len(result["baseline_nn"]["position_errors"]) == 70
    assert result["baseline_nn"]["position_median"] == pytest.approx(np.median(result["baseline_nn"]["position_errors"]))
    assert plot.stat().st_size > 10_000
    assert "nearest neighbour" in capsys.readouterr().out


def test_evaluate_dense_crops(tiny_checkpoint, sevenscenes):
    result = evaluate_mod.evaluate(tiny_checkpoint, sevenscenes, "test", crops="dense", n_crops=4)
    assert result["n_frames"] == 6 and result["n_crops"] == 4


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert run_main(train_cli.main, [str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "error: dataset folder not found" in capsys.readouterr().err
    bad = tmp_path / "bad.pt"
    bad.write_text("x")
    assert run_main(evaluate_cli.main, [str(bad), str(tmp_path)]) == 2
    assert "not a reloc checkpoint" in capsys.readouterr().err


def test_cli_options_are_the_config_fields(capsys):
    with pytest.raises(SystemExit):
        train_cli.main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for flag in ("--head {anchor,affine}", "--anchors A", "--no-pretrained", "--no-squash", "--mean-image",
                 "--optimizer {adam,sgd}", "--max-steps"):
        assert flag in text
    assert "(default: 256)" in text and "(default: anchor)" in text
    args = vars(train_cli.build_parser().parse_args(["d", "--out", "o", "--head", "affine", "--no-squash"]))
    assert args["head"] == "affine" and args["squash"] is False and args["anchors"] == TrainConfig().anchors


def test_rotate_view_moves_what_the_turned_camera_sees_to_the_centre():
    fx, fy, cx, cy = 100.0, 120.0, 64.0, 48.0
    yaw = np.radians(15)
    img = np.zeros((96, 128, 3), np.uint8)
    u = cx + fx * np.tan(yaw)  # where a camera turned right by 15 degrees looks
    img[44:53, round(u) - 4:round(u) + 5] = 255
    q = np.array([np.cos(yaw / 2), 0.0, np.sin(yaw / 2), 0.0])  # a turn about the camera's y axis
    warped = rotate_view(img, quat_to_rotmat(q), fx, fy, cx, cy, fill=0)
    ys, xs = np.nonzero(warped[..., 0] > 128)
    assert abs(xs.mean() - cx) < 1.0 and abs(ys.mean() - cy) < 1.0
    assert warped[0, -1, 0] == 0  # the right edge saw beyond the original frame: filled
    turns = [random_view_rotation(20.0, np.random.default_rng(s)) for s in range(50)]
    angles = [np.degrees(2 * np.arccos(min(1.0, abs(t[0])))) for t in turns]
    assert max(angles) <= 20.0 * np.sqrt(1 + 1 / 9 + 1 / 36) + 1e-6 and max(angles) > 5


def test_view_rotation_labels_the_batch_with_the_turned_cameras(rooftop_frames):
    data, images, pre = rooftop_frames
    turn = ViewRotation.for_dataset(data, images[0].shape, 20.0)
    assert turn.fx == pytest.approx(data.intrinsics.fx * images[0].shape[1] / data.intrinsics.width)
    assert ViewRotation.for_dataset(data, images[0].shape, 0.0) is None
    idx = np.arange(4)
    batch, pos, quat = augmented_batch(images, data.positions, data.quaternions, idx, np.random.default_rng(0), pre,
                                       view_rotation=turn)
    assert batch.shape == (4, 3, 56, 56)
    np.testing.assert_allclose(pos.numpy(), data.positions[idx], rtol=1e-6)  # a turn does not move the camera
    angles = [rotation_error_deg(Pose(p, q), f.pose) for p, q, f in zip(pos.numpy(), quat.numpy(), data.frames)]
    assert 0 < max(angles) <= 20.0 * np.sqrt(1 + 1 / 9 + 1 / 36) + 1e-3
    _, _, plain = augmented_batch(images, data.positions, data.quaternions, idx, np.random.default_rng(0), pre)
    np.testing.assert_allclose(plain.numpy(), data.quaternions[idx], rtol=1e-6)


def test_appearance_changes_the_pixels_not_the_labels(rooftop_frames):
    data, images, pre = rooftop_frames
    crop = images[0][:56, :56]
    rng = np.random.default_rng(0)
    assert appearance(crop, 0.0, rng) is crop  # off: untouched
    changed = [appearance(crop, 1.0, rng) for _ in range(8)]
    assert all(c.shape == crop.shape and c.dtype == np.uint8 for c in changed)
    assert min(np.abs(c.astype(int) - crop).mean() for c in changed) > 2  # every effect on: visibly changed
    idx = np.arange(4)
    batch, pos, quat = augmented_batch(images, data.positions, data.quaternions, idx, np.random.default_rng(0), pre,
                                       appearance_probability=1.0)
    plain_batch, _, plain = augmented_batch(images, data.positions, data.quaternions, idx, np.random.default_rng(0),
                                            pre)
    assert not torch.allclose(batch, plain_batch)  # the pixels changed ...
    np.testing.assert_allclose(quat.numpy(), plain.numpy())  # ... not the camera's pose
    np.testing.assert_allclose(pos.numpy(), data.positions[idx], rtol=1e-6)


def test_affine_head_trains_and_predicts_without_anchors(sevenscenes, tmp_path):
    cfg = TrainConfig(**TINY, head="affine", epochs=1, max_steps=1, val_every=0)
    ckpt = load_checkpoint(train_mod.train(sevenscenes, tmp_path, cfg, val_split=None))
    assert ckpt.meta["model"]["head"] == "affine" and ckpt.model.anchors is None
    pred = Predictor(ckpt.model, ckpt.preprocessor()).predict_dense(np.zeros((60, 80, 3), np.uint8), 4)
    assert np.isfinite(pred.pose.position).all()


def test_default_anchor_head_with_fewer_frames_than_anchors(sevenscenes, tmp_path):
    n_train = len(open_dataset(sevenscenes, "train"))
    assert n_train < TrainConfig().anchors
    path = train_mod.train(sevenscenes, tmp_path, TrainConfig(**TINY, epochs=1, max_steps=1, val_every=0),
                           val_split=None)
    ckpt = load_checkpoint(path)
    assert ckpt.meta["model"]["anchors"] == n_train == len(ckpt.model.anchors)
    pred = Predictor(ckpt.model, ckpt.preprocessor()).predict_dense(np.zeros((60, 80, 3), np.uint8), 4)
    assert np.min(np.linalg.norm(ckpt.train_positions - pred.pose.position, axis=1)) < 1e-5  # a training camera


FROZEN_PREFIXES = ("backbone._conv_stem.", "backbone._bn0.", *(f"backbone._blocks.{i}." for i in range(10)))


@pytest.mark.parametrize("pretrained", [True, False])
def test_a_training_step_leaves_the_frozen_blocks_as_they_were_and_moves_the_rest(rooftop_frames, pretrained):
    """--freeze 10 on ImageNet weights: one step of build_model + make_optimizer + step leaves the stem and the
    first 10 blocks (weights and BatchNorm statistics) bit for bit as they were, and moves every other weight,
    the heads' included. From scratch the same --freeze is ignored (frozen random weights teach nothing):
    every weight moves (but the unused ImageNet classifier's)."""
    data, images, pre = rooftop_frames
    cfg = TrainConfig(**TINY, pretrained=pretrained)
    assert cfg.freeze == 10
    torch.manual_seed(0)
    model = build_model(cfg, data, scene_statistics(data.positions)).train()
    loss_fn = make_loss("beta", 5.0, 1.0)
    opt = make_optimizer(model, loss_fn, cfg)
    batch = augmented_batch(images, data.positions, data.quaternions, np.arange(8), np.random.default_rng(0), pre)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    step(Objective(model, loss_fn, cfg.anchor_smoothing), opt, *batch)
    after = model.state_dict()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    weights = {name for name, _ in model.named_parameters() if not name.startswith("backbone._fc.")}
    frozen = {k for k in before if k.startswith(FROZEN_PREFIXES)} if pretrained else set()
    assert not frozen & moved, sorted(frozen & moved)[:5]
    if pretrained:
        assert len(frozen & weights) > 30 and any(k.endswith("running_mean") for k in frozen)
    assert sorted(weights - frozen - moved) == []  # all the others moved: unfrozen blocks and the heads
    assert {"head.fc.weight", "head.wxyz.weight", "head.position.weight"} <= moved


def test_googlenet_from_scratch_trains_with_the_other_defaults(sevenscenes, tmp_path):
    cfg = TrainConfig(backbone="googlenet", pretrained=False, short_side=128, crop_size=112, batch_size=4,
                      epochs=1, max_steps=1, val_every=0)
    ckpt = load_checkpoint(train_mod.train(sevenscenes, tmp_path, cfg, val_split=None))
    assert ckpt.meta["model"]["backbone"] == "googlenet" and ckpt.meta["model"]["anchors"] > 0


def test_batches_drawn_ahead_in_a_thread_are_the_batches_drawn_in_turn(tiny_scene, tmp_path):
    """On a GPU the next batches are augmented in a reader thread while the GPU computes: the one random
    generator is used in the same order, so the batches are exactly those drawn one after the other."""
    trainer = train_mod.Trainer(tiny_scene, tmp_path, TrainConfig(**TINY, epochs=1), val_split=None)
    drawn = {}
    for prefetch in (False, True):
        trainer.rng = np.random.default_rng(7)
        drawn[prefetch] = list(trainer.drawn_batches(trainer.epoch_batches(), prefetch=prefetch))
    assert len(drawn[True]) == len(drawn[False]) == 5  # 40 frames, batches of 8
    for ahead, in_turn in zip(drawn[True], drawn[False]):
        assert all(torch.equal(a, b) for a, b in zip(ahead, in_turn))
