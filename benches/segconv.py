"""SegConvNet speed with onnxruntime: a full run over a room-size map's segments, and
exact incremental updates after 5 and 50 segments changed (ms per update, and how many
segments each layer re-ran), plus a full run at 2000 segments. Also the cost of the
segment table itself (`IncrementalQpos.table`) and of the weight-net's inputs, which
the runtime computes natively (`_core.segconv_kernel_inputs`).

    python benches/segconv.py [--model M.onnx] [--frames 300] [--threads N]
    (after `maturin develop --release`)
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from semlaps import _core
from semlaps.pipeline import Mapper, MapperConfig
from semlaps.runtime.segconv import IncrementalSegConv, SegConvRuntime
from semlaps.segments import map_segments
from semlaps.synthetic import SyntheticSequence


def median_ms(f, repeats: int = 7) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        times.append(1000 * (time.perf_counter() - t))
    return float(np.median(times))


def tiled(inputs: dict[str, np.ndarray], count: int) -> dict[str, np.ndarray]:
    """`count` segments: copies of the room side by side (10 m apart), neighbours offset."""
    s = len(inputs["features"])
    copies = -(-count // s)
    out = {}
    for name, a in inputs.items():
        parts = []
        for c in range(copies):
            b = a.copy()
            if name == "centres":
                b[:, 0] += 10.0 * c
            if name == "neighbours":
                b += c * s
            parts.append(b)
        out[name] = np.concatenate(parts)[:count] if name != "neighbours" else np.concatenate(parts)
    out["neighbours"] = out["neighbours"][:count]
    if (out["neighbours"] >= count).any():  # the last copy is cut: keep it closed
        out["neighbours"] = np.where(out["neighbours"] >= count, np.arange(count)[:, None], out["neighbours"])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default=None, help="SegConvNet ONNX (default: the shipped one)")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    rt = SegConvRuntime(args.model, threads=args.threads)
    seq = SyntheticSequence(seed=7, frames=args.frames, width=320, height=240, sensor="kinect")
    mapper = Mapper(MapperConfig(segconv=False, oracle_labels=True, frame_labels=False))
    for i in range(len(seq)):
        mapper.step(seq[i])
    seg = map_segments(mapper.map, mapper.segments, rt.k)
    x, s = seg.inputs, len(seg.ids)
    print(f"room map: {s} segments, {len(seg.voxels)} voxels, K = {rt.k}")
    table_ms = median_ms(lambda: mapper.segments.table(mapper.map, rt.k))
    print(f"segment table (IncrementalQpos.table):  {table_ms:7.1f} ms")
    geometry = [np.ascontiguousarray(x[name], np.float32) for name in ("centres", "normals", "covariances")]
    every = np.arange(s, dtype=np.int64)
    flags = (rt.config["view_invariant"], rt.config["directional_variances"])
    kernel_ms = median_ms(lambda: _core.segconv_kernel_inputs(*geometry, x["neighbours"], every, *flags))
    print(f"weight-net inputs, all {s} segments:   {kernel_ms:7.2f} ms")
    print(f"full run, {s} segments:                {median_ms(lambda: rt(x)):7.1f} ms")
    rng = np.random.default_rng(0)
    for changed in (5, 50):
        inc = IncrementalSegConv(rt)
        inc.update(seg.ids, x)
        times, recomputed = [], []
        for _ in range(7):
            y = dict(x, features=x["features"].copy())
            y["features"][rng.choice(s, changed, replace=False), -3:] += 0.01  # new normals in the input
            t = time.perf_counter()
            inc.update(seg.ids, y)
            times.append(1000 * (time.perf_counter() - t))
            recomputed.append(inc.last.recomputed)
            inc.update(seg.ids, x)
        print(f"incremental, {changed:2d} changed:               {np.median(times):7.1f} ms "
              f"(re-ran {int(np.median(recomputed))} of {s} segments in the last layer)")  # fmt: skip
    big = tiled(x, 2000)
    print(f"full run, 2000 segments:               {median_ms(lambda: rt(big)):7.1f} ms")


if __name__ == "__main__":
    main()
