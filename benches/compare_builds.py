"""Two builds of the native module side by side in one process: integration per frame and
incremental QPOS per key-frame (`update_map`) on the same synthetic walk, the two builds
taking turns at every step (which goes first alternates), so that both see the same
moments of a shared, noisy machine. Prints each build's medians, the median of the
per-step ratios (new / old), and whether the two builds gave the same segments.

Separate runs of one bench on this kind of machine moved by up to 1.5 times within an
hour; the median ratio of interleaved steps moves by about 1.5 % from run to run (a build
against a copy of itself gave 0.99-1.01), so run it a few times and on two seeds before
calling a change of a few per cent.

    cp python/semlaps/_core.abi3.so /tmp/old.so     (the build to compare against)
    ... change the Rust code, then `maturin develop --release` ...
    python benches/compare_builds.py /tmp/old.so    (against the installed build)
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import time
from pathlib import Path
from types import ModuleType

import numpy as np

from semlaps.synthetic import SyntheticSequence


def load(alias: str, path: Path) -> ModuleType:
    """The native module at `path`, imported under `alias` (a dotted name ending in
    `_core`, the name its init function carries) so that two copies can coexist."""
    if not path.is_file():
        raise SystemExit(f"no native module at {path}")
    spec = importlib.util.spec_from_file_location(alias, path)
    if spec is None:
        raise SystemExit(f"{path} is not a native module (expected a _core*.so)")
    try:
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    except ImportError as e:
        raise SystemExit(f"{path} does not load as semlaps' native module: {e}") from None
    return module


def installed() -> Path:
    spec = importlib.util.find_spec("semlaps._core")
    return Path(spec.origin)


def ratio_line(name: str, times: dict[str, list[float]]) -> str:
    old, new = times["old"], times["new"]
    ratios = [n / o for n, o in zip(new, old, strict=True) if o > 0]
    return (
        f"{name:28s} old {statistics.median(old):7.3f} ms   new {statistics.median(new):7.3f} ms   "
        f"new/old {statistics.median(ratios):.3f} (median of {len(ratios)} paired steps)"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("old", type=Path, help="the native module to compare against (a copied _core*.so)")
    p.add_argument("new", type=Path, nargs="?", help="the other build (default: the installed semlaps._core)")
    p.add_argument("--seed", type=int, default=7, help="synthetic scene (default 7, the criterion bench's)")
    p.add_argument("--frames", type=int, default=300, help="frames of the walk (default 300)")
    p.add_argument("--key-every", type=int, default=10, help="frames between QPOS updates (default 10)")
    args = p.parse_args()
    if args.frames < 1 or args.key_every < 1:
        p.error("--frames and --key-every must be at least 1")

    builds = {"old": load("semlaps_old._core", args.old), "new": load("semlaps_new._core", args.new or installed())}
    seq = SyntheticSequence(seed=args.seed, frames=args.frames, width=320, height=240, sensor="kinect")
    # Each build keeps its own map: a map of one build is not an argument the other takes.
    state = {name: (m.VoxelMap(), m.IncrementalQpos()) for name, m in builds.items()}
    since = dict.fromkeys(builds, 0)
    integrate = {name: [] for name in builds}
    update = {name: [] for name in builds}
    differing = 0
    for i in range(len(seq)):
        fr = seq[i]
        order = list(builds) if i % 2 == 0 else list(builds)[::-1]
        for name in order:
            vmap = state[name][0]
            t = time.perf_counter()
            vmap.integrate(fr.depth, fr.intrinsics, fr.pose, fr.color)
            integrate[name].append((time.perf_counter() - t) * 1e3)
        if i % args.key_every:
            continue
        for name in order:
            vmap, qpos = state[name]
            t = time.perf_counter()
            qpos.update_map(vmap, since[name], min_weight=2.0)
            update[name].append((time.perf_counter() - t) * 1e3)
            since[name] = vmap.revision
        (v_old, s_old), (v_new, s_new) = (state[n][1].assignments() for n in ("old", "new"))
        differing += not (np.array_equal(v_old, v_new) and np.array_equal(s_old, s_new))

    print(f"old: {args.old}\nnew: {args.new or installed()}")
    print(f"seed {args.seed}, {args.frames} frames (320x240, Kinect noise), QPOS on every {args.key_every}th")
    print(ratio_line("integrate, per frame", integrate))
    print(ratio_line("update_map, per key-frame", update))
    keys = len(update["old"])
    same = "the same segments after every key-frame" if differing == 0 else f"different segments after {differing}"
    print(f"results: {same} ({keys} key-frames)")


if __name__ == "__main__":
    main()
