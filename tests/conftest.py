from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"
ROOFTOP = SHARED_DATA / "rooftop"
SEVENSCENES = SHARED_DATA / "7scenes-stairs-mini"

torch.set_num_threads(2)
# pycolmap loaded as reloc loads it (one OpenMP thread inside it, for repeatable labelling) before any test
# imports it directly
from reloc.colmap import load_pycolmap

load_pycolmap()


def require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared test data not found: {path}")
    return path


@pytest.fixture(scope="session")
def rooftop() -> Path:
    return require(ROOFTOP)


@pytest.fixture(scope="session")
def sevenscenes() -> Path:
    return require(SEVENSCENES)


@pytest.fixture(scope="session")
def rooftop_frames(rooftop):
    """The rooftop train split and its first eight frames resized for a 64/56 model: (dataset, images,
    preprocessor)."""
    from reloc.datasets import open_dataset
    from reloc.posenet.preprocess import PreprocessConfig, Preprocessor, load_rgb

    data = open_dataset(rooftop, "train")
    pre = Preprocessor(PreprocessConfig(64, 56))
    return data, [pre.resize(load_rgb(f.image_path)) for f in data.frames[:8]], pre


# ----------------------------------------------------------------------------- inputs written by tests
# One writer per kind of input, in tests/inputs.py (where plain code such as tests/bad_inputs.py imports it);
# these fixtures hand it to tests.
@pytest.fixture(scope="session")
def make_image():
    """``make_image(path, seed=0, size=(64, 48)) -> path``: a PNG of noise drawn from ``seed``."""
    from tests.inputs import write_image

    return write_image


@pytest.fixture(scope="session")
def make_video():
    """``make_video(path, frames_or_count, fps=10, codec="libx264", size=(64, 48)) -> path``: RGB frames
    (or a count of ``tests.inputs.frame_image`` frames) encoded with pts 0, 1, ..."""
    from tests.inputs import write_video

    return write_video


@pytest.fixture(scope="session")
def make_colmap_model():
    """``make_colmap_model(root, poses, names=None, camera_model="PINHOLE", params=..., size=(64, 48),
    train=None, test=None, first_seed=0) -> root``: a COLMAP dataset folder with images, text model and
    split files."""
    from tests.inputs import write_colmap_model

    return write_colmap_model


# ----------------------------------------------------------------------------- bad-input corpus (issue 16)
# One tiny synthetic scene and one checkpoint trained on it for a single step, shared by the whole session.
@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> Path:
    from reloc.synthetic import scene as synth

    return synth.write_demo_dataset(tmp_path_factory.mktemp("tiny_scene"), step=8, size=(64, 48))


@pytest.fixture(scope="session")
def tiny_model(tiny_scene, tmp_path_factory) -> Path:
    from dataclasses import replace

    from reloc.posenet.trainer import train
    from tests.inputs import TINY_TRAIN

    cfg = replace(TINY_TRAIN, max_steps=1, map=False)  # one step, no map: all the corpus needs of a model
    return train(tiny_scene, tmp_path_factory.mktemp("tiny_model"), cfg, val_split=None)
