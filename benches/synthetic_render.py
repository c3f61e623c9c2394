"""Rendering speed of the synthetic generator through the Python API.

Prints the median time per frame and frames per second for rendering alone, rendering
plus the Kinect depth model, and the whole ScanNet-layout write (JPEG + PNGs) at
640x480 and 320x240. Run after `maturin develop --release` for representative figures:

    python benches/synthetic_render.py [--frames 60]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

from semlaps import _core
from semlaps.synthetic import SyntheticSequence


def median_ms(fn, n: int) -> float:
    times = []
    for i in range(n):
        t = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1000.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    print(f"{'size':>9} {'stage':>22} {'median ms':>10} {'fps':>8}")
    for w, h in ((640, 480), (320, 240)):
        seq = SyntheticSequence(seed=args.seed, frames=args.frames, width=w, height=h, sensor="kinect")
        k, poses = seq.intrinsics, seq.poses
        render = median_ms(lambda i, s=seq, k=k, p=poses, w=w, h=h: s.scene.render(p[i], k, w, h), args.frames)

        def render_noise(i, s=seq, k=k, p=poses, w=w, h=h):
            r = s.scene.render(p[i], k, w, h)
            _core.apply_depth_noise(r["depth"], r["incidence"], "kinect", 0, i)

        noisy = median_ms(render_noise, args.frames)
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            seq.write_scannet(tmp)
            write = (time.perf_counter() - t) * 1000.0 / len(seq)
        for stage, ms in (("render", render), ("render + kinect noise", noisy), ("write (mean)", write)):
            print(f"{w}x{h:<5} {stage:>22} {ms:10.2f} {1000.0 / ms:8.1f}")


if __name__ == "__main__":
    main()
