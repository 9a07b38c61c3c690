"""reloc.robust: corruptions (deterministic, shape/dtype kept, monotonic in severity), clips, the SIFT
peer on a small map, and the eval command end to end on a 20-frame slice of rooftop."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from reloc.cli import run_main
from reloc.datasets import Dataset, Intrinsics, open_dataset
from reloc.posenet.preprocess import load_rgb
from reloc.robust import corruptions as C
from reloc.robust.sequences import frame_numbers, stretches

ROOT = Path(__file__).resolve().parents[2]
ROOFTOP = ROOT.parent / "shared" / "data" / "rooftop"
MINI_TRAIN = range(15, 31)  # frames 15-30 are training frames of rooftop...
MINI_TEST = range(31, 35)  # ...and 31-34 the start of the first test stretch


def _rooftop():
    if not ROOFTOP.is_dir():
        pytest.skip(f"shared test data not found: {ROOFTOP}")
    return ROOFTOP


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    """A real frame at half size: texture matters for the sharpness and contrast measures."""
    rgb = load_rgb(_rooftop() / "images" / "frame_00150.png")
    return cv2.resize(rgb, (240, 136), interpolation=cv2.INTER_AREA)


# ----------------------------------------------------------------------------- corruptions
def sharpness(img):
    return float(cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var())


def brightness(img):
    return float(img.mean())


def contrast(img):
    return float(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).std())


# Per corruption: a measure of its strength and whether it rises (+1) or falls (-1) with severity.
STRENGTH = {
    "motion_blur": (sharpness, -1),
    "defocus_blur": (sharpness, -1),
    "dusk": (brightness, -1),
    "night": (brightness, -1),
    "fog": (contrast, -1),
    "rain": (None, +1),  # mean absolute change from the clean frame
    "jpeg": (None, +1),
    "zoom": (None, +1),  # focal length factor, below
}


@pytest.mark.parametrize("name", list(C.CORRUPTIONS))
def test_corruption_is_deterministic_and_keeps_shape_and_dtype(frame, name):
    for severity in C.SEVERITIES:
        a = C.CORRUPTIONS[name](frame, severity, np.random.default_rng(3))
        b = C.CORRUPTIONS[name](frame, severity, np.random.default_rng(3))
        assert a.shape == frame.shape and a.dtype == np.uint8
        assert np.array_equal(a, b)
        assert not np.array_equal(a, frame)


@pytest.mark.parametrize("name", list(C.CORRUPTIONS))
def test_corruption_grows_with_severity(frame, name):
    measure, sign = STRENGTH[name]
    outs = [C.CORRUPTIONS[name](frame, s, np.random.default_rng(5)) for s in C.SEVERITIES]
    if name == "zoom":
        values = [C.zoom_transform(frame.shape, s, np.random.default_rng(5))[0, 0] for s in C.SEVERITIES]
    elif measure is None:
        values = [float(np.abs(o.astype(float) - frame).mean()) for o in outs]
    else:
        values = [measure(o) for o in outs]
        clean = measure(frame)
        assert sign * (values[0] - clean) > 0, (
            f"level 1 of {name} does not move {measure.__name__} from clean"
        )
    steps = sign * np.diff(values)
    assert np.all(steps > 0), f"{name}: strength not monotonic in severity: {values}"


def test_random_corruptions_change_with_the_seed(frame):
    for name in ("motion_blur", "night", "rain", "zoom", "fog"):
        a = C.CORRUPTIONS[name](frame, 3, np.random.default_rng(1))
        b = C.CORRUPTIONS[name](frame, 3, np.random.default_rng(2))
        assert not np.array_equal(a, b), name
    assert np.array_equal(
        C.corrupt("night", frame, 2, C.frame_rng(0, "night", 2, 7))[0],
        C.corrupt("night", frame, 2, C.frame_rng(0, "night", 2, 7))[0],
    )


def test_zoom_intrinsics_follow_the_pixels():
    """A bright dot at pixel centre (u, v) lands where the adjusted intrinsics say it must."""
    h, w = 120, 200
    img = np.zeros((h, w, 3), np.uint8)
    row, col = 70, 120  # continuous coordinates (COLMAP): (col + 0.5, row + 0.5)
    img[row, col] = 255
    intr = Intrinsics(100.0, 100.0, 100.0, 60.0, w, h)
    out, new = C.corrupt("zoom", img, 4, np.random.default_rng(0), intr)
    grey = out[..., 0].astype(float)
    ys, xs = np.mgrid[0:h, 0:w]
    centroid = np.array([(grey * xs).sum(), (grey * ys).sum()]) / grey.sum() + 0.5
    # the dot is the ray ((u - cx) / fx, (v - cy) / fy) of the original camera
    ray = np.array([(col + 0.5 - intr.cx) / intr.fx, (row + 0.5 - intr.cy) / intr.fy])
    expected = np.array([new.fx * ray[0] + new.cx, new.fy * ray[1] + new.cy])
    assert np.allclose(centroid, expected, atol=0.15)  # a half-pixel slip would be 0.3 px here
    assert new.fx == pytest.approx(1.6 * intr.fx) and new.width == w


def test_names_levels_and_bad_input(frame):
    assert C.resolve_corruptions("blur,night,haze,intrinsics") == ["motion_blur", "night", "fog", "zoom"]
    assert C.resolve_corruptions("all") == list(C.CORRUPTIONS)
    assert C.parse_levels("1-3,5") == [1, 2, 3, 5]
    with pytest.raises(ValueError, match="unknown corruption"):
        C.resolve_corruptions("blur,snow")
    with pytest.raises(ValueError):
        C.parse_levels("0-6")
    with pytest.raises(ValueError, match="severity"):
        C.dusk(frame, 6, np.random.default_rng(0))
    with pytest.raises(ValueError, match="RGB uint8"):
        C.fog(frame.astype(np.float32), 1, np.random.default_rng(0))


def test_sequences():
    names = [f"images/frame_{i:05d}.png" for i in [*range(31, 41), *range(71, 81), 95]]
    assert frame_numbers(names)[:2].tolist() == [31, 32]
    assert [(s.start, s.stop) for s in stretches(names)] == [(0, 10), (10, 20), (20, 21)]
    assert frame_numbers(["b.png", "a.png"]).tolist() == [0, 1]  # no increasing numbers: list order


# ----------------------------------------------------------------------------- clips
def _mini_split(split: str) -> Dataset:
    """The mini slice of rooftop as a Dataset (frames 15-30 train, 31-34 test)."""
    wanted = {f"images/frame_{i:05d}.png" for i in (MINI_TRAIN if split == "train" else MINI_TEST)}
    ds = open_dataset(_rooftop(), split)
    return Dataset(ds.root, ds.format, split, [f for f in ds.frames if f.name in wanted], ds.units)


def test_make_clips_writes_videos_and_datasets(tmp_path):
    import av

    from reloc.robust.make import make_clips

    test = _mini_split("test")
    clips = make_clips(test, tmp_path, ["night", "zoom"], [2], seed=0, fps=10)
    assert [c["name"] for c in clips] == ["night_2", "zoom_2"]
    assert (tmp_path / "grid.png").is_file() and (tmp_path / "clips.json").is_file()
    with av.open(str(tmp_path / "night_2.mp4")) as video:
        frames = [f for f in video.decode(video=0)]
    assert len(frames) == len(test) and frames[0].to_ndarray(format="rgb24").shape == (270, 480, 3)
    assert [round(float(f.time), 2) for f in frames] == [0.0, 0.1, 0.2, 0.3]
    night = open_dataset(tmp_path / "night_2", "test")
    assert [f.pose.position.tolist() for f in night.frames] == [f.pose.position.tolist() for f in test.frames]
    assert night.intrinsics == pytest.approx(test.intrinsics)
    assert load_rgb(night.frames[0].image_path).mean() < load_rgb(test.frames[0].image_path).mean()
    zoomed = open_dataset(tmp_path / "zoom_2", "test").intrinsics
    assert zoomed.fx == pytest.approx(1.25 * test.intrinsics.fx)
    assert not list(tmp_path.glob(".*"))  # no temporary leftovers


# ----------------------------------------------------------------------------- the peer and PoseNet + map
def test_eval_end_to_end_on_a_mini_dataset(tmp_path):
    """A tiny model trained with its map on a 16+4 frame dataset folder, two corruptions at one level:
    table, JSON, plot; the peer localises against the model's map, PoseNet + map falls back to PoseNet."""
    from reloc.posenet.trainer import train
    from reloc.robust.__main__ import main
    from tests.inputs import TINY_TRAIN

    data = tmp_path / "mini"
    (data / "images").mkdir(parents=True)
    meta = json.loads((_rooftop() / "transforms.json").read_text())
    keep = {f"images/frame_{i:05d}.png" for i in (*MINI_TRAIN, *MINI_TEST)}
    meta["frames"] = [f for f in meta["frames"] if f["file_path"] in keep]
    for f in meta["frames"]:
        (data / f["file_path"]).symlink_to(_rooftop() / f["file_path"])
    meta["train_filenames"] = [f"images/frame_{i:05d}.png" for i in MINI_TRAIN]
    meta["test_filenames"] = [f"images/frame_{i:05d}.png" for i in MINI_TEST]
    (data / "transforms.json").write_text(json.dumps(meta))
    model = train(data, tmp_path / "run", TINY_TRAIN, val_split=None)
    out = tmp_path / "robust"
    rc = main(["eval", str(model), f"{data}:test", "--corruptions", "night,zoom", "--levels", "2",
               "--out", str(out), "--quiet"])
    assert rc == 0
    result = json.loads((out / "robust.json").read_text())
    assert result["methods"]["sift"]["map_build"]["reused"] is True  # the map reloc.train wrote
    for method in ("posenet", "posenet_kalman", "sift", "posenet_map"):
        for corruption, level in (("clean", "0"), ("night", "2"), ("zoom", "2")):
            cell = result["results"][method][corruption][level]
            assert {"position_median", "rotation_median", "success_rate", "ms_per_query",
                    "cpu_ms_per_query"} <= set(cell)
    clean = result["results"]
    # a model trained for two steps retrieves poorly: some clean frames register (1 to 3 of 4 seen, by the
    # thread count), and those precisely
    assert clean["sift"]["clean"]["0"]["registration_rate"] >= 0.25
    assert clean["sift"]["clean"]["0"]["position_median_registered"] < 0.05
    # PoseNet + map, frame by frame: where the peer registers, the map's pose (the peer's errors exactly);
    # where it does not (no pose: null errors), PoseNet's pose (PoseNet's errors on that frame exactly)
    per_frame, queried = result["per_frame"], result["methods"]["posenet_map"]["query_indices"]
    assert queried == list(range(len(MINI_TEST)))  # --peer-every 1: every test frame
    sources = []
    for corruption, level in (("clean", "0"), ("night", "2"), ("zoom", "2")):
        fused, peer, net = (per_frame[m][corruption][level] for m in ("posenet_map", "sift", "posenet"))
        registered = [e is not None for e in peer["position_errors"]]
        assert [e is not None for e in peer["rotation_errors"]] == registered
        assert clean["sift"][corruption][level]["registration_rate"] == pytest.approx(np.mean(registered))
        for k, i in enumerate(queried):
            if registered[k]:
                expected = (peer["position_errors"][k], peer["rotation_errors"][k])
            else:
                expected = (net["position_errors"][i], net["rotation_errors"][i])
                assert None not in expected  # PoseNet always answers
            assert (fused["position_errors"][k], fused["rotation_errors"][k]) == expected, (corruption, k)
            sources.append("map" if registered[k] else "posenet")
    assert set(sources) == {"map", "posenet"}, sources  # both kinds of frame were checked
    assert (out / "robust_severity.png").stat().st_size > 10_000
    assert "PoseNet + map" in (out / "robust.md").read_text()


def test_cli_bad_input_is_one_line(tmp_path, capsys):
    from reloc.robust.__main__ import main

    assert run_main(main, ["eval", str(tmp_path / "missing.pt"), str(tmp_path)]) == 2
    assert run_main(main, ["make", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
    assert run_main(main, ["make", str(_rooftop()), "--out", str(tmp_path / "o"), "--corruptions", "snow"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error: ") for line in err)
    assert not (tmp_path / "o").exists()
