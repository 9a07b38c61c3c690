"""The bad-input corpus (issue 16): hostile files and options against every CLI.

Each case asserts the exit code, exactly one ``error:`` line (or the documented warned skip), no traceback,
and that no partial output is left. CLIs run in-process through ``reloc.cli.run_main`` (what their
``__main__`` calls); only the Ctrl-C-at-start-up cases need a subprocess.
"""

from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from reloc import cli, evaluate, run, train
from reloc.label import __main__ as label
from reloc.label import pipeline
from reloc.robust import __main__ as robust
from reloc.stream import recording
from reloc.stream.tum import read_tum
from tests import bad_inputs as bad
from tests.inputs import grey_frames
from tests.recordings import read_back, verify

ROOT = Path(__file__).resolve().parents[1]
TINY_TRAIN = ["--epochs", "1", "--max-steps", "1", "--batch-size", "2", "--short-side", "64",
              "--crop-size", "56", "--freeze", "12"]


def call(module, args, capsys) -> tuple[int, str, str]:
    code = cli.run_main(module.main, [str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_error(code: int, err: str, expected_code: int = 2, mentions: str = "") -> str:
    lines = [line for line in err.splitlines() if "error:" in line]
    assert code == expected_code, err
    assert "Traceback" not in err, err
    assert len(lines) == 1, err
    assert mentions in lines[0], lines[0]
    return lines[0]


def files_in(folder: Path) -> set[Path]:
    return set(folder.rglob("*"))


def assert_nothing_left(folder: Path, before: set[Path]) -> None:
    left = files_in(folder) - before
    assert not left, sorted(left)


# ----------------------------------------------------------------------------- malformed datasets x every CLI
DATASETS = {  # case: (writer of the dataset, what its one error line must name)
    **{f"nerfstudio {k}": (partial(bad.nerfstudio, break_it=v), "transforms.json")
       for k, v in bad.NERFSTUDIO_DAMAGE.items()},
    "nerfstudio invalid JSON": (bad.nerfstudio_invalid_json, "invalid JSON"),
    **{f"7-scenes {k}": (partial(bad.sevenscenes, pose_text=v), "seq-02/frame-000000.pose.txt")
       for k, v in bad.SEVENSCENES_DAMAGE.items()},
    **{f"cambridge {k}": (partial(bad.cambridge, test_line=v), "dataset_test.txt:4")
       for k, v in bad.CAMBRIDGE_DAMAGE.items()},
    "colmap principal point outside": (partial(bad.colmap, principal_point_x=90.0), "outside"),
    "colmap unknown split name": (partial(bad.colmap, test_names="nope.png"), "nope.png"),
}


def dataset_commands(ds: Path, model: Path, out: Path) -> dict[str, tuple]:
    return {
        "run": (run, [f"{ds}:test", "--model", model, "--out", out / "r.rrd", "--quiet"]),
        "train": (train, [ds, "--out", out / "train", *TINY_TRAIN]),
        "evaluate": (evaluate, [model, ds, "--split", "test", "--json", out / "e.json"]),
        "robust make": (robust, ["make", f"{ds}:test", "--out", out / "clips", "--corruptions", "jpeg",
                                 "--levels", "1", "--quiet"]),
    }


@pytest.mark.parametrize("command", ["run", "train", "evaluate", "robust make"])
@pytest.mark.parametrize("case", list(DATASETS))
def test_malformed_dataset_is_one_error_naming_the_file(case, command, tiny_model, tmp_path, capsys):
    make, mentions = DATASETS[case]
    ds = make(tmp_path / "ds")
    out = tmp_path / "out"
    module, args = dataset_commands(ds, tiny_model, out)[command]
    assert_one_error(*call(module, args, capsys)[::2], mentions=mentions)
    assert not out.exists()


@pytest.mark.parametrize("case", ["NaN in a pose", "all-zero pose", "not a rotation", "a reflection"])
def test_bad_pose_error_names_the_frame(case, tmp_path):
    from reloc.datasets import DatasetError, open_dataset

    ds = bad.nerfstudio(tmp_path, bad.NERFSTUDIO_DAMAGE[case])
    with pytest.raises(DatasetError, match=r"transforms.json: frames\[0\] \(images/frame_000.png\): "):
        open_dataset(ds, "train")


# ----------------------------------------------------------------------------- videos and images
@pytest.mark.parametrize("kind", ["empty", "truncated", "corrupted"])
def test_bad_video_is_one_error(kind, tiny_model, tmp_path, capsys):
    video = bad.bad_video(tmp_path / "v.mp4", kind)
    before = files_in(tmp_path)
    code, _, err = call(run, [video, "--model", tiny_model, "--out", tmp_path / "r.rrd", "--quiet"], capsys)
    assert_one_error(code, err)
    code, _, err = call(label, [video, "--out", tmp_path / "ds", "--quiet"], capsys)
    assert_one_error(code, err)
    assert_nothing_left(tmp_path, before)


def test_corrupt_image_among_good_ones_is_a_warned_skip(tiny_model, tmp_path, capsys):
    folder = bad.folder_with_a_corrupt_image(tmp_path / "frames")
    rrd = tmp_path / "r.rrd"
    code, out, err = call(run, [folder, "--model", tiny_model, "--out", rrd, "--quiet"], capsys)
    assert code == 0 and "Traceback" not in err
    assert "skipped frame 2" in out + err and "frame_002.png" in out + err
    assert rrd.exists()


def test_corrupt_image_in_a_dataset_is_one_error(tiny_model, tmp_path, capsys):
    ds = bad.nerfstudio(tmp_path / "ds")
    (ds / bad.NAMES[0]).write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    before = files_in(tmp_path)
    code, _, err = call(train, [ds, "--out", tmp_path / "out", *TINY_TRAIN], capsys)
    assert_one_error(code, err, mentions="frame_000.png")
    assert_nothing_left(tmp_path, before)


@pytest.mark.parametrize("kind", ["grey", "16-bit", "rgba", "extreme aspect ratio"])
def test_unusual_images_are_relocalised(kind, tiny_model, tmp_path, capsys):
    image = bad.unusual_image(tmp_path / "in" / "img.png", kind)
    summary = tmp_path / "s.json"
    args = [image, "--model", tiny_model, "--no-recording", "--summary", summary, "--quiet"]
    code, _, err = call(run, args, capsys)
    assert code == 0 and "Traceback" not in err, err
    assert '"frames": 1' in summary.read_text()


# ----------------------------------------------------------------------------- checkpoints
def checkpoint_commands(ckpt: Path, scene: Path, out: Path) -> dict[str, tuple]:
    return {
        "run": (run, [scene / "test.mp4", "--model", ckpt, "--out", out / "r.rrd", "--quiet"]),
        "evaluate": (evaluate, [ckpt, scene, "--json", out / "e.json"]),
        "robust eval": (robust, ["eval", ckpt, f"{scene}:test", "--peer", "none", "--out", out / "robust",
                                 "--corruptions", "none", "--quiet"]),
    }


@pytest.mark.parametrize("command", ["run", "evaluate", "robust eval"])
@pytest.mark.parametrize("kind", ["corrupt", "foreign", "malicious"])
def test_bad_checkpoint_is_refused_without_running_it(kind, command, tiny_model, tiny_scene, tmp_path,
                                                     capsys):
    marker = tmp_path / "payload_ran"
    ckpt = bad.bad_checkpoint(tmp_path / "in" / "model.pt", kind, good=tiny_model, marker=marker)
    out = tmp_path / "out"
    module, args = checkpoint_commands(ckpt, tiny_scene, out)[command]
    assert_one_error(*call(module, args, capsys)[::2], mentions="model.pt")
    assert not marker.exists(), "the malicious checkpoint ran its payload"
    assert not out.exists()


def test_malicious_checkpoint_in_resume_is_refused(tiny_scene, tmp_path, capsys):
    marker = tmp_path / "payload_ran"
    out = tmp_path / "run"
    bad.bad_checkpoint(out / "model.pt", "malicious", marker=marker)
    code, _, err = call(train, [tiny_scene, "--out", out, "--resume", *TINY_TRAIN], capsys)
    assert_one_error(code, err, mentions="model.pt")
    assert not marker.exists()
    assert sorted(p.name for p in out.iterdir()) == ["model.pt"]


# ----------------------------------------------------------------------------- bad numeric options
OPTIONS = {
    "run --fps 0": (run, ["SRC", "--model", "M", "--fps", "0"]),
    "run --fps -5": (run, ["SRC", "--model", "M", "--fps", "-5"]),
    "run --fps nan": (run, ["SRC", "--model", "M", "--fps", "nan"]),
    "run --every 0": (run, ["SRC", "--model", "M", "--every", "0"]),
    "run --max-frames -1": (run, ["SRC", "--model", "M", "--max-frames", "-1"]),
    "run --jpeg-quality 101": (run, ["SRC", "--model", "M", "--jpeg-quality", "101"]),
    "run --position-noise 0": (run, ["SRC", "--model", "M", "--position-noise", "0"]),
    "train --epochs 0": (train, ["DS", "--out", "O", "--epochs", "0"]),
    "train --batch-size x": (train, ["DS", "--out", "O", "--batch-size", "x"]),
    "train --lr -1": (train, ["DS", "--out", "O", "--lr", "-1"]),
    "train --dropout 2": (train, ["DS", "--out", "O", "--dropout", "2"]),
    "evaluate --n-crops 0": (evaluate, ["M", "DS", "--n-crops", "0"]),
    "label --fps 0": (label, ["SRC", "--out", "O", "--fps", "0"]),
    "label --min-registered 1.5": (label, ["SRC", "--out", "O", "--min-registered", "1.5"]),
    "label --max-size 0": (label, ["SRC", "--out", "O", "--max-size", "0"]),
    "robust make --fps 0": (robust, ["make", "DS", "--out", "O", "--fps", "0"]),
    "robust eval --peer-every 0": (robust, ["eval", "M", "DS", "--peer-every", "0"]),
}


@pytest.mark.parametrize("case", list(OPTIONS))
def test_bad_numeric_option_is_one_error_before_any_work(case, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    module, args = OPTIONS[case]
    option = case.split()[-2]
    assert_one_error(*call(module, args, capsys)[::2], mentions=f"argument {option}: ")
    assert list(tmp_path.iterdir()) == []


def test_fps_zero_is_rejected_by_the_source_too(tiny_scene):
    from reloc.stream.sources import SourceError, open_source

    with pytest.raises(SourceError, match="--fps must be > 0"):
        open_source(str(tiny_scene / "images"), fps=0)


# ----------------------------------------------------------------------------- outputs that cannot be written
def test_outputs_below_a_file_are_one_error(tiny_model, tiny_scene, tmp_path, capsys, make_video):
    out = bad.unwritable_folder(tmp_path)
    video = make_video(tmp_path / "in" / "v.mp4", grey_frames(12, bad.SIZE), codec="mpeg4")
    before = files_in(tmp_path)
    cases = {
        "run": (run, [video, "--model", tiny_model, "--out", out / "r.rrd", "--quiet"], 2),
        "train": (train, [tiny_scene, "--out", out / "run", *TINY_TRAIN], 2),
        "evaluate": (evaluate, [tiny_model, tiny_scene, "--json", out / "e.json"], 2),
        "label": (label, [video, "--out", out / "ds", "--quiet"], 2),
        "robust make": (robust, ["make", f"{tiny_scene}:test", "--out", out / "clips", "--corruptions",
                                 "jpeg", "--levels", "1", "--quiet", "--no-video"], 2),
    }
    for module, args, expected in cases.values():
        code, _, err = call(module, args, capsys)
        assert_one_error(code, err, expected, mentions="a_file")
    assert_nothing_left(tmp_path, before)


@pytest.mark.parametrize("failure", [errno.EACCES, errno.ENOSPC])
def test_label_into_an_unwritable_or_full_folder_is_one_error(failure, tmp_path, capsys, monkeypatch,
                                                               make_video):
    """As root every folder is writable, so the temporary folder's failure is simulated."""
    def refuse(*args, dir=None, **kwargs):
        raise OSError(failure, os.strerror(failure), str(dir))

    monkeypatch.setattr(tempfile, "mkdtemp", refuse)
    video = make_video(tmp_path / "v.mp4", grey_frames(12, bad.SIZE), codec="mpeg4")
    code, _, err = call(label, [video, "--out", tmp_path / "ds", "--quiet"], capsys)
    line = assert_one_error(code, err)
    assert os.strerror(failure) in line and str(tmp_path) in line
    assert not (tmp_path / "ds").exists()


# ----------------------------------------------------------------------------- unexpected failures
def test_unexpected_exception_is_one_line_and_a_log_beside_the_output(tiny_model, tiny_scene, tmp_path,
                                                                       capsys, monkeypatch):
    def bug(*args, **kwargs):
        raise ZeroDivisionError("simulated bug")

    monkeypatch.setattr(evaluate, "evaluate", bug)
    out = tmp_path / "out"
    out.mkdir()
    code, _, err = call(evaluate, [tiny_model, tiny_scene, "--json", out / "e.json"], capsys)
    line = assert_one_error(code, err, 1, mentions="simulated bug")
    log = out / cli.ERROR_LOG
    assert str(log) in line and "Traceback" in log.read_text() and "ZeroDivisionError" in log.read_text()


def test_unexpected_exception_without_an_output_logs_to_a_temporary_file(capsys):
    def main(argv):
        raise KeyError("simulated")

    code = cli.run_main(main, [])
    err = capsys.readouterr().err
    line = assert_one_error(code, err, 1, mentions="KeyError")
    log = Path(line.rsplit("full traceback in ", 1)[1].rstrip(")"))
    assert log.parent == Path(tempfile.gettempdir()) and "Traceback" in log.read_text()
    log.unlink()


# ----------------------------------------------------------------------------- interrupts
CLI_MODULES = ["reloc.run", "reloc.train", "reloc.evaluate", "reloc.label", "reloc.robust"]


@pytest.mark.parametrize("module", CLI_MODULES)
def test_ctrl_c_during_start_up_is_quiet(module, tmp_path):
    """0.3 s after start the interpreter is inside ``import torch``: no traceback, exit 130."""
    args = ["make"] * (module == "reloc.robust") + ["SRC", "--out", str(tmp_path / "o")]
    proc = subprocess.Popen([sys.executable, "-m", module, *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    if module == "reloc.robust" and proc.returncode == 2:  # it imports little: it may already have failed
        assert_one_error(2, err)
        return
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err
    assert list(tmp_path.iterdir()) == []


WORKER_IGNORING_CTRL_C = """
import multiprocessing, signal, sys, time
from reloc import cli

def stubborn():  # as a worker inside a long COLMAP call: Ctrl-C does not reach its Python
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    time.sleep(120)

if __name__ == "__main__":
    cli.end_on_sigterm()
    worker = multiprocessing.get_context("spawn").Process(target=stubborn)
    worker.start()
    print(worker.pid, flush=True)
    try:
        worker.join()
    except KeyboardInterrupt:
        print("interrupted", flush=True)
        sys.exit(130)
"""


def test_sigterm_ends_the_workers_of_a_command_even_one_that_ignores_ctrl_c(tmp_path):
    script = tmp_path / "command.py"
    script.write_text(WORKER_IGNORING_CTRL_C)
    proc = subprocess.Popen([sys.executable, str(script)], cwd=ROOT, stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    worker = int(proc.stdout.readline())
    time.sleep(0.5)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in out
    assert time.monotonic() - t0 < cli.WORKERS_GRACE_S + 5  # killed after the grace, not after 120 s
    deadline = time.monotonic() + 10  # orphaned, it is reaped by init
    while Path(f"/proc/{worker}").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not Path(f"/proc/{worker}").exists()


def test_ctrl_c_mid_stream_closes_the_recording(tiny_model, tiny_scene, tmp_path, capsys, monkeypatch):
    from reloc.posenet.predict import Predictor

    calls = {"n": 0}
    original = Predictor.infer

    def interrupted(self, batch):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return original(self, batch)

    monkeypatch.setattr(Predictor, "infer", interrupted)
    rrd, summary = tmp_path / "r.rrd", tmp_path / "s.json"
    code, _, err = call(run, [f"{tiny_scene}:test", "--model", tiny_model, "--out", rrd, "--summary", summary,
                              "--quiet"], capsys)
    assert code == 130 and "Traceback" not in err
    assert rrd.exists() and not rrd.with_name(rrd.name + ".partial").exists()
    assert '"interrupted": true' in summary.read_text()


def test_sigterm_mid_training_keeps_the_last_finished_epoch(tiny_scene, tmp_path):
    """A cluster's preemption or `kill` ends training as Ctrl-C does: the epoch under way is dropped, the
    checkpoint of the last finished one stays loadable."""
    from reloc.posenet.checkpoint import load_checkpoint

    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "reloc.train", str(tiny_scene), "--out", str(out),
                             "--epochs", "1000", "--batch-size", "4", "--short-side", "64", "--crop-size", "56",
                             "--freeze", "12", "--no-map", "--quiet"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 180
    while not (out / "model.pt").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    assert proc.poll() is None and (out / "model.pt").exists(), proc.communicate()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "the last finished epoch is saved" in err, err
    assert "Traceback" not in err
    load_checkpoint(out / "model.pt")


def test_ctrl_c_mid_label_leaves_nothing(tmp_path, capsys, monkeypatch, make_video):
    def interrupted(source, tmp, *args, **kwargs):
        (tmp / "half_written.txt").write_text("x")
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "build_in_a_new_process", interrupted)
    video = make_video(tmp_path / "v.mp4", grey_frames(12, bad.SIZE), codec="mpeg4")
    code, _, err = call(label, [video, "--out", tmp_path / "ds", "--quiet"], capsys)
    assert_one_error(code, err, 130, mentions="interrupted")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.mp4"]


def test_real_data_still_loads_within_the_rotation_tolerance(rooftop, sevenscenes):
    from reloc.datasets import open_dataset

    assert len(open_dataset(rooftop, "all")) == 302
    frames = open_dataset(sevenscenes, "all").frames
    assert len(frames) == 12 and all(np.isfinite(f.pose.position).all() for f in frames)


def test_a_full_disk_stops_the_stream_and_keeps_what_was_recorded(tmp_path, capsys, monkeypatch, tiny_scene,
                                                                   tiny_model):
    """The disk of the recording fills after a few frames: one error line naming the file and the cause,
    the frames before it in a complete recording under the final name, their poses in the trajectory."""
    real_free_bytes, checks = recording.free_bytes, []

    def filling_up(path):
        checks.append(path)
        return real_free_bytes(path) if len(checks) <= 4 else 0

    monkeypatch.setattr(recording, "free_bytes", filling_up)
    rrd, trajectory = tmp_path / "r.rrd", tmp_path / "t.txt"
    code, _, err = call(run, [f"{tiny_scene}:test", "--model", tiny_model, "--out", rrd, "--trajectory",
                              trajectory, "--quiet"], capsys)
    line = assert_one_error(code, err, 2, mentions=f"cannot write {rrd}: no space left")
    assert str(trajectory) in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.rrd", "t.txt"]  # no .partial left
    verify(rrd)
    assert len(read_back(rrd)["/world/camera/image"]) == 4
    assert len(read_tum(trajectory)[0]) == 4


def test_a_recording_folder_removed_mid_stream_is_named(tmp_path, capsys, monkeypatch, tiny_scene, tiny_model):
    out = tmp_path / "recordings"
    original, logged = recording.Recorder.log_frame, []

    def removing_after_two(self, *args, **kwargs):
        logged.append(1)
        if len(logged) == 3:
            shutil.rmtree(out)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(recording.Recorder, "log_frame", removing_after_two)
    code, _, err = call(run, [f"{tiny_scene}:test", "--model", tiny_model, "--out", out / "r.rrd", "--quiet"],
                        capsys)
    assert_one_error(code, err, 2, mentions="was removed while recording")


def test_a_checkpoint_that_fills_the_disk_is_one_error_naming_it(tmp_path, monkeypatch, tiny_model):
    """torch.save reports a full disk as a RuntimeError without the cause: the error names the file and
    the disk's state, and no temporary file is left beside it."""
    import torch

    from reloc.errors import OutputError
    from reloc.posenet.checkpoint import load_checkpoint, save_checkpoint

    ckpt = load_checkpoint(tiny_model)

    def disk_full(*args, **kwargs):
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 291392 vs 291288")

    monkeypatch.setattr(torch, "save", disk_full)
    monkeypatch.setattr(shutil, "disk_usage", lambda path: shutil._ntuple_diskusage(10**9, 10**9, 0))
    with pytest.raises(OutputError, match=r"cannot write .*model\.pt: no space left on device"):
        save_checkpoint(ckpt, tmp_path / "model.pt")
    assert list(tmp_path.iterdir()) == []
