"""Over-segmentation bench: batch QPOS (both merge rules), Felzenszwalb and supervoxels on a synthetic
room mesh of about 100k vertices and on a Kinect-noise voxel map, with their quality
(USE, OSE) against the instance ground truth, and incremental QPOS per key-frame as the
pipeline calls it (`update_map`: reading the changed surface from the map included): after
each of the voxel map's integrated frames, and on a 300-frame walk that integrates every
frame with key-frames every 10th.
With `--cadence`, also how incremental QPOS compares with batch QPOS on the final map
when it updates every frame, every 5th or every 10th (every frame integrated; a few
minutes): segments, the largest segment, and USE and OSE as ratios to batch.
With `--rooms`, incremental against batch QPOS on the final maps of 30 rooms (the ten the
incremental form was tuned on, and twenty more): single rooms move by up to a few points
of USE with the order in which equal edge weights merge, so only means say much.

    python benches/qpos.py [--cadence] [--rooms]      (after `maturin develop --release`)
"""

from __future__ import annotations

import argparse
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


def surface_truth(vmap, seq):
    """The map's surface and, per surface voxel, the instance and class of the nearest
    ground-truth vertex."""
    s = vmap.surface(min_weight=2.0)
    mesh = seq.scene.gt_mesh()
    _, idx = cKDTree(mesh["vertices"]).query(s["centers"])
    truth = mesh["instances"][idx].astype(np.uint32)
    classes = nyu40_to_scannet20(mesh["labels"][idx]).astype(np.uint32)
    return s, truth, classes


CADENCES = (1, 5, 10)
CADENCE_SEQUENCES = ((7, None, 200), (3, None, 200), (11, "living", 121), (5, "office", 200))


def cadence() -> None:
    """Incremental QPOS updated every k-th frame (and on the last) against batch QPOS on the
    final map: segments, the largest segment's size, and USE and OSE as ratios to batch
    (1.00: as good as batch)."""
    print(f"\nincremental / batch QPOS on the final map, by update cadence ({', '.join(map(str, CADENCES))} frames)")
    head = f"{'sequence':22s} {'batch: segs':>11s} {'max':>4s} {'USE%':>6s} {'OSE%':>6s}"
    print(head + "".join(f" | every {k:2d}: {'segs':>5s} {'max':>4s} {'USE':>5s} {'OSE':>5s}" for k in CADENCES))
    for seed, kind, frames in CADENCE_SEQUENCES:
        kw = {} if kind is None else {"kind": kind}
        seq = SyntheticSequence(seed=seed, frames=frames, width=320, height=240, sensor="kinect", **kw)
        vmap = _core.VoxelMap()
        runs = {k: _core.IncrementalQpos() for k in CADENCES}
        read_up_to = dict.fromkeys(CADENCES, 0)  # the map revision each run has followed
        for i in range(len(seq)):
            fr = seq[i]
            vmap.integrate(fr.depth, fr.intrinsics, fr.pose, fr.color)
            for k, run in runs.items():
                if i % k == 0 or i == len(seq) - 1:
                    run.update_map(vmap, read_up_to[k], min_weight=2.0)
                    read_up_to[k] = vmap.revision
        s, truth, classes = surface_truth(vmap, seq)
        batch_seg = _core.qpos_voxels(s["voxels"], s["centers"], s["normals"])
        batch = _core.segmentation_metrics(batch_seg, truth, classes)
        order = np.lexsort(s["voxels"].T[::-1])
        name = f"seed {seed} {kind or 'default'}"
        line = f"{name:22s} {batch['segments']:11d} {largest(batch_seg):4d}"
        line += f" {100 * batch['use']:6.1f} {100 * batch['ose']:6.2f}"
        for k in CADENCES:
            _, seg = runs[k].assignments()
            m = _core.segmentation_metrics(seg, truth[order], classes[order])
            line += f" | {'':9s} {m['segments']:5d} {largest(seg):4d}"
            line += f" {m['use'] / batch['use']:5.2f} {m['ose'] / batch['ose']:5.2f}"
        print(line)


# The rooms incremental QPOS was tuned on (the tests' living rooms and one of each other
# kind), and twenty it was not: seeds 31-50, the five kinds in turn.
TUNED_ROOMS = tuple((s, "living") for s in (11, 12, 13, 14, 21, 22)) + (
    (23, "bedroom"),
    (24, "kitchen"),
    (25, "office"),
    (26, "bathroom"),
)
KINDS = ("living", "bedroom", "kitchen", "office", "bathroom")
HELD_OUT_ROOMS = tuple((s, KINDS[(s - 31) % 5]) for s in range(31, 51))


def rooms() -> None:
    """Incremental QPOS (updated on every 4th of 121 frames, as the tests map a room)
    against batch QPOS (defaults) on each final map: USE and OSE, their means over the
    rooms, and the median of the per-room ratios."""
    print("\nincremental against batch QPOS on the final map (121 frames at 320x240, update on every 4th)")
    print(f"{'room':14s} {'inc USE%':>8s} {'OSE%':>6s} | {'batch USE%':>10s} {'OSE%':>6s}")
    for name, group in (("tuned on", TUNED_ROOMS), ("held out", HELD_OUT_ROOMS)):
        res = []
        for seed, kind in group:
            seq = SyntheticSequence(seed=seed, frames=121, width=320, height=240, sensor="kinect", kind=kind)
            vmap, inc = _core.VoxelMap(), _core.IncrementalQpos()
            for i in range(0, len(seq), 4):
                fr = seq[i]
                rev = vmap.revision
                vmap.integrate(fr.depth, fr.intrinsics, fr.pose, fr.color)
                inc.update_map(vmap, rev, min_weight=2.0)
            s, truth, classes = surface_truth(vmap, seq)
            order = np.lexsort(s["voxels"].T[::-1])
            _, seg = inc.assignments()
            mi = _core.segmentation_metrics(seg, truth[order], classes[order])
            mb = _core.segmentation_metrics(_core.qpos_voxels(s["voxels"], s["centers"], s["normals"]), truth, classes)
            res.append([mi["use"], mi["ose"], mb["use"], mb["ose"]])
            print(
                f"{kind + ' ' + str(seed):14s} {100 * mi['use']:8.1f} {100 * mi['ose']:6.2f} | "
                f"{100 * mb['use']:10.1f} {100 * mb['ose']:6.2f}"
            )
        r = 100 * np.array(res)
        mean = r.mean(axis=0)
        ratio = np.median(r[:, :2] / r[:, 2:], axis=0)
        print(
            f"{name} ({len(r)} rooms): mean incremental {mean[0]:.1f} / {mean[1]:.2f}, batch {mean[2]:.1f} / "
            f"{mean[3]:.2f}; ratio of the means USE {mean[0] / mean[2]:.3f} OSE {mean[1] / mean[3]:.3f}, "
            f"median per-room ratio USE {ratio[0]:.3f} OSE {ratio[1]:.3f}"
        )


def largest(segments: np.ndarray) -> int:
    """Elements of the largest segment."""
    return int(np.unique(segments, return_counts=True)[1].max())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--cadence", action="store_true", help="also compare incremental with batch QPOS by update cadence"
    )
    parser.add_argument(
        "--rooms", action="store_true", help="also compare incremental with batch QPOS over 30 rooms (a minute)"
    )
    args = parser.parse_args()
    header = f"{'':34s} {'ms':>8s} {'segs':>7s} {'mean':>6s} {'std':>6s} {'USE%':>6s} {'OSE%':>6s}"
    gt = _core.SyntheticScene(3, "office", False).gt_mesh(0.04)
    v, f = gt["vertices"], gt["faces"]
    truth, classes = gt["instances"].astype(np.uint32), nyu40_to_scannet20(gt["labels"]).astype(np.uint32)
    print(f"GT mesh: {len(v)} vertices (graph construction included in the times)")
    print(header)
    for rule in ("global", "local"):
        seg, ms = timed(lambda rule=rule: _core.qpos_mesh(v, f, merge_rule=rule))
        row(f"QPOS {rule}", ms, _core.segmentation_metrics(seg, truth, classes))
    seg, ms = timed(lambda: _core.qpos_mesh(v, f, colors=gt["colors"]))
    row("QPOS global, with colours", ms, _core.segmentation_metrics(seg, truth, classes))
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
    s, truth, classes = surface_truth(vmap, seq)
    voxels = (s["voxels"], s["centers"], s["normals"])
    print(
        f"\nvoxel map (Kinect noise; 31 of 121 frames integrated, QPOS updated after each): "
        f"{len(s['voxels'])} surface voxels"
    )
    print(header)
    for rule in ("global", "local"):
        seg, ms = timed(lambda rule=rule: _core.qpos_voxels(*voxels, merge_rule=rule))
        row(f"QPOS {rule}", ms, _core.segmentation_metrics(seg, truth, classes))
    seg, ms = timed(lambda: _core.qpos_voxels(*voxels, colors=s["colors"]))
    row("QPOS global, with colours", ms, _core.segmentation_metrics(seg, truth, classes))
    seg, ms = timed(lambda: _core.felzenszwalb_voxels(*voxels, k=1e-4, min_size=15))
    row("Felzenszwalb k=1e-4 min 15", ms, _core.segmentation_metrics(seg, truth, classes))
    count = int(_core.qpos_voxels(*voxels).max()) + 1
    seg, ms = timed(lambda: _core.supervoxel_voxels(*voxels, count))
    row("supervoxels (Lin et al.), same count", ms, _core.segmentation_metrics(seg, truth, classes))
    vox, seg = inc.assignments()
    order = np.lexsort(s["voxels"].T[::-1])
    row(
        "QPOS incremental (update_map)",
        statistics.median(per_frame) * 1000.0,
        _core.segmentation_metrics(seg, truth[order], classes[order]),
    )
    in_sequence()
    if args.cadence:
        cadence()
    if args.rooms:
        rooms()


def in_sequence(seed: int = 7, frames: int = 300, key_every: int = 10) -> None:
    """Incremental QPOS as the pipeline runs it: every frame integrated, `update_map` (the
    changed region's surface read from the map, then the update) on every `key_every`-th. The caches
    then hold the integration's frames, not QPOS's state, unlike the criterion bench's
    repeated runs of one key-frame."""
    seq = SyntheticSequence(seed=seed, frames=frames, width=320, height=240, sensor="kinect")
    vmap, inc, per_key, since = _core.VoxelMap(), _core.IncrementalQpos(), [], 0
    for i in range(len(seq)):
        fr = seq[i]
        vmap.integrate(fr.depth, fr.intrinsics, fr.pose, fr.color)
        if i % key_every == 0:
            t = time.perf_counter()
            inc.update_map(vmap, since, min_weight=2.0)
            per_key.append((time.perf_counter() - t) * 1000.0)
            since = vmap.revision
    later = per_key[len(per_key) // 2 :]
    print(
        f"\nincremental QPOS in sequence (seed {seed}, {frames} frames, all integrated, update_map on every "
        f"{key_every}th; {inc.segment_count} segments at the end): median {statistics.median(per_key):.1f} ms per "
        f"key-frame, {statistics.median(later):.1f} over the second half (the room mapped), "
        f"{sum(per_key) / frames:.2f} ms per frame on average"
    )


if __name__ == "__main__":
    main()
