"""Voxel-map integration speed: semlaps against Open3D's CPU VoxelBlockGrid.

Both integrate the same recorded synthetic frames (640x480, Kinect-like depth) at the
same voxel size and truncation (4 voxels), 8^3-voxel blocks, colour on. Each system runs
in its own process so its peak memory (max RSS) is its own, in rounds that alternate
which runs first. Prints median milliseconds per frame of every run, the ratio of each
round and their median, plus semlaps' fusion and changed-surface extraction times.

    pip install open3d-cpu   # bench only; needs Debian's libusb-1.0-0
    python benches/voxel_map.py [--frames 60] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def record(out: Path, frames: int) -> None:
    from semlaps.synthetic import SyntheticSequence

    seq = SyntheticSequence(seed=3, frames=frames * 4, width=640, height=480, sensor="kinect")
    depth, color, poses = [], [], []
    for i in range(0, len(seq), 4):
        f = seq.render(i)
        depth.append(f.depth_mm)
        color.append(f.color)
        poses.append(f.pose)
    np.savez(out, depth=np.stack(depth), color=np.stack(color), poses=np.stack(poses), k=seq.intrinsics)


def run_semlaps(data: dict, voxel_size: float) -> dict:
    from semlaps import _core

    vmap = _core.VoxelMap(voxel_size=voxel_size, truncation_voxels=4.0, max_depth=8.0)
    times, fuse, fuse_hinted, surface = [], [], [], []
    probs = np.random.default_rng(0).dirichlet(np.ones(21), size=(240, 320)).astype(np.float32)
    for i, (d_mm, c, pose) in enumerate(zip(data["depth"], data["color"], data["poses"], strict=True)):
        d = d_mm.astype(np.float32) / 1000.0
        before = vmap.revision
        t = time.perf_counter()
        up = vmap.integrate(d, data["k"], pose, c)
        times.append(time.perf_counter() - t)
        t = time.perf_counter()
        vmap.surface(since=before)
        surface.append(time.perf_counter() - t)
        # Fusion finding the blocks in view itself, and told them (the blocks integration
        # changed, as the pipeline does), in alternating order.
        for hinted in (True, False) if i % 2 == 0 else (False, True):
            t = time.perf_counter()
            vmap.fuse(probs, d, data["k"], pose, blocks=up["blocks"] if hinted else None)
            (fuse_hinted if hinted else fuse).append(time.perf_counter() - t)
    return {"integrate": times, "fuse": fuse, "fuse_hinted": fuse_hinted, "surface": surface,
            "blocks": vmap.block_count}  # fmt: skip


def run_open3d(data: dict, voxel_size: float) -> dict:
    import open3d as o3d
    import open3d.core as o3c

    device = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=voxel_size,
        block_resolution=8,
        block_count=200_000,
        device=device,
    )
    k = o3c.Tensor(data["k"], o3c.float64)
    times = []
    for d_mm, c, pose in zip(data["depth"], data["color"], data["poses"], strict=True):
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d_mm)))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(c)))
        extrinsic = o3c.Tensor(np.linalg.inv(pose), o3c.float64)
        t = time.perf_counter()
        coords = vbg.compute_unique_block_coordinates(depth, k, extrinsic, 1000.0, 8.0, 4.0)
        vbg.integrate(coords, depth, color, k, extrinsic, 1000.0, 8.0, 4.0)
        times.append(time.perf_counter() - t)
    return {"integrate": times, "blocks": int(vbg.hashmap().size())}


def child(system: str, data_path: str, voxel_size: float) -> None:
    data = dict(np.load(data_path))
    out = (run_semlaps if system == "semlaps" else run_open3d)(data, voxel_size)
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(out))


def median_ms(xs: list[float], skip: int = 3) -> float:
    return statistics.median(xs[skip:]) * 1000.0


def run_child(system: str, data_path: Path, voxel_size: float) -> dict | str:
    """One system's run in its own process: its results, or the last line of its error."""
    cmd = [sys.executable, __file__, "--child", system, str(data_path), str(voxel_size)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        return r.stderr.strip().splitlines()[-1]
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument(
        "--rounds", type=int, default=3, help="runs of each system, alternating, for the ratio's median (default 3)"
    )
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child[0], args.child[1], float(args.child[2]))
        return
    with tempfile.TemporaryDirectory() as tmp:
        data_path = Path(tmp) / "frames.npz"
        record(data_path, args.frames)
        print(f"{args.frames} frames 640x480, Kinect-like depth, truncation 4 voxels, 8^3 blocks")
        print(f"{'voxel':>6} {'round':>5} {'system':>8} {'ms/frame':>9} {'peak MB':>8} {'blocks':>7}")
        for vs in (0.02, 0.01):
            ratios, fuse, fuse_hinted, surface = [], [], [], []
            for rnd in range(1, args.rounds + 1):
                # The two systems alternate which runs first, so that neither always meets
                # the same moment of a busy machine.
                order = ("semlaps", "open3d") if rnd % 2 else ("open3d", "semlaps")
                results = {}
                for system in order:
                    res = run_child(system, data_path, vs)
                    if isinstance(res, str):
                        print(f"{vs:6.2f} {rnd:5d} {system:>8} failed: {res}")
                        continue
                    results[system] = res
                    print(
                        f"{vs:6.2f} {rnd:5d} {system:>8} {median_ms(res['integrate']):9.2f} "
                        f"{res['peak_rss_mb']:8.0f} {res['blocks']:7d}"
                    )
                if len(results) == 2:
                    o3d_ms, ours_ms = (median_ms(results[k]["integrate"]) for k in ("open3d", "semlaps"))
                    ratios.append(o3d_ms / ours_ms)
                if s := results.get("semlaps"):
                    fuse.append(median_ms(s["fuse"]))
                    fuse_hinted.append(median_ms(s["fuse_hinted"]))
                    surface.append(median_ms(s["surface"]))
            if ratios:
                print(
                    f"{vs:6.2f}  semlaps is {statistics.median(ratios):.2f}x faster than Open3D CPU "
                    f"(median of {len(ratios)} rounds: " + ", ".join(f"{r:.2f}x" for r in ratios) + ")"
                )
            if fuse:
                print(
                    f"{vs:6.2f}  semlaps fuse 320x240x21: {statistics.median(fuse):.2f} ms "
                    f"({statistics.median(fuse_hinted):.2f} ms in the blocks integration changed), "
                    f"changed surface after a frame: {statistics.median(surface):.2f} ms"
                )


if __name__ == "__main__":
    main()
