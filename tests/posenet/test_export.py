"""reloc.export and the ONNX Runtime backend: same poses as torch on real frames, a cached graph that
follows its checkpoint, and the model variants."""

import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from reloc import export as export_cli
from reloc import run
from reloc.datasets import open_dataset
from reloc.errors import output_error
from reloc.geometry import position_error, rotation_error_deg
from reloc.posenet import export
from reloc.posenet.checkpoint import file_sha256, load_checkpoint, save_checkpoint
from reloc.posenet.network import ModelConfig, PoseNet
from reloc.posenet.predict import OnnxRuntimeBackend, Predictor, TorchBackend
from reloc.posenet.preprocess import load_rgb
from reloc.posenet.trainer import train
from reloc.stream.tum import read_tum
from tests.inputs import TINY_TRAIN

pytest.importorskip("onnxruntime")

TINY = replace(TINY_TRAIN, map=False)  # no map: these tests compare the network's poses only


@pytest.fixture(scope="module")
def anchor_model(rooftop, tmp_path_factory) -> Path:
    return train(rooftop, tmp_path_factory.mktemp("anchor"), TINY, val_split=None)


@pytest.fixture(scope="module")
def affine_model(rooftop, tmp_path_factory) -> Path:
    return train(rooftop, tmp_path_factory.mktemp("affine"), replace(TINY, head="affine"), val_split=None)


@pytest.fixture(scope="module")
def test_images(rooftop) -> list[np.ndarray]:
    return [load_rgb(f.image_path) for f in open_dataset(rooftop, "test").frames[::7]]


def copy_of(model: Path, folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    return Path(shutil.copy(model, folder / "model.pt"))


def assert_same_poses(a, b) -> None:
    for p, q in zip(a, b, strict=True):
        assert position_error(p.pose, q.pose) < 1e-4
        assert rotation_error_deg(p.pose, q.pose) < 0.01
        np.testing.assert_allclose(p.feature, q.feature, atol=1e-4)


@pytest.mark.parametrize("variant", ["anchor_model", "affine_model"])
def test_onnxruntime_gives_torchs_poses_on_rooftop_frames(variant, test_images, tmp_path, request):
    path = copy_of(request.getfixturevalue(variant), tmp_path)
    ckpt = load_checkpoint(path)
    eager = Predictor.from_checkpoint(ckpt, backend="torch")
    onnx = Predictor.from_checkpoint(ckpt, backend="onnxruntime", path=path, threads=1)
    assert onnx.backend_name == "onnxruntime" and path.with_suffix(".onnx").is_file()
    assert_same_poses(eager.predict_center(test_images), onnx.predict_center(test_images))
    # dense crops: one batch of ~128 through the dynamic batch dimension
    assert_same_poses([eager.predict_dense(test_images[0])], [onnx.predict_dense(test_images[0])])
    centre = onnx.predict_center(test_images[:1])[0]
    assert set(centre.timings) == {"preprocess", "model"}
    assert (centre.confidence is not None) == (variant == "anchor_model")


def test_graph_names_its_outputs_and_carries_the_checkpoints_metadata(anchor_model, tmp_path):
    path = copy_of(anchor_model, tmp_path)
    assert export_cli.main([str(path), "--out", str(tmp_path / "exported.onnx")]) == 0
    meta = export.read_metadata(tmp_path / "exported.onnx")
    assert meta["format"] == export.FORMAT and meta["checkpoint_sha256"] == file_sha256(path)
    assert '"crop_size": 56' in meta["preprocess"]
    backend = OnnxRuntimeBackend(tmp_path / "exported.onnx")
    assert backend.output_names == ["position", "quaternion", "feature", "anchor_logits"]


def test_same_padding_is_exported_inside_the_convolutions(anchor_model, tmp_path):
    """No Pad nodes and no padding computed from shapes: ONNX Runtime fuses neither (1.8x slower model)."""
    import onnx

    graph = onnx.load(str(export.export_checkpoint(copy_of(anchor_model, tmp_path), tmp_path / "m.onnx")))
    ops = {node.op_type for node in graph.graph.node}
    assert "Conv" in ops and not ops & {"Pad", "ConstantOfShape"}
    asymmetric = [node for node in graph.graph.node if node.op_type == "Conv" and any(
        a.name == "pads" and list(a.ints[:2]) != list(a.ints[2:]) for a in node.attribute)]
    assert asymmetric  # stride 2 on an even size (56: the stem and three of the depthwise convolutions)


def test_a_stale_or_foreign_graph_is_rebuilt(anchor_model, affine_model, tmp_path):
    path = copy_of(anchor_model, tmp_path / "a")
    graph = export.cached_onnx(path)
    built = graph.stat().st_mtime_ns
    assert export.cached_onnx(path).stat().st_mtime_ns == built  # up to date: reused

    ckpt = load_checkpoint(path)
    ckpt.meta["note"] = "retrained"  # the checkpoint changes: its graph is stale
    save_checkpoint(ckpt, path)
    assert not export.onnx_matches(graph, file_sha256(path))
    export.cached_onnx(path)
    assert export.onnx_matches(graph, file_sha256(path))

    shutil.copy(export.cached_onnx(copy_of(affine_model, tmp_path / "b")), graph)  # another model's
    assert not export.onnx_matches(graph, file_sha256(path))
    predictor = Predictor.from_checkpoint(ckpt, backend="onnxruntime", path=path)
    assert "anchor_logits" in predictor.infer(torch.zeros(1, 3, 56, 56))

    import onnx

    old = onnx.load(str(graph))  # the same checkpoint's graph from an older exporter: rebuilt
    for prop in old.metadata_props:
        if prop.key == "graph_version":
            prop.value = "1"
    onnx.save(old, str(graph))
    assert not export.onnx_matches(graph, file_sha256(path))
    assert export.onnx_matches(export.cached_onnx(path), file_sha256(path))

    graph.write_bytes(b"not onnx")  # truncated or foreign file
    assert export.onnx_matches(export.cached_onnx(path), file_sha256(path))


def test_googlenet_exports_with_torchs_outputs(tmp_path):
    model = PoseNet(ModelConfig("googlenet", "affine"), pretrained=False).eval()
    graph = export.export_model(model, 224, tmp_path / "g.onnx", {})
    x = torch.randn(2, 3, 224, 224)
    eager, onnx = TorchBackend(model)(x), OnnxRuntimeBackend(graph)(x)
    assert set(onnx) == {"position", "quaternion", "feature"}
    for key in onnx:
        np.testing.assert_allclose(onnx[key], eager[key], atol=1e-5)


def test_a_model_without_the_named_outputs_is_refused_clearly(tmp_path):
    class NotPoseNet(torch.nn.Module):
        def forward(self, x):
            return {"position": x.mean((1, 2, 3))}

    with pytest.raises(export.ExportError, match="quaternion, feature"):
        export.export_model(NotPoseNet(), 56, tmp_path / "x.onnx", {})
    assert not (tmp_path / "x.onnx").exists()


def test_onnxruntime_needs_the_checkpoint_file(anchor_model):
    with pytest.raises(ValueError, match="checkpoint's file"):
        Predictor.from_checkpoint(load_checkpoint(anchor_model), backend="onnxruntime")


@pytest.mark.parametrize("failure", [PermissionError("read-only folder"),
                                     output_error("m.onnx", OSError(28, "read-only folder"))])
def test_auto_falls_back_to_torch_when_no_graph_can_be_written(failure, anchor_model, monkeypatch, capsys):
    def unwritable(*args, **kwargs):
        raise failure

    monkeypatch.setattr(export, "cached_onnx", unwritable)
    ckpt = load_checkpoint(anchor_model)
    assert Predictor.from_checkpoint(ckpt, backend="auto", path=anchor_model).backend_name == "torch"
    assert "read-only folder" in capsys.readouterr().err
    with pytest.raises(type(failure)):
        Predictor.from_checkpoint(ckpt, backend="onnxruntime", path=anchor_model)


def test_run_streams_the_same_poses_with_either_backend(rooftop, anchor_model, tmp_path):
    path = copy_of(anchor_model, tmp_path)
    for backend in ("torch", "onnxruntime"):
        assert run.main([f"{rooftop}:test", "--model", str(path), "--backend", backend, "--filter", "none",
                         "--max-frames", "8", "--no-recording", "--trajectory", str(tmp_path / f"{backend}.txt"),
                         "--quiet"]) == 0
    _, eager = read_tum(tmp_path / "torch.txt")
    _, onnx = read_tum(tmp_path / "onnxruntime.txt")
    assert len(eager) == len(onnx) == 8
    for a, b in zip(eager, onnx):
        assert position_error(a, b) < 1e-4 and rotation_error_deg(a, b) < 0.01
