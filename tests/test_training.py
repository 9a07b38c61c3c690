"""A few training steps lower the loss; checkpoints round-trip; evaluate and its CLI work; bad input."""

import json

import numpy as np
import pytest
import torch

from reloc import evaluate as evaluate_mod
from reloc import train as train_mod
from reloc.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from reloc.datasets import open_dataset
from reloc.losses import make_loss
from reloc.model import PoseNet
from reloc.predict import Predictor
from reloc.preprocess import PreprocessConfig, Preprocessor
from reloc.train import TrainConfig, make_batch, make_optimizer, scene_statistics, training_loss

TINY = dict(short_side=64, crop_size=56, batch_size=8, freeze=10, jitter=0.0, dropout=0.0)


def test_a_few_steps_lower_the_loss(rooftop):
    data = open_dataset(rooftop, "train")
    frames = data.frames[:8]
    pre = Preprocessor(PreprocessConfig(64, 56))
    images = [pre.resize(np.asarray(train_mod.load_rgb(f.image_path))) for f in frames]
    stats = scene_statistics(data.positions)
    cfg = TrainConfig(**TINY, lr=3e-3)
    torch.manual_seed(0)
    model = PoseNet(pretrained=True, dropout=0.0, position_center=stats["center"], position_scale=stats["scale"])
    model.freeze_backbone_blocks(cfg.freeze)
    model.train()
    loss_fn = make_loss("beta", 5.0, 1.0)
    opt = make_optimizer(model, loss_fn, cfg)
    rng = np.random.default_rng(0)
    idx = np.arange(8)
    batch, _, _ = make_batch(images, idx, pre, 0.0, rng)
    pos = torch.tensor(np.array([f.pose.position for f in frames]), dtype=torch.float32)
    quat = torch.tensor(np.array([f.pose.quaternion for f in frames]), dtype=torch.float32)
    losses = []
    for _ in range(12):
        loss, _ = training_loss(model, loss_fn, batch, pos, quat, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert losses[-1] < 0.6 * losses[0], losses


@pytest.fixture(scope="module")
def tiny_checkpoint(rooftop, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    cfg = TrainConfig(**TINY, epochs=2, max_steps=3, val_every=1)
    path = train_mod.train(rooftop, out, cfg, val_split="test", quiet=True)
    return path


def test_train_writes_a_self_contained_checkpoint(tiny_checkpoint, rooftop):
    ckpt = load_checkpoint(tiny_checkpoint)
    assert ckpt.meta["backbone"] == "efficientnet_lite0" and ckpt.meta["n_train"] == 232
    assert ckpt.preprocess.crop_size == 56
    assert ckpt.train_positions.shape == (232, 3) and ckpt.train_features.shape == (232, 2048)
    assert ckpt.intrinsics.width == 480
    assert ckpt.meta["anchors"] == 232 and ckpt.model.anchor_head.offsets is None  # the default head
    history = json.loads((tiny_checkpoint.parent / "history.json").read_text())
    assert "val_position_median" in history[-1]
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
    import shutil

    run = tmp_path / "resumed"
    shutil.copytree(tiny_checkpoint.parent, run)
    before = load_checkpoint(run / "model.pt").meta["epoch"]
    cfg = TrainConfig(**TINY, epochs=before + 1, max_steps=0, val_every=0)
    train_mod.train(rooftop, run, cfg, val_split=None, resume=True, quiet=True)
    assert load_checkpoint(run / "model.pt").meta["epoch"] == before + 1


def test_not_a_checkpoint_is_rejected_clearly(tmp_path):
    bad = tmp_path / "model.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="not a reloc checkpoint"):
        load_checkpoint(bad)
    torch.save({"some": torch.zeros(1)}, bad)
    with pytest.raises(CheckpointError, match="not a reloc checkpoint"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")


def test_evaluate_cli_json_baseline_and_plot(tiny_checkpoint, sevenscenes, rooftop, tmp_path, capsys):
    out = tmp_path / "eval.json"
    plot = tmp_path / "cdf.png"
    code = evaluate_mod.main([str(tiny_checkpoint), str(rooftop), "--split", "test", "--baseline", "nn",
                              "--json", str(out), "--plot", str(plot)])
    assert code == 0
    result = json.loads(out.read_text())
    for key in ("position_median", "rotation_median", "position_mean", "rotation_mean", "position_p90",
                "rotation_p90", "fps", "n_frames", "frames"):
        assert key in result
    assert result["n_frames"] == 70 and len(result["frames"]) == 70
    assert result["baseline_nn"]["position_median"] >= 0
    assert plot.stat().st_size > 10_000
    assert "nearest neighbour" in capsys.readouterr().out


def test_evaluate_dense_crops(tiny_checkpoint, sevenscenes):
    result = evaluate_mod.evaluate(tiny_checkpoint, sevenscenes, "test", crops="dense", n_crops=4, quiet=True)
    assert result["n_frames"] == 6 and result["n_crops"] == 4


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert train_mod.main([str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "error: dataset folder not found" in capsys.readouterr().err
    bad = tmp_path / "bad.pt"
    bad.write_text("x")
    assert evaluate_mod.main([str(bad), str(tmp_path)]) == 2
    assert "not a reloc checkpoint" in capsys.readouterr().err


def test_crop_rotation_targets_turn_towards_the_crop():
    from reloc.geometry import Pose, quat_to_rotmat
    from reloc.train import crop_rotation_targets

    q = np.array([[1.0, 0, 0, 0]])
    turned = crop_rotation_targets(q, [(50.0, 0.0)], (100.0, 100.0))[0]
    forward = quat_to_rotmat(turned) @ [0, 0, 1]
    assert forward[0] > 0.4 and abs(forward[1]) < 1e-9  # turned right (towards +x), no pitch
    assert Pose([0, 0, 0], turned).quaternion[0] == pytest.approx(np.cos(np.arctan(0.5) / 2))


def test_rotate_view_moves_what_the_turned_camera_sees_to_the_centre():
    from reloc.geometry import quat_to_rotmat, random_view_rotation
    from reloc.preprocess import rotate_view

    fx, fy, cx, cy = 100.0, 120.0, 64.0, 48.0
    yaw = np.radians(15)
    img = np.zeros((96, 128, 3), np.uint8)
    u = cx + fx * np.tan(yaw)  # where a camera turned right by 15 degrees looks
    img[44:53, round(u) - 4:round(u) + 5] = 255
    q = np.array([np.cos(yaw / 2), 0.0, np.sin(yaw / 2), 0.0])  # same convention as crop_camera_rotation
    warped = rotate_view(img, quat_to_rotmat(q), fx, fy, cx, cy, fill=0)
    ys, xs = np.nonzero(warped[..., 0] > 128)
    assert abs(xs.mean() - cx) < 1.0 and abs(ys.mean() - cy) < 1.0
    assert warped[0, -1, 0] == 0  # the right edge saw beyond the original frame: filled
    turns = [random_view_rotation(20.0, np.random.default_rng(s)) for s in range(50)]
    angles = [np.degrees(2 * np.arccos(min(1.0, abs(t[0])))) for t in turns]
    assert max(angles) <= 20.0 * np.sqrt(1 + 1 / 9 + 1 / 36) + 1e-6 and max(angles) > 5


def test_view_rotation_labels_the_batch_with_the_turned_cameras(rooftop):
    from reloc.train import view_rotation_for

    data = open_dataset(rooftop, "train")
    pre = Preprocessor(PreprocessConfig(64, 56))
    images = [pre.resize(train_mod.load_rgb(f.image_path)) for f in data.frames[:4]]
    turn = view_rotation_for(data, images[0].shape, 20.0)
    assert turn is not None and turn.fx == pytest.approx(data.intrinsics.fx * images[0].shape[1] / data.intrinsics.width)
    assert view_rotation_for(data, images[0].shape, 0.0) is None
    _, _, turns = make_batch(images, np.arange(4), pre, 0.0, np.random.default_rng(0), turn)
    assert turns.shape == (4, 4) and not np.allclose(turns, [1, 0, 0, 0])
    _, _, none = make_batch(images, np.arange(4), pre, 0.0, np.random.default_rng(0))
    np.testing.assert_allclose(none, np.tile([1.0, 0, 0, 0], (4, 1)))


def test_default_anchor_head_with_fewer_frames_than_anchors(sevenscenes, tmp_path):
    n_train = len(open_dataset(sevenscenes, "train"))
    assert n_train < TrainConfig().anchors
    path = train_mod.train(sevenscenes, tmp_path, TrainConfig(**TINY, epochs=1, max_steps=1, val_every=0),
                           val_split=None, quiet=True)
    ckpt = load_checkpoint(path)
    assert ckpt.meta["anchors"] == n_train == len(ckpt.model.anchor_head.anchors)
    img = np.zeros((60, 80, 3), np.uint8)
    assert np.isfinite(Predictor(ckpt.model, ckpt.preprocessor()).predict_dense(img, 4).pose.position).all()


def test_googlenet_from_scratch_trains_with_the_other_defaults(sevenscenes, tmp_path):
    cfg = TrainConfig(backbone="googlenet", pretrained=False, short_side=128, crop_size=112, batch_size=4,
                      epochs=1, max_steps=1, val_every=0)
    assert cfg.freeze > 0  # ignored from scratch instead of failing: frozen random weights teach nothing
    ckpt = load_checkpoint(train_mod.train(sevenscenes, tmp_path, cfg, val_split=None, quiet=True))
    assert ckpt.meta["backbone"] == "googlenet" and ckpt.meta["anchors"] > 0


def test_weight_average_is_an_exponential_moving_average():
    model = PoseNet(pretrained=False, anchors=4)
    averaged = train_mod.weight_average(model, 0.75, None)
    first = model.head.fc.weight.detach().clone()
    averaged.update_parameters(model)  # the first update copies the weights
    with torch.no_grad():
        model.head.fc.weight.add_(1.0)
    averaged.update_parameters(model)
    torch.testing.assert_close(averaged.module.head.fc.weight, first + 0.25)  # 0.75 * w + 0.25 * (w + 1)
    assert train_mod.weight_average(model, 0.0, None) is None


def test_ema_checkpoint_holds_the_average_and_resumes_from_the_raw_weights(sevenscenes, tmp_path):
    cfg = TrainConfig(**TINY, epochs=3, val_every=0, ema=0.5, anchor_smoothing=0.1)  # one step an epoch
    path = train_mod.train(sevenscenes, tmp_path, cfg, val_split=None, quiet=True)
    published = load_checkpoint(path).model.state_dict()
    raw = train_mod.read_payload(tmp_path / "train_state.pt")["extra"]["model"]
    name = "anchor_head.logits.weight"
    assert not torch.allclose(published[name], raw[name])  # an average of three steps, not the last one
    cfg = TrainConfig(**TINY, epochs=4, val_every=0, ema=0.5)
    train_mod.train(sevenscenes, tmp_path, cfg, val_split=None, resume=True, quiet=True)
    assert load_checkpoint(path).meta["epoch"] == 4


def test_zoom_crops_are_resized_views_of_another_focal_length():
    rng = np.random.default_rng(0)
    sides = [train_mod.zoomed_crop_side(100, 1.25, (120, 200, 3), rng) for _ in range(200)]
    assert min(sides) >= 80 and max(sides) == 120 and len(set(sides)) > 10  # [100/1.25, 100*1.25] within the image
    assert train_mod.zoomed_crop_side(100, 1.0, (120, 200, 3), rng) == 100
    # a flat-coloured image stays flat: the crop is resized, not padded
    pre = Preprocessor(PreprocessConfig(64, 56))
    flat = [np.full((64, 64, 3), 200, np.uint8)]
    batch, shifts, _ = make_batch(flat * 8, np.arange(8), pre, 0.0, np.random.default_rng(1), zoom=1.3)
    assert batch.shape == (8, 3, 56, 56) and torch.allclose(batch, batch[:1, :, :1, :1].expand_as(batch))
    assert all(abs(dx) <= 11 and abs(dy) <= 11 for dx, dy in shifts)  # smallest crop 43 px of 64
