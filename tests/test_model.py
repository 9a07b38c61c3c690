"""Backbones, pretrained weights, losses, preprocessing."""

import numpy as np
import pytest
import torch

from reloc.backbones.efficientnet_lite import efficientnet_lite0, pretrained_weights_path
from reloc.geometry import Pose, rotation_error_deg
from reloc.losses import BetaLoss, LearnedWeightingLoss, make_loss, orientation_term, pose_loss
from reloc.model import BACKBONES, HEADS, ModelConfig, PoseNet, farthest_point_anchors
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


@pytest.mark.parametrize("backbone", BACKBONES)
@pytest.mark.parametrize("head", HEADS)
def test_posenet_forward_shapes_and_unit_quaternion(backbone, head):
    model = PoseNet(ModelConfig(backbone, head, anchors=5), pretrained=False, position_center=(1, 2, 3),
                    position_scale=(2, 2, 2))
    model.train()
    out = model(torch.randn(2, 3, 96, 96))
    assert out["position"].shape == (2, 3) and out["quaternion"].shape == (2, 4)
    assert out["feature"].shape == (2, 2048)
    assert ("anchor_logits" in out) == (head == "anchor") and "anchor_positions" not in out
    assert len(out.get("aux", [])) == (2 if backbone == "googlenet" else 0)  # aux only in training
    model.eval()
    with torch.no_grad():
        out = model(torch.randn(2, 3, 96, 96))
    assert "aux" not in out
    torch.testing.assert_close(out["quaternion"].norm(dim=-1), torch.ones(2))


def test_affine_head_regresses_around_the_scene_centre():
    model = PoseNet(ModelConfig(head="affine", dropout=0.0), pretrained=False, position_center=(5, -3, 2),
                    position_scale=(10, 10, 10)).eval()
    with torch.no_grad():
        model.head.position.weight.zero_()  # raw output 0: the position is the centre
        position = model(torch.randn(2, 3, 64, 64))["position"]
    torch.testing.assert_close(position, torch.tensor([[5.0, -3, 2]] * 2))
    assert model.anchors is None and "anchors" not in model.state_dict()


def test_defaults_are_defined_once():
    from reloc.trainer import TrainConfig

    assert TrainConfig().preprocess_config() == PreprocessConfig()
    assert TrainConfig().model_config(n_train=10_000) == ModelConfig()
    assert TrainConfig().model_config(n_train=7).anchors == 7  # one anchor per camera at most
    with pytest.raises(ValueError, match="unknown head"):
        ModelConfig(head="offsets")


def test_googlenet_has_no_pretrained_weights():
    with pytest.raises(ValueError, match="from scratch"):
        PoseNet(ModelConfig("googlenet"), pretrained=True)


def test_orientation_loss_treats_q_and_minus_q_alike():
    q = torch.nn.functional.normalize(torch.randn(5, 4), dim=-1)
    assert float(orientation_term(-q, q)) == pytest.approx(0.0, abs=1e-6)
    pos = torch.zeros(5, 3)
    loss, parts = BetaLoss(10.0)(pos + 1, q, pos, q)
    assert float(loss) == pytest.approx(np.sqrt(3), rel=1e-5) and parts["l_rot"] == pytest.approx(0, abs=1e-6)
    learned = LearnedWeightingLoss()
    loss, _ = learned(pos + 1, q, pos, q)
    loss.backward()
    assert float(learned.s_x.grad) != 0  # the position weight is learned from the position error


@pytest.mark.parametrize("kind", ["beta", "learned"])
def test_anchor_head_loss_has_no_position_regression_term(kind):
    torch.manual_seed(0)
    loss_fn = make_loss(kind, 10.0, 1.0)
    logits = torch.randn(4, 6, requires_grad=True)
    out = {"position": torch.zeros(4, 3), "quaternion": torch.nn.functional.normalize(torch.randn(4, 4), dim=-1),
           "anchor_logits": logits}
    target = torch.tensor([0, 1, 2, 3])
    loss, parts = pose_loss(out, torch.full((4, 3), 100.0), out["quaternion"], loss_fn, target, 0.0)
    assert "l_pos" not in parts and parts["l_rot"] == pytest.approx(0, abs=1e-6)
    expected = torch.nn.functional.cross_entropy(logits, target)  # the far true positions add nothing
    if kind == "learned":
        expected = expected + loss_fn.s_q  # L_q e^-s_q + s_q with L_q = 0
    torch.testing.assert_close(loss, expected)
    loss.backward()
    assert logits.grad.abs().sum() > 0


def test_frozen_blocks_keep_weights_and_bn_statistics():
    model = PoseNet(ModelConfig(head="affine"), pretrained=False)
    model.backbone.freeze_first(4)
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
    pre = Preprocessor(PreprocessConfig(256, 224, squash=False))
    x = pre.center(img)
    assert x.shape == (1, 3, 224, 224)
    assert float(x[0, :, :, 0].mean()) == pytest.approx(-1.0)  # black -> (0 - 0.5) / 0.5
    assert float(x[0, :, :, -1].mean()) == pytest.approx(1.0)
    resized = pre.resize(img)
    assert resized.shape == (256, 455, 3)
    offsets = dense_offsets(resized.shape, 224, 128)
    assert 100 <= len(offsets) <= 160 and len(set(offsets)) == len(offsets)
    assert pre.crops_to_tensor(resized, offsets).shape == (len(offsets), 3, 224, 224)
    assert Preprocessor(PreprocessConfig(256, 224, squash=True)).resize(img).shape == (256, 256, 3)


def test_dense_prediction_averages_crops():
    model = PoseNet(ModelConfig(anchors=4), pretrained=False).eval()
    pred = Predictor(model, Preprocessor(PreprocessConfig(64, 56)))
    img = np.random.default_rng(0).integers(0, 255, (72, 128, 3), dtype=np.uint8)
    dense = pred.predict_dense(img, 8)
    centre = pred.predict_center([img])[0]
    assert isinstance(dense.pose, Pose) and dense.feature.shape == (2048,)
    assert rotation_error_deg(dense.pose, centre.pose) < 30  # same image: nearby poses


def test_anchor_head_predicts_the_most_likely_training_camera():
    path = np.stack([np.linspace(0, 10, 50), np.zeros(50), np.zeros(50)], 1)
    anchors = farthest_point_anchors(path, 6)
    assert len(anchors) == 6 and np.ptp(anchors[:, 0]) == pytest.approx(10.0)  # both ends are anchors
    assert len(farthest_point_anchors(path[:4], 6)) == 4  # never more anchors than cameras
    torch.manual_seed(0)
    model = PoseNet(ModelConfig(anchors=6, dropout=0.0), pretrained=False, position_center=(5, 0, 0),
                    position_scale=(3, 1, 1))
    model.set_anchors(path)
    torch.testing.assert_close(model.anchors, torch.tensor(anchors, dtype=torch.float32))  # scene units
    np.testing.assert_array_equal(model.nearest_anchor(torch.tensor(anchors + 0.1)).numpy(), np.arange(6))
    model.eval()
    out = model(torch.randn(3, 3, 64, 64))
    torch.testing.assert_close(out["position"], model.anchors[out["anchor_logits"].argmax(1)])
    # anchors are a buffer: a checkpointed state dict brings them back
    again = PoseNet(ModelConfig(anchors=6), pretrained=False)
    again.load_state_dict(model.state_dict())
    torch.testing.assert_close(again.anchors, model.anchors)


def test_dense_position_votes_for_one_anchor_instead_of_averaging_places():
    from reloc.predict import dense_position

    logits = np.array([[5.0, 0.0], [4.0, 0.0], [0.0, 3.0]])  # two crops pick anchor 0, one anchor 1
    candidates = np.array([[[0.0, 0, 0], [10, 0, 0]], [[0.2, 0, 0], [10, 0, 0]], [[0.4, 0, 0], [10, 0, 0]]])
    out = {"anchor_logits": logits, "anchor_positions": candidates, "position": candidates[[0, 1, 2], [0, 0, 1]]}
    np.testing.assert_allclose(dense_position(out), [0.1, 0, 0])  # the crops that picked anchor 0
    np.testing.assert_allclose(dense_position({"position": out["position"]}), [(0 + 0.2 + 10) / 3, 0, 0])
