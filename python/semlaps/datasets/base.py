"""What every reader returns (`Frame`), the protocol readers follow (`Dataset`), and
image/matrix loading with error messages that name the file and the problem."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
from PIL import Image

from ..geometry import check_intrinsics, check_pose, scale_intrinsics


class DatasetError(ValueError):
    """A sequence on disk is missing something or holds something unreadable."""


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame with its camera.

    color: (H, W, 3) uint8 RGB, registered to and as large as the depth image.
    depth: (H, W) float32 metres, 0 where invalid.
    intrinsics: (3, 3) float64 pinhole matrix of the depth image.
    pose: (4, 4) float64 camera-to-world, OpenCV camera axes (x right, y down, z forward).
    timestamp: seconds.
    labels: (H, W) uint8 ScanNet-20 ids (0 = unlabelled), when the sequence has labels.
    """

    index: int
    color: np.ndarray
    depth: np.ndarray
    intrinsics: np.ndarray
    pose: np.ndarray
    timestamp: float
    labels: np.ndarray | None = None

    @property
    def size(self) -> tuple[int, int]:
        """(height, width)."""
        h, w = self.depth.shape
        return h, w


@runtime_checkable
class Dataset(Protocol):
    """An indexable RGB-D sequence; readers for each on-disk layout implement it."""

    name: str

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Frame: ...


def iterate(dataset: Dataset) -> Iterator[Frame]:
    for i in range(len(dataset)):
        yield dataset[i]


def check_index(index: int, length: int) -> int:
    if index < 0:
        index += length
    if not 0 <= index < length:
        raise IndexError(f"frame {index} out of range for a sequence of {length} frames")
    return index


def require(path: Path, what: str) -> Path:
    if not path.exists():
        raise DatasetError(f"{path}: missing {what}")
    return path


def _open(path: Path) -> Image.Image:
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    try:
        im = Image.open(path)
        im.load()
    except (OSError, SyntaxError, ValueError) as e:
        raise DatasetError(f"{path}: unreadable or truncated image ({e})") from e
    return im


def read_color(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    im = _open(path)
    if im.mode not in ("RGB", "RGBA", "L", "P", "CMYK", "YCbCr"):
        raise DatasetError(f"{path}: colour image has unsupported mode {im.mode}")
    return np.asarray(im.convert("RGB"))


def read_depth(path: Path, units_per_metre: float) -> np.ndarray:
    """(H, W) float32 metres from a 16-bit single-channel PNG (0 = invalid)."""
    im = _open(path)
    arr = np.asarray(im)
    if arr.ndim != 2 or arr.dtype not in (np.uint16, np.int32):
        raise DatasetError(
            f"{path}: depth must be a single-channel 16-bit image, got mode {im.mode} ({arr.dtype}, shape {arr.shape})"
        )
    if arr.dtype == np.int32 and (arr.min() < 0 or arr.max() > 65535):
        raise DatasetError(f"{path}: depth values outside the 16-bit range")
    return (arr.astype(np.float32) / np.float32(units_per_metre)).astype(np.float32)


def read_label_image(path: Path) -> np.ndarray:
    """(H, W) integer ids from an 8- or 16-bit single-channel PNG."""
    im = _open(path)
    arr = np.asarray(im)
    if arr.ndim != 2 or arr.dtype not in (np.uint8, np.uint16, np.int32):
        raise DatasetError(f"{path}: label image must be single-channel 8/16-bit, got mode {im.mode}")
    return arr


def read_matrix(path: Path, what: str) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: missing {what}")
    try:
        m = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise DatasetError(f"{path}: {what} is not a whitespace-separated numeric matrix ({e})") from e
    return m


def load_pose(m: np.ndarray, where: str) -> np.ndarray:
    try:
        return check_pose(m, where)
    except ValueError as e:
        raise DatasetError(str(e)) from e


def load_intrinsics(m: np.ndarray, where: str) -> np.ndarray:
    try:
        return check_intrinsics(m, where)
    except ValueError as e:
        raise DatasetError(str(e)) from e


def check_aspect(color_size: tuple[int, int], depth_size: tuple[int, int], where: str, tolerance: float = 0.02):
    """Refuses colour (width, height) that cannot be resized onto depth: aspect ratios
    that differ by more than `tolerance`."""
    (cw, ch), (w, h) = color_size, depth_size
    if abs((cw / ch) / (w / h) - 1.0) > tolerance:
        raise DatasetError(
            f"{where}: colour is {cw}x{ch} but depth is {w}x{h}; their aspect ratios differ, "
            "so colour cannot be resized onto depth"
        )


def fit_to_depth(color: np.ndarray, depth_shape: tuple[int, int], where: str, tolerance: float = 0.02) -> np.ndarray:
    """Resizes colour to the depth resolution when the sizes differ but the aspect
    ratios agree within `tolerance`; refuses sizes that cannot be reconciled."""
    h, w = depth_shape
    ch, cw = color.shape[:2]
    if (ch, cw) == (h, w):
        return color
    check_aspect((cw, ch), (w, h), where, tolerance)
    return np.asarray(Image.fromarray(color).resize((w, h), Image.Resampling.BILINEAR))


def resize_labels(labels: np.ndarray, depth_shape: tuple[int, int]) -> np.ndarray:
    h, w = depth_shape
    if labels.shape == (h, w):
        return labels
    return np.asarray(Image.fromarray(labels).resize((w, h), Image.Resampling.NEAREST))


__all__ = [
    "Dataset",
    "DatasetError",
    "Frame",
    "check_aspect",
    "check_index",
    "fit_to_depth",
    "iterate",
    "load_intrinsics",
    "load_pose",
    "read_color",
    "read_depth",
    "read_label_image",
    "read_matrix",
    "require",
    "resize_labels",
    "scale_intrinsics",
]
