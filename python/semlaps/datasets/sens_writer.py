"""Writing ScanNet `.sens` streams (version 4, little-endian), frame by frame: what the
synthetic ScanNet-like tree is made of, and what the tests read back."""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path
from typing import BinaryIO

import numpy as np
from PIL import Image

COLOR_COMPRESSION = {"raw": 0, "png": 1, "jpeg": 2}
DEPTH_COMPRESSION = {"raw": 0, "zlib": 1}
DEPTH_SHIFT = 1000.0  # stored depth units per metre, as ScanNet's


def _mat(m: np.ndarray) -> bytes:
    return struct.pack("<16f", *np.asarray(m, np.float32).ravel())


def _k4(k: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = k
    return out


class SensWriter:
    """`with SensWriter(path, ...) as w: w.add(color, depth_mm, pose)`. The frame count in
    the header is written when the writer closes."""

    def __init__(
        self,
        path: str | Path,
        color_size: tuple[int, int],
        depth_size: tuple[int, int],
        color_intrinsics: np.ndarray,
        depth_intrinsics: np.ndarray,
        color: str = "jpeg",
        depth: str = "zlib",
        sensor_name: str = "StructureSensor",
        jpeg_quality: int = 95,
    ):
        if color not in COLOR_COMPRESSION or depth not in DEPTH_COMPRESSION:
            raise ValueError(f"compression: colour one of {list(COLOR_COMPRESSION)}, depth one of "
                             f"{list(DEPTH_COMPRESSION)}; got {color!r}, {depth!r}")  # fmt: skip
        self.color_kind, self.depth_kind, self.quality = color, depth, jpeg_quality
        self.color_size, self.depth_size = color_size, depth_size  # (width, height)
        self.frames = 0
        self._file: BinaryIO = open(path, "wb")  # noqa: SIM115 (closed by close())
        name = sensor_name.encode()
        head = [struct.pack("<I", 4), struct.pack("<Q", len(name)), name]
        head += [_mat(_k4(color_intrinsics)), _mat(np.eye(4)), _mat(_k4(depth_intrinsics)), _mat(np.eye(4))]
        head += [struct.pack("<ii", COLOR_COMPRESSION[color], DEPTH_COMPRESSION[depth])]
        head += [struct.pack("<IIII", *color_size, *depth_size), struct.pack("<f", DEPTH_SHIFT)]
        self._file.write(b"".join(head))
        self._count_at = self._file.tell()
        self._file.write(struct.pack("<Q", 0))

    def add(self, color: np.ndarray, depth_mm: np.ndarray, pose: np.ndarray, timestamp_us: int | None = None) -> None:
        """One frame: (H, W, 3) uint8 colour at the colour size, (h, w) uint16 depth in mm
        at the depth size, the 4x4 camera-to-world pose (-inf where tracking failed)."""
        (cw, ch), (dw, dh) = self.color_size, self.depth_size
        if color.shape != (ch, cw, 3) or depth_mm.shape != (dh, dw):
            raise ValueError(f"frame {self.frames}: colour {color.shape} and depth {depth_mm.shape}, "
                             f"expected ({ch}, {cw}, 3) and ({dh}, {dw})")  # fmt: skip
        if self.color_kind == "raw":
            c = np.ascontiguousarray(color, np.uint8).tobytes()
        else:
            buf = io.BytesIO()
            Image.fromarray(color).save(buf, format=self.color_kind.upper(), quality=self.quality)
            c = buf.getvalue()
        raw = np.ascontiguousarray(depth_mm, "<u2").tobytes()
        d = zlib.compress(raw) if self.depth_kind == "zlib" else raw
        t = 33_333 * self.frames if timestamp_us is None else timestamp_us
        self._file.write(b"".join([_mat(pose), struct.pack("<QQ", t, t), struct.pack("<QQ", len(c), len(d)), c, d]))
        self.frames += 1

    def close(self) -> None:
        if self._file.closed:
            return
        self._file.seek(self._count_at)
        self._file.write(struct.pack("<Q", self.frames))
        self._file.close()

    def __enter__(self) -> SensWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
