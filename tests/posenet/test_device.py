"""--device and --precision: what a CPU-only machine resolves them to and refuses; on a CUDA machine a
few training steps in mixed precision and a checkpoint that loads and predicts on the CPU (skipped here
with the reason when torch sees no GPU)."""

import numpy as np
import pytest
import torch

from reloc import evaluate as evaluate_cli
from reloc import train as train_cli
from reloc.cli import run_main
from reloc.errors import ConfigError
from reloc.posenet.checkpoint import load_checkpoint
from reloc.posenet.device import native_bf16, resolve_device, resolve_precision
from reloc.posenet.predict import Predictor

CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="torch sees no CUDA GPU on this machine")
no_cuda = pytest.mark.skipif(CUDA, reason="this machine has a CUDA GPU")
TINY = ["--short-side", "64", "--crop-size", "48", "--batch-size", "8", "--val-split", "", "--val-every", "0",
        "--no-map", "--quiet"]


def test_cpu_precision_follows_what_the_cpu_computes_natively():
    cpu = torch.device("cpu")
    assert resolve_precision("auto", cpu) == ("bf16" if native_bf16() else "fp32")
    assert resolve_precision("fp32", cpu) == "fp32" and resolve_precision("bf16", cpu) == "bf16"
    with pytest.raises(ConfigError, match="fp16 is for GPUs"):
        resolve_precision("fp16", cpu)


@no_cuda
def test_without_a_gpu_auto_is_the_cpu_and_cuda_is_refused_naming_why():
    assert resolve_device("auto") == resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ConfigError, match="torch sees no CUDA GPU here"):
        resolve_device("cuda:1")


@no_cuda
@pytest.mark.parametrize("command", ["train", "evaluate"])
def test_device_cuda_without_a_gpu_is_one_error_line(command, tiny_model, tiny_scene, tmp_path, capsys):
    main, args = {"train": (train_cli.main, [tiny_scene, "--out", tmp_path / "out", *TINY]),
                  "evaluate": (evaluate_cli.main, [tiny_model, tiny_scene])}[command]
    assert run_main(main, [*map(str, args), "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --device cuda: torch sees no CUDA GPU here"), err
    assert not (tmp_path / "out" / "model.pt").exists()


def test_a_device_name_that_is_none_is_refused_by_the_parser(capsys):
    with pytest.raises(SystemExit) as exit_:
        train_cli.main(["DS", "--out", "O", "--device", "gpu"])
    assert exit_.value.code == 2 and "'gpu': expected auto, cpu, cuda or cuda:N" in capsys.readouterr().err


@needs_cuda
@pytest.mark.parametrize("precision", ["auto", "fp16", "fp32"])
def test_training_on_the_gpu_in_each_precision_gives_a_checkpoint_the_cpu_runs(precision, tiny_scene, tmp_path):
    out = tmp_path / precision
    assert run_main(train_cli.main, [str(tiny_scene), "--out", str(out), *TINY, "--epochs", "2",
                                     "--device", "cuda", "--precision", precision]) == 0
    ckpt = load_checkpoint(out / "model.pt")  # loads on the CPU whatever device trained it
    assert ckpt.meta["device"].startswith("cuda") and ckpt.meta["precision"] != "auto"
    assert np.isfinite([r["loss"] for r in ckpt.meta["history"]]).all()
    image = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    on_cpu = Predictor.from_checkpoint(ckpt, backend="torch").predict_center([image])[0]
    on_gpu = Predictor.from_checkpoint(load_checkpoint(out / "model.pt"), backend="torch",
                                       device="cuda").predict_center([image])[0]
    assert np.allclose(on_cpu.pose.position, on_gpu.pose.position, atol=1e-3)
    assert np.allclose(on_cpu.feature, on_gpu.feature, atol=1e-2)
