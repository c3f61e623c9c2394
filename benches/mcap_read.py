"""MCAP reading speed: a 640x480 RGB-D ROS 2 log (rgb8 + 16UC1, zstd chunks, /tf) read
and decoded through `McapDataset`, in frame pairs per second (the sensor gives 30).

    python benches/mcap_read.py [--frames 300] [--size 640x480]
    (after `maturin develop --release`; writes the log to a temporary folder)
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from mcap_logs import write_ros2_log  # noqa: E402

from semlaps.datasets import McapDataset  # noqa: E402
from semlaps.synthetic import SyntheticSequence  # noqa: E402


class Repeated:
    """`frames` frames cycling through a few rendered ones (rendering is not measured)."""

    def __init__(self, seq: SyntheticSequence, frames: int):
        self.frames = [seq[i] for i in range(len(seq))]
        self.n = frames

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int):
        return self.frames[i % len(self.frames)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--size", default="640x480")
    args = parser.parse_args()
    w, h = (int(x) for x in args.size.split("x"))
    seq = Repeated(SyntheticSequence(seed=7, frames=10, width=w, height=h, sensor="kinect"), args.frames)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        write_ros2_log(path, seq)
        print(f"log: {args.frames} frames {w}x{h}, {path.stat().st_size / 1e6:.0f} MB (zstd)")
        for _ in range(3):
            t = time.perf_counter()
            ds = McapDataset(path)
            opened = time.perf_counter() - t
            for i in range(len(ds)):
                ds[i]
            total = time.perf_counter() - t
            print(f"open (index pass) {1000 * opened:6.0f} ms, all frames {total:5.2f} s: "
                  f"{len(ds) / total:6.0f} frame pairs/s")  # fmt: skip


if __name__ == "__main__":
    main()
