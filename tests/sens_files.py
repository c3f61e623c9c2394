"""`.sens` files for the tests, from a synthetic sequence, through the package's writer:
JPEG, PNG or raw colour, zlib or raw depth, optionally with an invalid (-inf) pose, at the
depth size or larger colour."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from semlaps.datasets.sens_writer import SensWriter


def write_sens(path: Path, sequence, color: str = "jpeg", depth: str = "zlib", invalid_pose_at: int | None = None,
               color_scale: int = 1) -> None:  # fmt: skip
    """`color_scale` > 1 stores colour that much larger than depth (as ScanNet does)."""
    f0 = sequence[0]
    h, w = f0.depth.shape
    cw, ch = w * color_scale, h * color_scale
    kc = f0.intrinsics.copy()
    kc[:2] *= color_scale
    with SensWriter(path, (cw, ch), (w, h), kc, f0.intrinsics, color=color, depth=depth) as out:
        for i in range(len(sequence)):
            fr = sequence[i]
            rgb = fr.color if color_scale == 1 else np.asarray(Image.fromarray(fr.color).resize((cw, ch)))
            pose = np.full((4, 4), -np.inf) if i == invalid_pose_at else fr.pose
            out.add(rgb, np.round(fr.depth * 1000.0).astype(np.uint16), pose, timestamp_us=1000 * i)
