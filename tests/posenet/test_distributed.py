"""Training under torchrun (DDP over gloo on the CPU): two processes take the steps one process with the
same global batch takes, rank 0 alone writes, and --resume continues a distributed run."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from reloc.posenet.checkpoint import load_checkpoint, read_payload

# 40 frames of the tiny synthetic scene, 5 global batches of 8 an epoch (4 images a rank), no map
TINY = ["--short-side", "64", "--crop-size", "48", "--batch-size", "8", "--val-split", "", "--val-every", "0",
        "--no-map", "--dropout", "0", "--optimizer", "sgd", "--lr", "0.01", "--quiet"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}  # what torchrun gives each process; the same for one


def command(argv: list, timeout_s: float = 300) -> subprocess.CompletedProcess:
    """Run ``argv`` in a process group of its own; a hang kills the whole group (torchrun's ranks too)."""
    with subprocess.Popen(list(map(str, argv)), env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True, start_new_session=True) as p:
        try:
            out, err = p.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            raise
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


def one_process(module: list[str], args: list) -> subprocess.CompletedProcess:
    return command([sys.executable, *module, *args, "--threads", "1"])


def torchrun(module: list[str], args: list, n: int = 2) -> subprocess.CompletedProcess:
    """``torchrun --standalone --nproc-per-node n`` (standalone: a free port, so runs can overlap)."""
    return command([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", n,
                    *module, *args])


def losses(out: Path) -> list[float]:
    return [r["loss"] for r in json.loads((out / "history.json").read_text())]


def ok(result: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert result.returncode == 0, result.stderr[-3000:]
    return result


def test_two_processes_take_the_steps_of_one_with_the_same_global_batch(tiny_scene, tmp_path):
    """With BatchNorm normalising by its running statistics (the part that differs by design), two gloo
    processes learning from 4 images each of every batch of 8 give one process's loss trajectory (10 SGD
    steps, SGD being sensitive to any scaling of the averaged gradient) and its weights to float precision."""
    script = [str(Path(__file__).with_name("frozen_batchnorm_train.py"))]
    args = [tiny_scene, *TINY, "--epochs", "2"]
    ok(one_process(script, [*args, "--out", tmp_path / "one"]))
    ok(torchrun(script, [*args, "--out", tmp_path / "two"]))
    assert losses(tmp_path / "two") == pytest.approx(losses(tmp_path / "one"), rel=1e-4)
    one, two = (read_payload(tmp_path / name / "model.pt")["state_dict"] for name in ("one", "two"))
    moved = [k for k in one if one[k].is_floating_point() and k.startswith("head.")]
    assert moved and all(torch.allclose(one[k], two[k], rtol=1e-4, atol=1e-6) for k in one if one[k].is_floating_point())


def test_torchrun_trains_writes_one_checkpoint_and_resumes(tiny_scene, tmp_path):
    """The real command: the loss trajectory stays within 10 % of one process's (each rank's BatchNorm
    normalises over its 4 images), rank 0 alone writes (one checkpoint, one 'saved' line), and --resume
    continues the distributed run from its last epoch."""
    args = [tiny_scene, *TINY, "--out", tmp_path / "two"]
    ok(one_process(["-m", "reloc.train"], [tiny_scene, *TINY, "--epochs", "3", "--out", tmp_path / "one"]))
    first = ok(torchrun(["-m", "reloc.train"], [*args, "--epochs", "2"]))
    assert first.stdout.count("saved ") == 1, first.stdout
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == ["history.json", "model.pt", "train_state.pt"]
    ok(torchrun(["-m", "reloc.train"], [*args, "--epochs", "3", "--resume"]))
    ckpt = load_checkpoint(tmp_path / "two" / "model.pt")
    assert (ckpt.meta["epoch"], ckpt.meta["processes"], ckpt.meta["device"]) == (3, 2, "cpu")
    assert [r["epoch"] for r in json.loads((tmp_path / "two" / "history.json").read_text())] == [1, 2, 3]
    assert losses(tmp_path / "two") == pytest.approx(losses(tmp_path / "one"), rel=0.10)
    assert ckpt.train_features.shape == (40, 2048)  # complete: written after the last epoch, by rank 0


def test_a_global_batch_that_does_not_divide_among_the_processes_is_refused(tiny_scene, tmp_path):
    result = torchrun(["-m", "reloc.train"], [tiny_scene, *TINY, "--batch-size", "7", "--epochs", "1",
                                              "--out", tmp_path / "out"])
    assert result.returncode != 0
    assert "error: --batch-size 7 is the global batch: it must divide among the 2 processes" in result.stderr
    assert not (tmp_path / "out" / "model.pt").exists()
