"""`.sens` reading speed: a 640x480 ScanNet-like stream (JPEG colour at 1280x960, zlib depth)
read through `SensDataset` in order, with the read-ahead that decodes a few frames at a
time in parallel, against one frame at a time; frames per second and the ratio, in one run.

    python benches/sens_read.py [--frames 200] [--repeats 3]
    (after `maturin develop --release`; writes the stream to a temporary folder)
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

from semlaps.datasets import SensDataset, sens
from semlaps.datasets.sens_writer import SensWriter
from semlaps.synthetic import SyntheticSequence


def write(path: Path, frames: int) -> None:
    seq = SyntheticSequence(seed=3, frames=8, width=640, height=480, sensor="kinect")
    rendered = [seq.render(i) for i in range(len(seq))]
    kc = seq.intrinsics.copy()
    kc[:2] *= 2
    big = [np.asarray(Image.fromarray(f.color).resize((1280, 960))) for f in rendered]
    with SensWriter(path, (1280, 960), (640, 480), kc, seq.intrinsics) as w:
        for i in range(frames):
            f = rendered[i % len(rendered)]
            w.add(big[i % len(big)], f.depth_mm, f.pose)


def read_all(path: Path, read_ahead: int) -> float:
    sens.READ_AHEAD = read_ahead
    start = time.perf_counter()
    d = SensDataset(path)
    for i in range(len(d)):
        d[i]
    return len(d) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    default = sens.READ_AHEAD
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.sens"
        write(path, args.frames)
        print(f"{args.frames} frames, {path.stat().st_size / 1e6:.0f} MB, {os.cpu_count()} cores")
        rates: dict[int, list[float]] = {1: [], default: []}
        for _ in range(args.repeats):  # alternated, so that both see the same machine
            for n in rates:
                rates[n].append(read_all(path, n))
    one, ahead = statistics.median(rates[1]), statistics.median(rates[default])
    print(f"one frame at a time:        {one:6.1f} frames/s")
    print(f"read-ahead of {default} (parallel): {ahead:6.1f} frames/s  ({ahead / one:.2f}x)")


if __name__ == "__main__":
    main()
