"""Whole-pipeline speed: a synthetic sequence (Kinect noise) mapped with the shipped LPN,
per-stage median ms on key-frames, the key-frame's time without the LPN (integration,
fusion, QPOS and SegConvNet; fusion and QPOS run side by side) and with it, and the
end-to-end frame rate, with the LPN on every frame and on every 10th. The frame's label
image read from the map ("labels", on every frame) is timed on its own and left out of
"no LPN"; the frame rate includes it.

    python benches/pipeline.py [--frames 300] [--sizes 320x240 640x480] [--segconv A.onnx B.onnx] [--lpn-parts]
    (after `maturin develop --release`)

With several SegConvNet models, each runs on the same frames, one after the other.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from semlaps.pipeline import LPN_STAGES, STAGES, Mapper, MapperConfig
from semlaps.synthetic import SyntheticSequence


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--sizes", nargs="+", default=["320x240", "640x480"])
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime threads (default: all)")
    parser.add_argument("--segconv", nargs="+", default=[None], help="SegConvNet ONNX files (default: the shipped one)")
    parser.add_argument(
        "--lpn-parts", action="store_true", help="also print the LPN's encoder, re-projection and decoder (profiled)"
    )
    args = parser.parse_args()
    missing = [m for m in args.segconv if m is not None and not Path(m).is_file()]
    if missing:
        parser.error(f"no such SegConvNet model: {', '.join(missing)}")
    stages = " ".join(f"{s:>9s}" for s in STAGES)
    print(f"{'size':8s} {'key every':>9s} {stages} {'no LPN':>9s} {'key total':>9s} {'fps':>6s}  segconv")
    for size in args.sizes:
        w, h = (int(x) for x in size.split("x"))
        seq = SyntheticSequence(seed=7, frames=args.frames, width=w, height=h, sensor="kinect")
        frames = [seq[i] for i in range(len(seq))]  # rendering is not part of the pipeline
        for key_every, model in ((k, m) for k in (1, 10) for m in args.segconv):
            cfg = MapperConfig(key_every=key_every, threads=args.threads, segconv_model=model)
            mapper = Mapper(dataclasses.replace(cfg, lpn_profile=args.lpn_parts))
            start = time.perf_counter()
            for f in frames:
                mapper.step(f)
            fps = len(frames) / (time.perf_counter() - start)
            keys = [r for r in mapper.timings if r["key_frame"]]
            medians = [np.median([r[s] for r in keys]) for s in STAGES]
            total = np.median([r["total"] for r in keys])
            # The key-frame's time without the LPN: fusion and QPOS overlap, so this is
            # less than the sum of the other stages.
            native = np.median([r["total"] - r["lpn"] - r["labels"] for r in keys])
            cells = " ".join(f"{m:9.1f}" for m in medians)
            name = Path(model).name if model else "shipped"
            print(f"{size:8s} {key_every:9d} {cells} {native:9.1f} {total:9.1f} {fps:6.1f}  {name}")
            work = mapper.work_summary()
            print(
                f"{'':18s} segments per key-frame, median: {work['segments']:.0f} in the map, "
                f"{work['segments_changed']:.0f} changed by QPOS, {work['segconv_rows']:.0f} re-run by SegConvNet"
            )
            if args.lpn_parts:
                mapper.finish_timing()
                parts = ", ".join(f"{s.removeprefix('lpn_')} {np.median([r[s] for r in keys]):.1f}" for s in LPN_STAGES)
                print(f"{'':18s} LPN parts, median ms: {parts}")


if __name__ == "__main__":
    main()
