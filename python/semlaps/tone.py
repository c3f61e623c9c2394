"""Brightness and contrast of colour images, as a segmentation net's input.

A net trained on one kind of camera fails on another whose images are much darker or
harsher: the shipped LPN saw only synthetic renders, bright and soft (mean pixel value
138-195, standard deviation 21-49), and the HoloLens office in `../shared` is dark and
harsh (98 and 70). `ToneRange` is the range of a training set's sequences (each
sequence's mean and standard deviation of all its pixel values); an export carries it in
its metadata, and `ToneMatch` maps a sequence that lies outside it onto the nearest
edge, as one gain and offset for all three channels, leaving colours in the range as
they are. It follows the sequence (the statistics of every frame it has seen), not each
frame, so a frame of a white wall is not made grey.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .datasets.base import Dataset


@dataclass(frozen=True)
class ToneRange:
    """The brightness (mean pixel value, 0..255) and contrast (standard deviation of the
    pixel values) that a net's training sequences spanned: (lowest, highest) each."""

    brightness: tuple[float, float]
    contrast: tuple[float, float]

    def __post_init__(self) -> None:
        for name, (lo, hi) in (("brightness", self.brightness), ("contrast", self.contrast)):
            if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo <= hi):
                raise ValueError(f"tone range: {name} must be (low, high) with 0 <= low <= high, got ({lo}, {hi})")

    def to_dict(self) -> dict[str, list[float]]:
        return {"brightness": [round(float(x), 2) for x in self.brightness],
                "contrast": [round(float(x), 2) for x in self.contrast]}  # fmt: skip

    @classmethod
    def from_dict(cls, data: Any) -> ToneRange:
        try:
            (b0, b1), (c0, c1) = data["brightness"], data["contrast"]
            return cls((float(b0), float(b1)), (float(c0), float(c1)))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"not a tone range: {data!r} ({e})") from e


class ToneStatistics:
    """Running sums of the pixel values of colour images (any sizes)."""

    def __init__(self) -> None:
        self.count = 0
        self.sum = 0.0
        self.squares = 0.0

    def add(self, color: np.ndarray) -> None:
        # As float64 the sums of 0..255 and their squares stay exact (below 2^53) for any
        # image size in practice. Not np.dot: a BLAS call this long wakes OpenBLAS's
        # threads, which then spin on the cores for a while after it returns, and on a
        # 2-core machine that halved the speed of every stage after it (the LPN, QPOS and
        # SegConvNet all took twice as long in benches/pipeline.py).
        values = np.asarray(color, np.float64).reshape(-1)
        self.count += values.size
        self.sum += float(values.sum())
        self.squares += float(np.einsum("i,i->", values, values))

    @property
    def brightness(self) -> float:
        return self.sum / max(self.count, 1)

    @property
    def contrast(self) -> float:
        mean = self.brightness
        return float(np.sqrt(max(self.squares / max(self.count, 1) - mean * mean, 0.0)))


def tone_range(datasets: Sequence[Dataset], every: int = 10) -> ToneRange:
    """The range of the sequences' brightness and contrast, each sequence measured on
    every `every`-th frame."""
    if not datasets:
        raise ValueError("tone range: no sequences")
    stats = []
    for ds in datasets:
        s = ToneStatistics()
        for i in range(0, len(ds), every):
            s.add(ds[i].color)
        stats.append((s.brightness, s.contrast))
    b, c = np.array(stats).T
    return ToneRange((float(b.min()), float(b.max())), (float(c.min()), float(c.max())))


class ToneMatch:
    """Maps each colour image of one sequence so that the sequence's brightness and
    contrast (over every image given so far) lie in `target`: pixel values x become
    (x - b) * c' / c + b', with b' and c' the nearest values within the range to the
    sequence's b and c. Images of a sequence already within the range come back as
    they are (the same array)."""

    def __init__(self, target: ToneRange):
        self.target = target
        self.seen = ToneStatistics()

    def gain_offset(self) -> tuple[float, float]:
        """The gain and offset the next image gets (1, 0 within the range)."""
        b, c = self.seen.brightness, self.seen.contrast
        (b0, b1), (c0, c1) = self.target.brightness, self.target.contrast
        to_b, to_c = min(max(b, b0), b1), min(max(c, c0), c1)
        # An image of one grey has no contrast to stretch: only its brightness moves.
        gain = to_c / c if c > 1e-6 else 1.0
        return gain, to_b - gain * b

    def __call__(self, color: np.ndarray) -> np.ndarray:
        self.seen.add(color)
        gain, offset = self.gain_offset()
        if gain == 1.0 and offset == 0.0:
            return color
        return np.clip(np.asarray(color, np.float32) * gain + offset, 0, 255).round().astype(np.uint8)
