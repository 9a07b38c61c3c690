"""The view bank: the frozen blocks' output stored once gives the same poses as the full network, its
labels follow the augmentation, and training from it works end to end."""

from functools import partial

import numpy as np
import torch

from reloc import train as train_mod
from reloc.checkpoint import load_checkpoint
from reloc.datasets import open_dataset
from reloc.model import PoseNet
from reloc.predict import native_bf16
from reloc.preprocess import PreprocessConfig, Preprocessor
from reloc.train import TrainConfig, augmented_batch, view_rotation_for
from reloc.view_bank import ViewBank


def tiny_model(freeze: int) -> PoseNet:
    torch.manual_seed(0)
    model = PoseNet(pretrained=True, dropout=0.0, anchors=4)
    model.set_anchors(np.random.default_rng(0).normal(size=(10, 3)))
    model.freeze_backbone_blocks(freeze)
    return model.eval()


def test_forward_is_frozen_part_then_the_rest():
    x = torch.randn(2, 3, 64, 64)
    for freeze in (0, 8, 16):
        model = tiny_model(freeze)
        assert model.has_frozen_blocks() == (freeze > 0)
        with torch.no_grad():
            whole, split = model(x), model.forward_from_frozen(model.frozen_features(x))
        for key in ("position", "quaternion", "feature", "anchor_logits"):
            torch.testing.assert_close(whole[key], split[key])
    assert tiny_model(0).frozen_features(x) is x  # nothing frozen: nothing to precompute


def test_bank_stores_the_frozen_output_and_labels_of_each_drawn_view(rooftop):
    data = open_dataset(rooftop, "train")
    pre = Preprocessor(PreprocessConfig(64, 56))
    images = [pre.resize(train_mod.load_rgb(f.image_path)) for f in data.frames[:5]]
    turn = view_rotation_for(data, images[0].shape, 20.0)
    draw = partial(augmented_batch, images, data.positions[:5], data.quaternions[:5], preprocessor=pre,
                   jitter=0.0, view_rotation=turn, novel_views=None, crop_focal=None)
    model = tiny_model(8)
    bank = ViewBank.build(model, draw, 5, views=3, batch_size=2, rng=np.random.default_rng(1), quiet=True)
    assert bank.features.shape[:2] == (5, 3) and bank.features.dtype == torch.float16
    # Replaying the same random draws gives the same views, so the stored features can be checked.
    rng = np.random.default_rng(1)
    images_0, pos_0, quat_0 = draw(np.arange(2), rng)
    with torch.no_grad():
        expected = model.frozen_features(images_0)
    torch.testing.assert_close(bank.features[:2, 0].float(), expected, atol=2e-2, rtol=1e-2)
    torch.testing.assert_close(bank.quaternions[:2, 0], quat_0)
    np.testing.assert_allclose(bank.positions[:, 0].numpy(), data.positions[:5], rtol=1e-6)
    # Turned views of one frame keep its position and differ in orientation.
    assert not torch.allclose(bank.quaternions[0, 0], bank.quaternions[0, 1])
    feats, pos, quat = bank.batch(np.array([4, 0]), np.random.default_rng(0))
    assert feats.dtype == torch.float32 and feats.shape[0] == 2
    np.testing.assert_allclose(pos.numpy(), data.positions[[4, 0]], rtol=1e-6)


def test_training_from_a_view_bank_writes_a_working_checkpoint(sevenscenes, tmp_path):
    cfg = TrainConfig(short_side=64, crop_size=56, batch_size=4, freeze=10, epochs=2, view_bank=2, val_every=1)
    ckpt = load_checkpoint(train_mod.train(sevenscenes, tmp_path, cfg, val_split="test", quiet=True))
    assert ckpt.meta["config"]["view_bank"] == 2 and len(ckpt.meta["history"]) == 2
    assert np.isfinite(ckpt.meta["history"][-1]["val_position_median"])


def test_bf16_default_follows_the_cpu():
    assert TrainConfig().bf16 == native_bf16() and isinstance(native_bf16(), bool)
