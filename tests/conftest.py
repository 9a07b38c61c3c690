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


# ----------------------------------------------------------------------------- bad-input corpus (issue 16)
# One tiny synthetic scene and one checkpoint trained on it for a single step, shared by the whole session.
@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> Path:
    from reloc.synthetic import scene as synth

    return synth.write_demo_dataset(tmp_path_factory.mktemp("tiny_scene"), step=8, size=(64, 48))


@pytest.fixture(scope="session")
def tiny_model(tiny_scene, tmp_path_factory) -> Path:
    from reloc.posenet.trainer import TrainConfig, train

    cfg = TrainConfig(epochs=1, max_steps=1, batch_size=4, short_side=64, crop_size=56, freeze=12, map=False)
    return train(tiny_scene, tmp_path_factory.mktemp("tiny_model"), cfg, val_split=None, quiet=True)
