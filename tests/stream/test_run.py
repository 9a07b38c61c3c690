import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from reloc import demo, run
from reloc.cli import run_main
from reloc.datasets import open_dataset
from reloc.posenet.checkpoint import load_checkpoint
from reloc.posenet.evaluate import predict_dataset
from reloc.posenet.predict import Predictor
from reloc.posenet.trainer import train
from reloc.stream.summary import SUMMARY_KEYS
from reloc.stream.tum import read_tum
from reloc.synthetic import scene as synth
from tests.inputs import TINY_TRAIN, grey_frames
from tests.recordings import RERUN, read_back, verify

ROOT = Path(__file__).resolve().parents[2]

@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """A small synthetic dataset (40 train, 30 test views of 64x48) with its test video and ground truth."""
    return synth.write_demo_dataset(tmp_path_factory.mktemp("synth"), step=8, size=(64, 48))


@pytest.fixture(scope="module")
def model(scene, tmp_path_factory) -> Path:
    return train(scene, tmp_path_factory.mktemp("model"), TINY_TRAIN, val_split=None)


def cli(*args: str) -> int:
    return run_main(run.main, [*map(str, args), "--quiet"])


def test_run_poses_are_exactly_evaluates_poses(scene, model, tmp_path):
    """Same frames, same checkpoint: the streaming pipeline and reloc.evaluate predict the same poses,
    i.e. run preprocesses exactly as evaluation does (PoseNet's own poses: no map, no filter)."""
    assert cli(f"{scene}:test", "--model", model, "--filter", "none", "--refine", "none", "--trajectory",
               tmp_path / "t.txt", "--no-recording") == 0
    _, streamed = read_tum(tmp_path / "t.txt")
    ckpt = load_checkpoint(model)
    preds, _ = predict_dataset(Predictor.from_checkpoint(ckpt), open_dataset(scene, "test"),
                               "center", 1)
    assert len(streamed) == len(preds) == 30
    for s, p in zip(streamed, preds):
        assert np.allclose(s.position, p.pose.position, atol=1e-5)
        assert abs(abs(float(s.quaternion @ p.pose.quaternion)) - 1) < 1e-6


def test_live_stream_takes_frames_at_their_times_and_counts_the_late_ones(scene, model, tmp_path, capsys):
    """--live: the 30 test views play at 30 fps; every frame is either streamed or dropped and counted, and
    the latency is measured from each frame's arrival."""
    summary, trajectory = tmp_path / "s.json", tmp_path / "t.txt"
    assert cli(f"{scene}:test", "--model", model, "--live", "--no-recording", "--summary", summary,
               "--trajectory", trajectory) == 0
    s = json.loads(summary.read_text())
    assert s["live"] is True and s["dropped"] == 0
    assert s["frames"] + s["frames_late_dropped"] == 30 and s["frames"] >= 1
    assert len(read_tum(trajectory)[0]) == s["frames"]
    assert set(s["latency_ms"]["total"]) == {"p50", "p95", "p99", "max"}
    assert s["latency_ms"]["total"]["p50"] >= s["latency_ms"]["model"]["p50"]  # arrival -> pose includes it
    assert "dropped for arriving late (live)" in capsys.readouterr().out


def test_deterministic_latency_gives_the_same_poses_every_run(scene, model, tmp_path):
    """--latency-frames 2: map answers taken up exactly two frames late, whatever the machine's speed."""
    for k in (1, 2):
        assert cli(scene / "test.mp4", "--model", model, "--latency-frames", "2", "--no-recording",
                   "--trajectory", tmp_path / f"t{k}.txt") == 0
    assert (tmp_path / "t1.txt").read_bytes() == (tmp_path / "t2.txt").read_bytes()


def test_live_and_deterministic_latency_together_are_refused(scene, model, capsys):
    assert cli(f"{scene}:test", "--model", model, "--live", "--latency-frames", "2", "--no-recording") == 2
    assert "--latency-frames" in capsys.readouterr().err


def test_video_with_ground_truth_end_to_end(scene, model, tmp_path, capsys):
    rrd, summary = tmp_path / "rec" / "v.rrd", tmp_path / "s.json"
    code = cli(scene / "test.mp4", "--model", model, "--ground-truth", scene / "test_groundtruth.txt",
               "--out", rrd, "--summary", summary, "--trajectory", tmp_path / "t.txt")
    assert code == 0
    out = capsys.readouterr().out
    assert (Path(model).parent / "map" / "map.npz").is_file()  # reloc.train built the map beside the model
    assert "median error fused (output)" in out and f"rerun {rrd}" in out  # ... so the stream is refined
    s = json.loads(summary.read_text())
    assert set(SUMMARY_KEYS) <= set(s)
    assert s["frames"] == 30 and s["dropped"] == 0 and s["fps"] > 0
    assert s["refine"] == "map" and sum(s["source_share"].values()) == pytest.approx(1.0)
    assert s["position_median_posenet_filtered"] is not None and s["position_median_refined"] is not None
    assert set(s["latency_ms"]) == {"decode", "preprocess", "model", "refine", "filter", "record", "total"}
    assert all(set(v) == {"p50", "p95", "p99", "max"} for v in s["latency_ms"].values())
    assert s["live"] is False and s["frames_late_dropped"] == 0
    assert s["map_fix_age_ms"] is None or s["map_fix_age_ms"]["p50"] >= 0
    assert s["position_median_raw"] > 0 and s["rotation_median_filtered"] > 0
    verify(rrd)
    frames = read_back(rrd)
    assert len(frames["/world/camera/image"]) == 30
    assert len([f for f in frames["/errors/position/filtered"] if f >= 0]) == 30
    times, poses = read_tum(tmp_path / "t.txt")
    assert len(poses) == 30 and times[1] == pytest.approx(times[0] + 1 / 3.75, abs=1e-5)  # 30 fps / step 8


def test_refine_none_streams_posenet_alone(scene, model, tmp_path, capsys):
    summary = tmp_path / "s.json"
    assert cli(f"{scene}:test", "--model", model, "--refine", "none", "--summary", summary, "--no-recording") == 0
    s = json.loads(summary.read_text())
    assert s["refine"] == "none" and "refine" not in s["latency_ms"]
    assert s["position_median_refined"] is None and s["position_median_filtered"] is not None
    assert "median error filtered" in capsys.readouterr().out


def test_a_missing_or_corrupt_map_is_one_error_line(scene, model, tmp_path, capsys):
    assert cli(f"{scene}:test", "--model", model, "--map", tmp_path / "nowhere", "--no-recording") == 2
    corrupt = tmp_path / "map"
    shutil.copytree(Path(model).parent / "map", corrupt)
    (corrupt / "map.npz").write_bytes(b"\x00" * 100)
    assert cli(f"{scene}:test", "--model", model, "--map", corrupt, "--no-recording") == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 2 and "no map in" in lines[0] and "cannot be read" in lines[1] and "Traceback" not in err


def test_corrupt_frame_mid_stream_is_skipped_with_a_warning(scene, model, tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, p in enumerate(sorted((scene / "images").glob("test_*.png"))[:6]):
        (folder / f"f_{i:03d}.png").write_bytes(p.read_bytes())
    (folder / "f_003.png").write_bytes(b"\x89PNG truncated")
    rrd, summary = tmp_path / "r.rrd", tmp_path / "s.json"
    assert cli(folder, "--model", model, "--out", rrd, "--summary", summary) == 0
    assert "warning: skipped frame 3" in capsys.readouterr().err
    s = json.loads(summary.read_text())
    assert s["frames"] == 5 and s["dropped"] == 1 and s["position_median_raw"] is None
    verify(rrd)
    frames = read_back(rrd)
    assert sorted(frames["/world/camera/image"]) == [0, 1, 2, 4, 5]
    assert 3 in frames["/log"]  # the warning sits at the skipped frame's time


@pytest.mark.parametrize("case", ["no model file", "not a checkpoint", "empty folder", "no source",
                                  "truncated video", "bad ground truth"])
def test_bad_input_is_one_line_and_leaves_nothing(scene, model, tmp_path, capsys, case):
    (tmp_path / "empty").mkdir()
    (tmp_path / "junk.pt").write_bytes(b"definitely not torch")
    video = (scene / "test.mp4").read_bytes()
    (tmp_path / "cut.mp4").write_bytes(video[: len(video) // 3])
    (tmp_path / "gt.txt").write_text("1 2 3\n")
    args = {
        "no model file": [scene / "test.mp4", "--model", tmp_path / "missing.pt"],
        "not a checkpoint": [scene / "test.mp4", "--model", tmp_path / "junk.pt"],
        "empty folder": [tmp_path / "empty", "--model", model],
        "no source": [tmp_path / "nothing.mp4", "--model", model],
        "truncated video": [tmp_path / "cut.mp4", "--model", model],
        "bad ground truth": [scene / "test.mp4", "--model", model, "--ground-truth", tmp_path / "gt.txt"],
    }[case]
    out = tmp_path / "out"
    code = cli(*args, "--out", out / "r.rrd", "--summary", out / "s.json", "--trajectory", out / "t.txt")
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err
    assert not out.exists()


def test_exception_mid_stream_still_leaves_a_complete_recording(scene, model, tmp_path, capsys, monkeypatch):
    calls = {"n": 0}
    original = Predictor.infer

    def failing(self, batch):
        calls["n"] += 1
        if calls["n"] == 9:  # the warm-up pass, 7 frames, then the failure
            raise RuntimeError("out of memory (simulated)")
        return original(self, batch)

    monkeypatch.setattr(Predictor, "infer", failing)
    rrd = tmp_path / "r.rrd"
    assert cli(f"{scene}:test", "--model", model, "--out", rrd) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "simulated" in err[0] and str(rrd) in err[0]
    verify(rrd)
    assert len(read_back(rrd)["/world/camera/image"]) == 7


@pytest.mark.parametrize("stop", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_or_sigterm_leaves_a_complete_verifiable_recording(model, tmp_path, make_video, stop):
    video = make_video(tmp_path / "long.mp4", grey_frames(3000, (64, 48), step=1), fps=30, codec="mpeg4")
    rrd, summary = tmp_path / "r.rrd", tmp_path / "s.json"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "reloc.run", str(video), "--model", str(model), "--out", str(rrd),
                             "--summary", str(summary), "--quiet"], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    partial = rrd.with_name(rrd.name + ".partial")
    deadline = time.time() + 120
    while not (partial.exists() and partial.stat().st_size > 100_000) and time.time() < deadline:  # ~50 frames
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(stop)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "(interrupted)" in stdout
    verify(rrd)
    s = json.loads(summary.read_text())
    assert s["interrupted"] and 0 < s["frames"] < 3000
    assert len(read_back(rrd)["/world/camera/image"]) == s["frames"]


def test_demo_with_no_arguments_uses_its_cache(tmp_path, monkeypatch, capsys):
    """`python -m reloc.run` alone: renders the scene, trains, streams; here on a tiny scene and model
    prepared in the cache first, as a second run finds them. Stream options (--live, --no-recording,
    --summary) apply to it; a flag that brings inputs of its own (--model) needs a SOURCE."""
    monkeypatch.setenv("RELOC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    scene_dir, model_path = demo.prepare(config=TINY_TRAIN, scene_step=8, scene_size=(64, 48))
    assert model_path.is_file() and scene_dir.is_relative_to(tmp_path / "cache")
    assert run.main([]) == 0
    out = capsys.readouterr().out
    assert "rerun recordings/demo.rrd" in out and "median error fused (output)" in out  # refined: it has a map
    verify(tmp_path / "recordings" / "demo.rrd")
    assert len(read_back(tmp_path / "recordings" / "demo.rrd")["/world/camera/image"]) == 30
    # the stream's options apply to the demo as to any source
    (tmp_path / "recordings" / "demo.rrd").unlink()
    assert run.main(["--live", "--no-recording", "--summary", "s.json"]) == 0
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["live"] and s["frames"] + s["frames_late_dropped"] == 30 and s["recording"] is None
    assert not (tmp_path / "recordings" / "demo.rrd").exists()
    assert run.main(["--model", str(model_path)]) == 2
    assert "--model needs a SOURCE" in capsys.readouterr().err


def test_default_output_name():
    assert run.default_output("clips/walk.mp4", None) == Path("recordings/walk.rrd")
    assert run.default_output("data/rooftop:test", None) == Path("recordings/rooftop.rrd")
    assert run.default_output(None, 0) == Path("recordings/camera0.rrd")


def test_synthetic_scene_renders_what_the_poses_say():
    """Rendering is geometric: the centre ray of a camera facing the +y wall hits it at (0, 3, 1.5)."""
    quads = synth.build_scene()
    k = synth.intrinsics(64, 48)
    pose = synth.look_pose(np.array([0.0, 0.0, 1.5]), yaw=np.pi / 2, pitch=0.0)
    assert np.allclose(pose.rotation[:, 2], [0, 1, 0], atol=1e-12)  # optical axis along +y
    assert np.allclose(pose.rotation[:, 1], [0, 0, -1], atol=1e-12)  # image "down" is world down
    img = synth.render(quads, pose, k)
    assert img.shape == (48, 64, 3) and img.std() > 10
    wall = next(q for q in quads if q.axis == 1 and q.offset == synth.ROOM[1][1])
    (x0, x1), (z0, z1) = wall.ranges
    th, tw = wall.texture.shape[:2]
    # pixel (24, 32) has its centre half a pixel off the optical axis: hit point of that ray
    hit = np.array([0.0, 3.0, 1.5]) + 3.0 * np.array([0.5 / k.fx, 0.0, -0.5 / k.fy])
    expected = synth.bilinear(wall.texture, np.array([(hit[0] - x0) / (x1 - x0) * (tw - 1)]),
                              np.array([(hit[2] - z0) / (z1 - z0) * (th - 1)]))[0]
    expected = expected * wall.brightness / (1 + 0.01 * 3.0**2)  # fog by depth along the optical axis
    assert np.abs(img[24, 32].astype(float) - expected).max() <= 1.0
    assert cv2.imencode(".png", img)[0]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_connect_streams_into_a_viewer_that_is_already_running(scene, model, tmp_path):
    """``--connect --url``: every frame reaches a running Rerun server (here one that saves what it gets)."""
    port, received = free_port(), tmp_path / "received.rrd"
    # its own process group: .venv/bin/rerun is a wrapper that starts the viewer binary as a child
    viewer = subprocess.Popen([str(RERUN), "--port", str(port), "--save", str(received)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # wait until the server listens
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.2)
        assert cli(f"{scene}:test", "--model", model, "--connect", "--url", f"rerun+http://127.0.0.1:{port}/proxy",
                   "--no-recording") == 0
        time.sleep(2)  # the server writes what it received
    finally:
        os.killpg(viewer.pid, signal.SIGTERM)
        viewer.wait(10)
    assert len(read_back(received)["/world/camera/image"]) == 30


def test_the_demo_refuses_wrong_flags_before_it_is_made(monkeypatch, capsys):
    """A first demo renders and trains for minutes: a flag it cannot take is said before that, not after."""
    def prepare(*args, **kwargs):
        raise AssertionError("the demo was made before its flags were checked")
    monkeypatch.setattr(demo, "prepare", prepare)
    assert run_main(run.main, ["--connect", "--serve"]) == 2
    assert "choose one live viewer" in capsys.readouterr().err
    assert run_main(run.main, ["--live", "--latency-frames", "3"]) == 2
    assert "--latency-frames is the deterministic offline mode" in capsys.readouterr().err


def test_one_live_viewer_at_a_time(scene, model, capsys):
    code = run_main(run.main, [f"{scene}:test", "--model", str(model), "--connect", "--serve", "--no-recording"])
    assert code == 2 and "choose one live viewer" in capsys.readouterr().err
