"""The label set: the 20 ScanNet benchmark classes plus 0 = unlabelled (21 outputs),
and the mapping from NYU40 ids (what ScanNet and the synthetic generator write)."""

from __future__ import annotations

import numpy as np

NUM_CLASSES = 21
"""Network outputs: class 0 (unlabelled / ignored) and the 20 benchmark classes."""

UNLABELLED = 0

CLASS_NAMES: tuple[str, ...] = (
    "unlabelled",
    "wall",
    "floor",
    "cabinet",
    "bed",
    "chair",
    "sofa",
    "table",
    "door",
    "window",
    "bookshelf",
    "picture",
    "counter",
    "desk",
    "curtain",
    "refrigerator",
    "shower curtain",
    "toilet",
    "sink",
    "bathtub",
    "otherfurniture",
)

# The ScanNet benchmark's colours for the 20 classes (RGB), black for unlabelled.
CLASS_COLORS = np.array(
    [
        (0, 0, 0),
        (174, 199, 232),
        (152, 223, 138),
        (31, 119, 180),
        (255, 187, 120),
        (188, 189, 34),
        (140, 86, 75),
        (255, 152, 150),
        (214, 39, 40),
        (197, 176, 213),
        (148, 103, 189),
        (196, 156, 148),
        (23, 190, 207),
        (247, 182, 210),
        (219, 219, 141),
        (255, 127, 14),
        (158, 218, 229),
        (44, 160, 44),
        (112, 128, 144),
        (227, 119, 194),
        (82, 84, 163),
    ],
    dtype=np.uint8,
)

# NYU40 id -> ScanNet-20 id; NYU40 1-12 keep their ids, the rest listed here, everything else -> 0.
_NYU40_TO_SCANNET20 = {i: i for i in range(1, 13)} | {
    14: 13,  # desk
    16: 14,  # curtain
    24: 15,  # refrigerator
    28: 16,  # shower curtain
    33: 17,  # toilet
    34: 18,  # sink
    36: 19,  # bathtub
    39: 20,  # otherfurniture
}

NYU40_TO_SCANNET20 = np.zeros(65536, dtype=np.uint8)
"""Lookup table indexed by NYU40 id (any uint16 value) giving the ScanNet-20 id."""
for _nyu, _ours in _NYU40_TO_SCANNET20.items():
    NYU40_TO_SCANNET20[_nyu] = _ours
NYU40_TO_SCANNET20.setflags(write=False)


def nyu40_to_scannet20(labels: np.ndarray) -> np.ndarray:
    """Maps an array of NYU40 ids (any integer dtype, values >= 0) to ScanNet-20 ids (uint8)."""
    labels = np.asarray(labels)
    if labels.size and (labels.min() < 0 or labels.max() > 65535):
        raise ValueError(f"NYU40 ids must lie in 0..65535, got {labels.min()}..{labels.max()}")
    return NYU40_TO_SCANNET20[labels.astype(np.intp, copy=False)]


def colorize(labels: np.ndarray) -> np.ndarray:
    """RGB image (..., 3) uint8 of ScanNet-20 labels; ids outside 0..20 become black."""
    labels = np.asarray(labels)
    safe = np.where((labels >= 0) & (labels < NUM_CLASSES), labels, 0)
    return CLASS_COLORS[safe]
