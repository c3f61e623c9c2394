"""LPN speed on the CPU: the two re-projection warps (torch), and the exported per-frame
step through onnxruntime at 240x320 and 480x640, single-view vs. with two prior views
(LPN-M3), so the cost of re-projection shows as the difference.

    python benches/lpn.py [--checkpoint run/last.pt] [--threads N]

Without a checkpoint a randomly initialised MobileNetV3-Small LPN is timed (the speed
does not depend on the weights).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from semlaps.models import LPN, LPNConfig
from semlaps.models.export import export_onnx
from semlaps.models.lpn import STRIDES
from semlaps.models.warp import WARPS, level_depth, level_intrinsics
from semlaps.runtime import LPNRuntime
from semlaps.synthetic import SyntheticSequence
from semlaps.train.lpn import load_model


def median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1000.0


def bench_warps(size: tuple[int, int], frames, repeats: int) -> None:
    """Both warps over the three latent levels (32/64/128 channels) for two prior views."""
    h, w = size
    k = torch.from_numpy(frames[0].intrinsics).float()[None].repeat(2, 1, 1)
    depth = [torch.from_numpy(f.depth)[None, None] for f in frames]
    pose = [torch.from_numpy(f.pose).float()[None] for f in frames]
    ref_d, src_d = depth[0].repeat(2, 1, 1, 1), torch.cat(depth[1:3])
    ref_p, src_p = pose[0].repeat(2, 1, 1), torch.cat(pose[1:3])
    feats = [torch.randn(2, c, h // s, w // s) for c, s in zip((32, 64, 128), STRIDES, strict=True)]
    for name, warp in WARPS.items():

        def run(warp=warp):
            with torch.no_grad():
                for f, s in zip(feats, STRIDES, strict=True):
                    warp(f, level_depth(src_d, s), level_depth(ref_d, s), level_intrinsics(k, s), ref_p, src_p)

        print(f"  warp {name:9s} 2 views x 3 levels   {median_ms(run, repeats):7.1f} ms (torch)")


def bench_runtime(model: LPN, size: tuple[int, int], frames, repeats: int, threads: int | None) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        single = LPN(LPNConfig.from_dict({**model.config.to_dict(), "fusion": "none"})).eval()
        single.load_state_dict(model.state_dict(), strict=False)
        for label, m, views in (("single view (encoder+decoder)", single, 1), ("LPN-M3 (2 prior views)", model, 3)):
            for warp in ("backward", "splat") if views > 1 else ("backward",):
                if views > 1:
                    m = LPN(LPNConfig.from_dict({**model.config.to_dict(), "warp": warp})).eval()
                    m.load_state_dict(model.state_dict())
                path = export_onnx(m, Path(tmp) / f"{label[:6]}-{warp}.onnx", size, slots=2)
                rt = LPNRuntime(path, views=views, key_every=1, threads=threads)
                for f in frames[:3]:
                    rt(f)
                ms = [rt(frames[3 + i % (len(frames) - 3)]).ms for i in range(repeats)]
                name = label if views == 1 else f"{label}, {warp}"
                print(f"  onnxruntime {name:40s} {statistics.median(ms):7.1f} ms per frame")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads (default: all)")
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    model = load_model(Path(args.checkpoint)) if args.checkpoint else LPN(LPNConfig(backbone="small")).eval()
    print(f"model: {model.config.name}, torch threads {torch.get_num_threads()}")
    for h, w in ((240, 320), (480, 640)):
        seq = SyntheticSequence(seed=2, frames=200, width=w, height=h, sensor="kinect")
        frames = [seq[i] for i in range(0, 200, 20)]
        print(f"{w}x{h}:")
        bench_warps((h, w), frames, args.repeats)
        bench_runtime(model, (h, w), frames, args.repeats, args.threads)


if __name__ == "__main__":
    main()
