from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"
ROOFTOP = SHARED_DATA / "rooftop"
SEVENSCENES = SHARED_DATA / "7scenes-stairs-mini"

torch.set_num_threads(2)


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
