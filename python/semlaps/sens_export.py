"""`semlaps export-sens`: a `.sens` file written out in ScanNet's export layout
(color/{i}.jpg, depth/{i}.png uint16 in the file's depth units, pose/{i}.txt,
intrinsic/{intrinsic,extrinsic}_{color,depth}.txt), as ScanNet's own tools do."""

from __future__ import annotations

import io
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image

from . import _core


def export_sens(
    path: str | Path,
    out: str | Path,
    every: int = 1,
    resize_color: bool = False,
    progress: Callable[[int], None] | None = None,
) -> int:
    """Writes every `every`-th frame; with `resize_color` colour is resized to the depth
    size (and intrinsic_color.txt rescaled). Returns the number of frames written."""
    if every < 1:
        raise ValueError(f"every must be at least 1, got {every}")
    sens = _core.SensFile(Path(path))
    h = sens.header
    out = Path(out)
    for sub in ("color", "depth", "pose", "intrinsic"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    (cw, ch), (dw, dh) = h["color_size"], h["depth_size"]
    k_color = h["intrinsic_color"].copy()
    if resize_color:
        k_color[0] *= dw / cw
        k_color[1] *= dh / ch
    for name, m in (("intrinsic_color", k_color), ("extrinsic_color", h["extrinsic_color"]),
                    ("intrinsic_depth", h["intrinsic_depth"]), ("extrinsic_depth", h["extrinsic_depth"])):  # fmt: skip
        np.savetxt(out / "intrinsic" / f"{name}.txt", m, fmt="%.6f")
    written = 0
    for i in range(0, len(sens), every):
        colour, depth = sens.raw(i)
        if h["color_compression"] == 2 and not resize_color:
            (out / "color" / f"{i}.jpg").write_bytes(colour)  # the stored JPEG, untouched
        else:
            rgb = sens.frame(i)["color"]
            img = Image.fromarray(rgb)
            if resize_color:
                img = img.resize((dw, dh), Image.Resampling.BILINEAR)
            buf = io.BytesIO()
            img.save(buf, format="JPEG", quality=95)
            (out / "color" / f"{i}.jpg").write_bytes(buf.getvalue())
        raw = zlib.decompress(depth) if h["depth_compression"] == 1 else depth
        Image.fromarray(np.frombuffer(raw, "<u2").reshape(dh, dw)).save(out / "depth" / f"{i}.png")
        np.savetxt(out / "pose" / f"{i}.txt", sens.pose(i), fmt="%.9f")
        written += 1
        if progress is not None:
            progress(1)
    return written
