"""ScanNet's raw category ids (its `label-filt/` images) to NYU40 ids, through the
`scannetv2-labels.combined.tsv` that comes with ScanNet (columns `id` and `nyu40id`), and
the label images of a raw scene folder."""

from __future__ import annotations

import csv
import io
import zipfile
from pathlib import Path, PurePosixPath

import numpy as np
from PIL import Image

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


class RawLabelFrames:
    """A scene's per-frame label images of raw ids, as NYU40 ids: `label-filt/{i}.png` in the
    scene folder, or inside the `<scene>_2d-label-filt.zip` that ScanNet ships. Frames may
    be missing (ScanNet labels a subset); `nyu40(i)` is None for them."""

    def __init__(self, source: Path, table: np.ndarray):
        self.source, self.table = source, table
        if source.is_dir():
            self._zip = None
            names = [p.name for p in source.iterdir()]
        else:
            try:
                self._zip = zipfile.ZipFile(source)
            except (OSError, zipfile.BadZipFile) as e:
                raise DatasetError(f"{source}: cannot read the label archive ({e})") from e
            names = [n for n in self._zip.namelist() if not n.endswith("/")]
        self._members = {}
        for n in names:
            stem, _, suffix = PurePosixPath(n).name.partition(".")
            if suffix.lower() == "png" and stem.isdigit():
                self._members[int(stem)] = n
        if not self._members:
            raise DatasetError(f"{source}: no numbered .png label images")

    @classmethod
    def find(cls, scene: Path, label_map: str | Path | None = None) -> RawLabelFrames | None:
        """The scene's label images, if it has any; they need the label map (given, or
        found near the scene) to mean anything, so without one this is an error."""
        candidates = [scene / "label-filt", scene / f"{scene.name}_2d-label-filt.zip"]
        source = next((c for c in candidates if c.exists()), None)
        if source is None:
            return None
        tsv = Path(label_map) if label_map is not None else find_label_map(scene)
        if tsv is None:
            raise DatasetError(
                f"{source}: ScanNet's raw label ids; give the label map ({TSV_NAME}, --label-map) "
                "to turn them into classes"
            )
        return cls(source, read_label_map(tsv))

    def __len__(self) -> int:
        return len(self._members)

    def nyu40(self, i: int) -> np.ndarray | None:
        name = self._members.get(i)
        if name is None:
            return None
        where = f"{self.source}: {name}"
        try:
            if self._zip is None:
                im = Image.open(self.source / name)
            else:
                im = Image.open(io.BytesIO(self._zip.read(name)))
            raw = np.asarray(im)
        except (OSError, SyntaxError, ValueError, zipfile.BadZipFile) as e:
            raise DatasetError(f"{where}: unreadable label image ({e})") from e
        if raw.ndim != 2 or raw.dtype.kind not in "ui" or raw.max(initial=0) >= len(self.table):
            raise DatasetError(f"{where}: label image must be single-channel 8/16-bit ids, got mode {im.mode}")
        return self.table[raw]
