from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from semlaps.synthetic import SyntheticSequence  # noqa: E402

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
HOLOLENS = SHARED / "data" / "hololens-office-000"


@pytest.fixture(scope="session")
def walk() -> SyntheticSequence:
    """A 320x240 walk with exact depth through a living room."""
    return SyntheticSequence(seed=11, frames=121, width=320, height=240, sensor="exact", kind="living")


@pytest.fixture(scope="session")
def scannet_dir(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SyntheticSequence]:
    """A short Kinect-noise sequence written in the ScanNet layout."""
    seq = SyntheticSequence(seed=5, frames=4, width=160, height=120, sensor="kinect", kind="office")
    out = seq.write_scannet(tmp_path_factory.mktemp("scannet") / "scene0005_00")
    return out, seq


@pytest.fixture()
def hololens() -> Path:
    if not HOLOLENS.is_dir():
        pytest.skip(f"the real HoloLens sequence is not present at {HOLOLENS} (it ships in ../shared)")
    return HOLOLENS
