"""Backbones, pretrained weights, losses, preprocessing."""

import cv2
import numpy as np
import pytest
import torch

from reloc.posenet.backbones.efficientnet_lite import efficientnet_lite0, pretrained_weights_path
from reloc.posenet.losses import BetaLoss, LearnedWeightingLoss, make_loss, orientation_term, pose_loss
from reloc.posenet.network import BACKBONES, HEADS, ModelConfig, PoseNet, farthest_point_anchors
from reloc.posenet.predict import Predictor
from reloc.posenet.preprocess import PreprocessConfig, Preprocessor, dense_offsets, load_rgb, shrink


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
    from reloc.posenet.trainer import TrainConfig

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


def test_a_large_frame_is_shrunk_by_halves_first_close_to_the_direct_area_filter(rooftop):
    """A phone-sized frame (a rooftop image upscaled to 1920x1080, as the streaming benchmark does) to the
    model's 184x184 is halved first (OpenCV's fast path); the result is the direct area filter's within
    2 grey levels at 99 % of its pixels (0.3 on average). A frame less than 4x larger is resized directly, as the training images were
    (480x270: the very same pixels)."""
    from reloc.datasets import open_dataset

    small = load_rgb(open_dataset(rooftop, "test").frames[0].image_path)
    big = cv2.resize(small, (1920, 1080), interpolation=cv2.INTER_CUBIC)
    difference = np.abs(shrink(big, (184, 184)).astype(int) - cv2.resize(big, (184, 184), interpolation=cv2.INTER_AREA))
    assert np.percentile(difference, 99) <= 2 and difference.mean() < 0.5
    np.testing.assert_array_equal(shrink(small, (184, 184)), cv2.resize(small, (184, 184), interpolation=cv2.INTER_AREA))
    assert shrink(small, small.shape[1::-1]) is small


def turn_about_z(angles: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions (w, x, y, z) turning by ``angles`` radians about the z axis."""
    half = np.asarray(angles, dtype=np.float64) / 2
    return np.stack([np.cos(half), 0 * half, 0 * half, np.sin(half)], 1)


def circular_mean_turn(angles: np.ndarray) -> np.ndarray:
    """The sign-invariant mean rotation of turns about one axis in closed form: the turn by the circular mean
    atan2(sum sin, sum cos) (the top eigenvector of sum q q^T in the (w, z) plane), with w >= 0."""
    q = turn_about_z([np.arctan2(np.sin(angles).sum(), np.cos(angles).sum())])[0]
    return q if q[0] >= 0 else -q


class CropProbe(torch.nn.Module):
    """A stand-in network whose outputs are known functions of each crop: position = the crop's per-channel
    mean; quaternion = a turn about z by twice the red mean (radians), negated (the same rotation) where the green
    mean is positive; feature = the three means tiled to 2048. Records the batches it sees."""

    def __init__(self):
        super().__init__()
        self.batches = []

    def forward(self, x):
        self.batches.append(x.clone())
        m = x.mean((2, 3))
        q = torch.from_numpy(turn_about_z(2 * m[:, 0].double().numpy())).float()
        q = torch.where((m[:, 1] > 0)[:, None], -q, q)
        return {"position": m, "quaternion": q, "feature": m.repeat(1, 683)[:, :2048]}


def test_dense_prediction_is_the_mean_position_and_mean_rotation_of_the_crops():
    """Without anchors the dense pose is the mean of the crops' positions and the sign-invariant mean of their
    rotations (Predictor.predict_dense), the feature the crops' mean feature; checked against per-crop outputs
    computed here from the crops' pixels."""
    pre = Preprocessor(PreprocessConfig(96, 56, squash=False))
    h, w = 72, 160  # resized to 96 x 213: a 2 x 10 grid of crops for n = 20
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([255 * (xx / (w - 1)) ** 2, 255 * yy / (h - 1), 255 * (xx * yy) / ((w - 1) * (h - 1))], 2)
    img = img.round().astype(np.uint8)  # red grows left to right, green top to bottom: every crop differs
    probe = CropProbe()
    dense = Predictor(probe, pre).predict_dense(img, 20)

    resized = pre.resize(img)
    offsets = dense_offsets(resized.shape, 56, 20)
    assert len(offsets) == 20 and probe.batches[0].shape == (20, 3, 56, 56)  # one batch of all the crops
    means = np.array([(resized[y:y + 56, x:x + 56] / 255.0 - 0.5).mean((0, 1)) / 0.5 for y, x in offsets])
    assert np.ptp(2 * means[:, 0]) > 2.0 and (means[:, 1] > 0).any() and (means[:, 1] < 0).any()  # both signs
    np.testing.assert_allclose(dense.pose.position, means.mean(0), atol=1e-6)
    expected_q = circular_mean_turn(2 * means[:, 0])
    np.testing.assert_allclose(dense.pose.quaternion * np.sign(dense.pose.quaternion[0]), expected_q, atol=1e-6)
    np.testing.assert_allclose(dense.feature[:6], np.tile(means.mean(0), 2), atol=1e-6)
    assert dense.feature.shape == (2048,) and dense.confidence is None
    # not the centre crop's pose: the dense grid moved it
    centre = Predictor(CropProbe(), pre).predict_center([img])[0]
    assert np.linalg.norm(centre.pose.position - dense.pose.position) > 0.05


class TableBackend:
    """A backend returning fixed per-crop outputs (row i for the i-th crop of the batch)."""

    name = "table"

    def __init__(self, outputs: dict[str, np.ndarray]):
        self.outputs = {k: np.asarray(v, np.float32) for k, v in outputs.items()}
        self.batch_shapes = []

    def __call__(self, batch):
        self.batch_shapes.append(tuple(batch.shape))
        assert len(batch) == len(self.outputs["position"])
        return self.outputs


ANCHOR_CASES = {
    # 5 crops lean to anchor 0, 4 crops are sure of anchor 1: mean probabilities 0.378 / 0.522 / 0.1, so
    # anchor 1 wins the vote (not the crop majority) and its 4 voters place the camera
    "voted": ([[0.6, 0.3, 0.1]] * 5 + [[0.1, 0.8, 0.1]] * 4, [5, 6, 7, 8], 4.7 / 9),
    # no crop's own top anchor is anchor 0, yet it has the highest mean (0.4511): the crop most confident
    # in it (crop 2, 0.47) decides alone
    "no voter": ([[0.46, 0.54, 1e-6]] * 2 + [[0.47, 0.53, 1e-6]] + [[0.46, 0.54, 1e-6]]
                 + [[0.44, 1e-6, 0.56]] * 5, [2], (3 * 0.46 + 0.47 + 5 * 0.44) / 9),
}


@pytest.mark.parametrize("case", ANCHOR_CASES)
def test_dense_prediction_with_anchors_places_the_camera_where_the_voted_anchors_crops_do(case):
    probs, voters, confidence = ANCHOR_CASES[case]
    probs = np.array(probs)
    probs /= probs.sum(1, keepdims=True)
    n = len(probs)
    rng = np.random.default_rng(1)
    positions = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0]])[probs.argmax(1)] + rng.normal(0, 0.1, (n, 3))
    angles = rng.uniform(-0.5, 0.5, n)
    quats = turn_about_z(angles) * rng.choice([-1.0, 1.0], n)[:, None]  # some as -q: the same rotation
    features = rng.normal(size=(n, 2048))
    backend = TableBackend({"position": positions, "quaternion": quats, "feature": features,
                            "anchor_logits": np.log(probs)})
    pre = Preprocessor(PreprocessConfig(64, 56))  # squashed to 64 x 64: a 3 x 3 grid of crops for n = 8
    dense = Predictor(backend, pre).predict_dense(np.zeros((72, 128, 3), np.uint8), 8)
    assert backend.batch_shapes == [(9, 3, 56, 56)]
    np.testing.assert_allclose(dense.pose.position, positions.astype(np.float32)[voters].mean(0), atol=1e-6)
    # the rotation is every crop's, voters or not
    np.testing.assert_allclose(dense.pose.quaternion * np.sign(dense.pose.quaternion[0]),
                               circular_mean_turn(angles), atol=1e-6)
    assert dense.confidence == pytest.approx(confidence, abs=1e-6)
    np.testing.assert_allclose(dense.feature, features.astype(np.float32).mean(0), atol=1e-6)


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
    from reloc.posenet.predict import dense_position

    logits = np.array([[5.0, 0.0], [4.0, 0.0], [0.0, 3.0]])  # two crops pick anchor 0, one anchor 1
    candidates = np.array([[[0.0, 0, 0], [10, 0, 0]], [[0.2, 0, 0], [10, 0, 0]], [[0.4, 0, 0], [10, 0, 0]]])
    out = {"anchor_logits": logits, "anchor_positions": candidates, "position": candidates[[0, 1, 2], [0, 0, 1]]}
    np.testing.assert_allclose(dense_position(out), [0.1, 0, 0])  # the crops that picked anchor 0
    np.testing.assert_allclose(dense_position({"position": out["position"]}), [(0 + 0.2 + 10) / 3, 0, 0])
