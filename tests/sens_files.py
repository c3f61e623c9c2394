"""Writing ScanNet `.sens` files for the tests (version 4, little-endian), from a
synthetic sequence: JPEG, PNG or raw colour, zlib or raw depth, optionally with an
invalid (-inf) pose, at the depth size or larger colour."""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path

import numpy as np
from PIL import Image

COLOR = {"raw": 0, "png": 1, "jpeg": 2}
DEPTH = {"raw": 0, "zlib": 1}


def _mat(m: np.ndarray) -> bytes:
    return struct.pack("<16f", *np.asarray(m, np.float32).ravel())


def color_payload(rgb: np.ndarray, kind: str) -> bytes:
    if kind == "raw":
        return rgb.tobytes()
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG" if kind == "png" else "JPEG", quality=95)
    return buf.getvalue()


def write_sens(path: Path, sequence, color: str = "jpeg", depth: str = "zlib", invalid_pose_at: int | None = None,
               color_scale: int = 1) -> None:  # fmt: skip
    """`color_scale` > 1 stores colour that much larger than depth (as ScanNet does)."""
    f0 = sequence[0]
    h, w = f0.depth.shape
    ch, cw = h * color_scale, w * color_scale
    k4 = np.eye(4)
    k4[:3, :3] = f0.intrinsics
    kc = k4.copy()
    kc[:2] *= color_scale
    name = b"StructureSensor"
    out = [struct.pack("<I", 4), struct.pack("<Q", len(name)), name]
    out += [_mat(kc), _mat(np.eye(4)), _mat(k4), _mat(np.eye(4))]
    out += [struct.pack("<ii", COLOR[color], DEPTH[depth]), struct.pack("<IIII", cw, ch, w, h)]
    out += [struct.pack("<f", 1000.0), struct.pack("<Q", len(sequence))]
    for i in range(len(sequence)):
        fr = sequence[i]
        rgb = fr.color if color_scale == 1 else np.asarray(Image.fromarray(fr.color).resize((cw, ch)))
        c = color_payload(rgb, color)
        raw = np.round(fr.depth * 1000.0).astype("<u2").tobytes()
        d = zlib.compress(raw) if depth == "zlib" else raw
        pose = np.full((4, 4), -np.inf) if i == invalid_pose_at else fr.pose
        out += [_mat(pose), struct.pack("<QQ", 1000 * i, 1000 * i + 5), struct.pack("<QQ", len(c), len(d)), c, d]
    Path(path).write_bytes(b"".join(out))
