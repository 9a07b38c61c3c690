"""Backbones, pretrained weights, losses, preprocessing."""

import numpy as np
import pytest
import torch

from reloc.backbones.efficientnet_lite import efficientnet_lite0, pretrained_weights_path
from reloc.geometry import Pose, rotation_error_deg
from reloc.losses import BetaLoss, LearnedWeightingLoss, orientation_term
from reloc.model import PoseNet
from reloc.predict import Predictor
from reloc.preprocess import PreprocessConfig, Preprocessor, dense_offsets, load_rgb


def test_pretrained_weights_load_strictly_and_are_confident_on_real_frames(rooftop):
    state = torch.load(pretrained_weights_path(), map_location="cpu", weights_only=True)
    model = efficientnet_lite0(pretrained=True).eval()
    assert set(model.state_dict()) == set(state)  # strict=True passed; same key set both ways
    frames = sorted((rooftop / "images").glob("*.png"))[::60]
    pre = Preprocessor()
    x = torch.cat([pre.center(load_rgb(f)) for f in frames])
    with torch.no_grad():
        top1 = model.classify(x).softmax(-1).max(-1).values
        random_top1 = efficientnet_lite0(pretrained=False).eval().classify(x).softmax(-1).max(-1).values
    # Random weights give ~1/1000 everywhere; the ImageNet weights are far more confident.
    assert random_top1.max() < 0.01
    assert top1.mean() > 0.1 and top1.max() > 0.5


@pytest.mark.parametrize("backbone", ["efficientnet_lite0", "googlenet"])
def test_posenet_forward_shapes_and_unit_quaternion(backbone):
    model = PoseNet(backbone, pretrained=False, position_center=(1, 2, 3), position_scale=(2, 2, 2))
    model.train()
    out = model(torch.randn(2, 3, 96, 96))
    assert out["position"].shape == (2, 3) and out["quaternion"].shape == (2, 4)
    assert out["feature"].shape == (2, 2048)
    assert len(out.get("aux", [])) == (2 if backbone == "googlenet" else 0)  # aux only in training
    model.eval()
    with torch.no_grad():
        out = model(torch.randn(2, 3, 96, 96))
    assert "aux" not in out
    torch.testing.assert_close(out["quaternion"].norm(dim=-1), torch.ones(2))


def test_googlenet_has_no_pretrained_weights():
    with pytest.raises(ValueError, match="from scratch"):
        PoseNet("googlenet", pretrained=True)


def test_orientation_loss_treats_q_and_minus_q_alike():
    q = torch.nn.functional.normalize(torch.randn(5, 4), dim=-1)
    assert float(orientation_term(-q, q)) == pytest.approx(0.0, abs=1e-6)
    pos = torch.zeros(5, 3)
    loss, parts = BetaLoss(10.0)(pos + 1, q, pos, q)
    assert float(loss) == pytest.approx(np.sqrt(3), rel=1e-5) and parts["l_rot"] == pytest.approx(0, abs=1e-6)
    learned = LearnedWeightingLoss()
    loss, _ = learned(pos + 1, q, pos, q)
    assert loss.requires_grad and learned.s_x.requires_grad


def test_frozen_blocks_keep_weights_and_bn_statistics():
    model = PoseNet(pretrained=False)
    model.freeze_backbone_blocks(4)
    model.train()
    before = {k: v.clone() for k, v in model.backbone._blocks[0].state_dict().items()}
    out = model(torch.randn(2, 3, 64, 64))
    (out["position"].sum() + out["quaternion"].sum()).backward()
    assert model.backbone._blocks[0]._depthwise_conv.weight.grad is None
    for k, v in model.backbone._blocks[0].state_dict().items():
        torch.testing.assert_close(v, before[k])
    assert model.backbone._blocks[10]._depthwise_conv.weight.grad is not None


def test_preprocess_resizes_short_side_and_crops_centre():
    img = np.zeros((270, 480, 3), np.uint8)
    img[:, 240:] = 255  # right half white
    pre = Preprocessor(PreprocessConfig(256, 224))
    x = pre.center(img)
    assert x.shape == (1, 3, 224, 224)
    assert float(x[0, :, :, 0].mean()) == pytest.approx(-1.0)  # black -> (0 - 0.5) / 0.5
    assert float(x[0, :, :, -1].mean()) == pytest.approx(1.0)
    offsets = dense_offsets((256, 455, 3), 224, 128)
    assert 100 <= len(offsets) <= 160 and len(set(offsets)) == len(offsets)
    assert pre.dense(img, 128).shape == (len(offsets), 3, 224, 224)


def test_dense_prediction_averages_crops():
    model = PoseNet(pretrained=False).eval()
    pred = Predictor(model, Preprocessor(PreprocessConfig(64, 56)))
    img = np.random.default_rng(0).integers(0, 255, (72, 128, 3), dtype=np.uint8)
    dense = pred.predict_dense(img, 8)
    centre = pred.predict_center([img])[0]
    assert isinstance(dense.pose, Pose) and dense.feature.shape == (2048,)
    assert rotation_error_deg(dense.pose, centre.pose) < 30  # same image: nearby poses


def test_normalised_feature_head_ignores_the_feature_magnitude():
    from reloc.model import PoseRegressor

    torch.manual_seed(0)
    head = PoseRegressor(16, dropout=0.0, normalize=True).eval()
    x = torch.randn(3, 16)
    xyz, q, f = head(x)
    with torch.no_grad():  # twice the activations, same direction
        head.fc.weight.mul_(2.0)
        head.fc.bias.mul_(2.0)
    xyz2, q2, f2 = head(x)
    torch.testing.assert_close(f2, 2 * f)
    torch.testing.assert_close(xyz2, xyz)
    torch.testing.assert_close(q2, q)


def test_anchor_head_picks_the_best_anchor_and_refines_it():
    from reloc.model import farthest_point_anchors

    path = np.stack([np.linspace(0, 10, 50), np.zeros(50), np.zeros(50)], 1)
    anchors = farthest_point_anchors(path, 6)
    assert len(anchors) == 6 and np.ptp(anchors[:, 0]) == pytest.approx(10.0)  # both ends are anchors
    torch.manual_seed(0)
    model = PoseNet(pretrained=False, dropout=0.0, position_center=(5, 0, 0), position_scale=(3, 1, 1), anchors=6)
    model.set_anchors(path)
    np.testing.assert_allclose(model.anchor_distances(torch.tensor(anchors, dtype=torch.float32)).argmin(1).numpy(), np.arange(6))
    model.eval()
    out = model(torch.randn(2, 3, 64, 64))
    best = out["anchor_logits"].argmax(1)
    torch.testing.assert_close(out["position"], out["anchor_positions"][torch.arange(2), best])
    # anchors are a buffer: a checkpointed state dict brings them back
    again = PoseNet(pretrained=False, anchors=6)
    again.load_state_dict(model.state_dict())
    torch.testing.assert_close(again.anchor_head.anchors, model.anchor_head.anchors)


def test_anchor_head_without_offsets_predicts_a_training_camera():
    cameras = np.random.default_rng(0).normal(size=(7, 3))
    torch.manual_seed(0)
    model = PoseNet(pretrained=False, dropout=0.0, anchors=7, anchor_offsets=False)
    model.set_anchors(cameras)  # as many anchors as cameras: every camera is one
    assert model.anchor_head.offsets is None
    out = model.eval()(torch.randn(3, 3, 64, 64))
    picked = cameras[np.linalg.norm(out["position"].detach().numpy()[:, None] - cameras[None], axis=2).argmin(1)]
    np.testing.assert_allclose(out["position"].detach().numpy(), picked, atol=1e-5)


def test_dense_position_votes_for_one_anchor_instead_of_averaging_places():
    from reloc.predict import dense_position

    logits = np.array([[5.0, 0.0], [4.0, 0.0], [0.0, 3.0]])  # two crops pick anchor 0, one anchor 1
    candidates = np.array([[[0.0, 0, 0], [10, 0, 0]], [[0.2, 0, 0], [10, 0, 0]], [[0.4, 0, 0], [10, 0, 0]]])
    out = {"anchor_logits": logits, "anchor_positions": candidates, "position": candidates[[0, 1, 2], [0, 0, 1]]}
    np.testing.assert_allclose(dense_position(out), [0.1, 0, 0])  # the crops that picked anchor 0
    np.testing.assert_allclose(dense_position({"position": out["position"]}), [(0 + 0.2 + 10) / 3, 0, 0])
