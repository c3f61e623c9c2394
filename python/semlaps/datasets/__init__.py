"""Dataset readers behind one protocol (`Dataset`: len, indexing into `Frame`s), chosen
by name or detected from the path."""

from __future__ import annotations

from pathlib import Path

from .base import Dataset, DatasetError, Frame, iterate
from .folder import FolderDataset
from .mcap import McapDataset
from .scannet import ScanNetDataset
from .sens import SensDataset
from .tum import TUMDataset

# Name -> (reader, what the layout looks like on disk), in detection order.
LAYOUTS = {
    "tum": (TUMDataset, "rgb.txt + depth.txt + groundtruth.txt (TUM RGB-D)"),
    "scannet": (ScanNetDataset, "color/ depth/ pose/ intrinsic/ (ScanNet export)"),
    "sens": (SensDataset, "a ScanNet .sens sensor stream, or a raw scene folder holding <scene>.sens"),
    "folder": (FolderDataset, "images/ depth/ poses.txt K.txt"),
    "mcap": (McapDataset, "a .mcap log, or a rosbag2 folder with one (ROS 2 images, camera info, /tf)"),
    "synthetic": (None, "'synthetic:seed=N,frames=N,...' (generated, no files)"),
}


def detect_layout(path: str | Path) -> str:
    """The name of the layout at `path`, or DatasetError listing the known layouts."""
    if str(path).startswith("synthetic"):
        return "synthetic"
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"{p}: no such file or folder")
    for name, (reader, _) in LAYOUTS.items():
        if reader is not None and reader.detect(p):
            return name
    known = "\n".join(f"  {name:10s} {desc}" for name, (_, desc) in LAYOUTS.items())
    raise DatasetError(f"{p}: not a known dataset layout. Known layouts:\n{known}")


def open_dataset(path: str | Path, layout: str | None = None) -> Dataset:
    """Opens the sequence at `path` with the reader for `layout` (detected if None)."""
    layout = layout or detect_layout(path)
    if layout not in LAYOUTS:
        raise DatasetError(f"unknown dataloader '{layout}', expected one of: {', '.join(LAYOUTS)}")
    if layout == "synthetic":
        from ..synthetic import parse_spec

        spec = str(path)
        try:
            return parse_spec(spec if spec.startswith("synthetic") else "synthetic")
        except ValueError as e:
            raise DatasetError(str(e)) from e
    reader = LAYOUTS[layout][0]
    assert reader is not None
    return reader(path)


__all__ = [
    "Dataset",
    "DatasetError",
    "FolderDataset",
    "McapDataset",
    "Frame",
    "LAYOUTS",
    "ScanNetDataset",
    "SensDataset",
    "TUMDataset",
    "detect_layout",
    "iterate",
    "open_dataset",
]
