"""ScanNet's raw category ids (its `label-filt/` images) to NYU40 ids, through the
`scannetv2-labels.combined.tsv` that comes with ScanNet (columns `id` and `nyu40id`)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from .base import DatasetError

TSV_NAME = "scannetv2-labels.combined.tsv"


def read_label_map(path: str | Path) -> np.ndarray:
    """A lookup table: raw id -> NYU40 id (0 for ids the file does not list)."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f, delimiter="\t"))
    except OSError as e:
        raise DatasetError(f"{path}: cannot read the label map ({e.strerror})") from e
    if not rows or not {"id", "nyu40id"} <= set(rows[0]):
        raise DatasetError(f"{path}: not a ScanNet label map (needs tab-separated columns 'id' and 'nyu40id')")
    try:
        pairs = [(int(r["id"]), int(r["nyu40id"] or 0)) for r in rows]
    except ValueError as e:
        raise DatasetError(f"{path}: bad id in the label map ({e})") from e
    if any(i < 0 or i > 65535 or n < 0 or n > 40 for i, n in pairs):
        raise DatasetError(f"{path}: ids must lie in 0..65535 and NYU40 ids in 0..40")
    table = np.zeros(65536, np.uint16)
    for i, n in pairs:
        table[i] = n
    return table


def find_label_map(scene: Path) -> Path | None:
    """The tsv in the scene folder or up to two folders above it (where ScanNet keeps it)."""
    for folder in (scene, scene.parent, scene.parent.parent):
        if (folder / TSV_NAME).is_file():
            return folder / TSV_NAME
    return None
