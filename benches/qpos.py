"""Over-segmentation bench: batch QPOS (both merge rules), Felzenszwalb and supervoxels on a synthetic
room mesh of about 100k vertices and on a Kinect-noise voxel map, with their quality
(USE, OSE) against the instance ground truth, and incremental QPOS per key-frame as the
pipeline calls it (`update_map`: reading the changed surface from the map included).

    python benches/qpos.py            (after `maturin develop --release`)
"""

from __future__ import annotations

import statistics
import time

import numpy as np
from scipy.spatial import cKDTree

from semlaps import _core
from semlaps.classes import nyu40_to_scannet20
from semlaps.synthetic import SyntheticSequence


def timed(fn, repeats: int = 5):
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return out, statistics.median(times) * 1000.0


def row(name: str, ms: float, m: dict) -> None:
    print(
        f"{name:34s} {ms:8.1f} {m['segments']:7d} {m['mean_size']:6.1f} {m['std_size']:6.1f} "
        f"{100 * m['use']:6.1f} {100 * m['ose']:6.2f}"
    )


def main() -> None:
    header = f"{'':34s} {'ms':>8s} {'segs':>7s} {'mean':>6s} {'std':>6s} {'USE%':>6s} {'OSE%':>6s}"
    gt = _core.SyntheticScene(3, "office", False).gt_mesh(0.04)
    v, f = gt["vertices"], gt["faces"]
    truth, classes = gt["instances"].astype(np.uint32), nyu40_to_scannet20(gt["labels"]).astype(np.uint32)
    print(f"GT mesh: {len(v)} vertices (graph construction included in the times)")
    print(header)
    for rule in ("global", "local"):
        seg, ms = timed(lambda rule=rule: _core.qpos_mesh(v, f, merge_rule=rule))
        row(f"QPOS {rule}", ms, _core.segmentation_metrics(seg, truth, classes))
    seg, ms = timed(lambda: _core.felzenszwalb_mesh(v, f, k=0.01, min_size=30))
    row("Felzenszwalb k=0.01 min 30", ms, _core.segmentation_metrics(seg, truth, classes))
    count = int(_core.qpos_mesh(v, f).max()) + 1
    seg, ms = timed(lambda: _core.supervoxel_mesh(v, f, count))
    row("supervoxels (Lin et al.), same count", ms, _core.segmentation_metrics(seg, truth, classes))

    seq = SyntheticSequence(seed=11, frames=121, width=320, height=240, sensor="kinect", kind="living")
    vmap, inc, per_frame = _core.VoxelMap(), _core.IncrementalQpos(), []
    for i in range(0, len(seq), 4):
        fr = seq[i]
        rev = vmap.revision
        vmap.integrate(fr.depth, fr.intrinsics, fr.pose, fr.color)
        # The pipeline's call: the changed surface read from the map, then the update.
        t = time.perf_counter()
        inc.update_map(vmap, rev, min_weight=2.0)
        per_frame.append(time.perf_counter() - t)
    s = vmap.surface(min_weight=2.0)
    mesh = seq.scene.gt_mesh()
    _, idx = cKDTree(mesh["vertices"]).query(s["centers"])
    truth = mesh["instances"][idx].astype(np.uint32)
    classes = nyu40_to_scannet20(mesh["labels"][idx]).astype(np.uint32)
    args = (s["voxels"], s["centers"], s["normals"])
    print(f"\nvoxel map (Kinect noise, 31 key-frames): {len(s['voxels'])} surface voxels")
    print(header)
    for rule in ("global", "local"):
        seg, ms = timed(lambda rule=rule: _core.qpos_voxels(*args, merge_rule=rule))
        row(f"QPOS {rule}", ms, _core.segmentation_metrics(seg, truth, classes))
    seg, ms = timed(lambda: _core.felzenszwalb_voxels(*args, k=1e-4, min_size=15))
    row("Felzenszwalb k=1e-4 min 15", ms, _core.segmentation_metrics(seg, truth, classes))
    count = int(_core.qpos_voxels(*args).max()) + 1
    seg, ms = timed(lambda: _core.supervoxel_voxels(*args, count))
    row("supervoxels (Lin et al.), same count", ms, _core.segmentation_metrics(seg, truth, classes))
    vox, seg = inc.assignments()
    order = np.lexsort(s["voxels"].T[::-1])
    row(
        "QPOS incremental (update_map)",
        statistics.median(per_frame) * 1000.0,
        _core.segmentation_metrics(seg, truth[order], classes[order]),
    )


if __name__ == "__main__":
    main()
