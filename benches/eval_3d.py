"""3D scores on held-out synthetic scenes: Bayesian fusion alone against SegConvNet on
top, with the shipped (or given) models, over the ground-truth vertices each walk saw;
and 2D scores against the frames' labels: the LPN's on the key-frames, and the map's
label image of every frame.

    python benches/eval_3d.py [--seeds 1000..1004] [--frames 240] [--segconv M.onnx]
"""

from __future__ import annotations

import argparse

import numpy as np

from semlaps.classes import CLASS_NAMES, nyu40_to_scannet20
from semlaps.evaluation import FrameLabelScores, confusion_matrix, scores
from semlaps.pipeline import Mapper, MapperConfig, labels_at
from semlaps.synthetic import SyntheticSequence


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="1000..1004")
    parser.add_argument("--frames", type=int, default=240)
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--segconv", default=None, help="SegConvNet ONNX (default: the shipped one)")
    parser.add_argument("--lpn", default=None, help="LPN ONNX (default: the shipped one)")
    parser.add_argument("--key-every", type=int, default=10)
    args = parser.parse_args()
    lo, _, hi = args.seeds.partition("..")
    seeds = range(int(lo), int(hi or lo) + 1)
    w, h = (int(x) for x in args.size.split("x"))
    cm = {"fusion": 0, "segconv": 0}
    frames2d = FrameLabelScores()
    print(f"{'seed':>6s} {'kind':10s} {'fusion':>7s} {'segconv':>8s} {'2D LPN':>7s} {'2D map':>7s}")
    for seed in seeds:
        seq = SyntheticSequence(seed=seed, frames=args.frames, width=w, height=h, sensor="kinect")
        cfg = MapperConfig(key_every=args.key_every, lpn_model=args.lpn, segconv_model=args.segconv)
        mapper = Mapper(cfg)
        scene2d = FrameLabelScores()
        for i in range(len(seq)):
            f = seq[i]
            scene2d.add(f, mapper.step(f))
        frames2d.map += scene2d.map
        frames2d.labeller += scene2d.labeller
        refined = mapper.refine()
        gt = seq.scene.gt_mesh()
        seen = seq.visible_vertices(gt["vertices"], every=5)
        points = np.ascontiguousarray(gt["vertices"][seen], np.float32)
        truth = nyu40_to_scannet20(gt["labels"][seen])
        fused = mapper.map.transfer_labels(points, radius=0.05)["labels"].astype(np.int64)
        ref = labels_at(refined.centers, refined.voxel_labels.astype(np.int64), points, 0.05, fallback=fused)
        row = {}
        for name, pred in (("fusion", fused), ("segconv", ref)):
            c = confusion_matrix(truth, pred)
            cm[name] = cm[name] + c
            row[name] = scores(c).miou
        lpn2d, map2d = scores(scene2d.labeller).miou, scores(scene2d.map).miou
        print(
            f"{seed:6d} {seq.scene.kind:10s} {100 * row['fusion']:7.1f} {100 * row['segconv']:8.1f}"
            f" {100 * lpn2d:7.1f} {100 * map2d:7.1f}"
        )
    total = {name: scores(c) for name, c in cm.items()}
    lpn2d, map2d = scores(frames2d.labeller).miou, scores(frames2d.map).miou
    print(
        f"{'all':>6s} {'':10s} {100 * total['fusion'].miou:7.1f} {100 * total['segconv'].miou:8.1f}"
        f" {100 * lpn2d:7.1f} {100 * map2d:7.1f}   (mIoU)"
    )
    print(f"{'':>6s} {'':10s} {100 * total['fusion'].macc:7.1f} {100 * total['segconv'].macc:8.1f}   (mAcc)")
    print("per class IoU (fusion -> segconv):")
    for c in np.flatnonzero(total["fusion"].present):
        print(f"  {CLASS_NAMES[c]:15s} {100 * total['fusion'].iou[c]:5.1f} -> {100 * total['segconv'].iou[c]:5.1f}")


if __name__ == "__main__":
    main()
