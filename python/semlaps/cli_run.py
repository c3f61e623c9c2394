"""`semlaps run` (map a sequence) and `semlaps eval` (score a run against a labelled mesh)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from .cli_common import CliError
from .datasets import LAYOUTS, DatasetError, open_dataset
from .pipeline import STAGES, MapperConfig


def _config(args: argparse.Namespace) -> MapperConfig:
    try:
        cfg = MapperConfig.load(args.config) if args.config else MapperConfig()
        overrides = {}
        for item in args.set or []:
            key, sep, value = item.partition("=")
            if not sep:
                raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
            overrides[key] = _parse_value(value)
        if args.oracle_labels:
            overrides["oracle_labels"] = True
        if args.model:
            overrides["lpn_model"] = args.model
        if args.key_every is not None:
            overrides["key_every"] = args.key_every
        return cfg.updated(overrides, "--set")
    except ValueError as e:
        raise CliError(str(e)) from e


def _parse_value(text: str) -> Any:
    import yaml

    return yaml.safe_load(text)


def cmd_run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .pipeline import Mapper, run
    from .runtime import ModelError

    cfg = _config(args)
    try:
        dataset = open_dataset(args.data, args.dataloader)
        mapper = Mapper(cfg)
    except (DatasetError, ModelError, ValueError) as e:
        raise CliError(str(e)) from e
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / ".semlaps-write-test").write_bytes(b"")
        (out / ".semlaps-write-test").unlink()
    except OSError as e:
        raise CliError(f"output folder {out} is not writable: {e.strerror}") from e
    total = len(dataset) if args.frames is None else min(args.frames, len(dataset))
    try:
        with tqdm(total=total, desc=f"mapping {dataset.name}", unit="frame") as bar:
            folder, summary = run(dataset, mapper, out, args.frames, args.save_labels, progress=bar.update)
    except (ModelError, DatasetError, ValueError) as e:
        raise CliError(str(e)) from e
    print(f"{summary['frames']} frames ({summary['key_frames']} key-frames, labels: {summary['labeller']})")
    print(f"map: {summary['blocks']} blocks, {summary['triangles']} triangles, {summary['segments']} segments")
    print(timing_table(summary["timing"]))
    print(f"outputs in {folder} (also {out / 'latest'}): mesh.ply, mesh_rgb.ply, map.semlaps, timing.csv")
    return 0


def timing_table(timing: dict[str, dict[str, float]]) -> str:
    lines = [f"{'stage':12s} {'median ms':>10s} {'p90 ms':>8s}   (key-frames)"]
    for stage in (*STAGES, "total"):
        t = timing.get(f"key:{stage}")
        if t:
            lines.append(f"{stage:12s} {t['median_ms']:10.1f} {t['p90_ms']:8.1f}")
    every = timing.get("all:total")
    if every:
        hz = 1000.0 / every["median_ms"] if every["median_ms"] > 0 else float("inf")
        lines.append(f"{'all frames':12s} {every['median_ms']:10.1f} {every['p90_ms']:8.1f}   ({hz:.1f} Hz median)")
    return "\n".join(lines)


def cmd_eval(args: argparse.Namespace) -> int:
    from . import _core
    from .classes import CLASS_NAMES
    from .mapping import evaluate_on_mesh
    from .segmentation import MeshError, read_mesh

    run_dir = Path(args.run)
    map_path = run_dir / "map.semlaps"
    if not map_path.is_file():
        raise CliError(f"{run_dir}: not a run folder (no map.semlaps)")
    try:
        vmap = _core.VoxelMap.load(map_path)
        mesh = read_mesh(args.gt_mesh)
    except (MeshError, ValueError, OSError) as e:
        raise CliError(str(e)) from e
    if "labels" not in mesh:
        raise CliError(f"{args.gt_mesh}: the mesh has no per-vertex 'label' property")
    mask = None
    if args.observed_only:
        t = vmap.transfer_labels(np.ascontiguousarray(mesh["vertices"], np.float32), radius=args.radius)
        mask = t["labels"] > 0
    result, coverage = evaluate_on_mesh(vmap, mesh["vertices"], mesh["labels"], radius=args.radius, mask=mask)
    if args.json:
        print(json.dumps({"miou": result.miou, "macc": result.macc, "coverage": coverage, **_per_class(result)}))
        return 0
    print(f"{'class':15s} {'IoU':>6s} {'Acc':>6s}")
    for c in range(1, len(CLASS_NAMES)):
        if result.present[c]:
            print(f"{CLASS_NAMES[c]:15s} {100 * result.iou[c]:6.1f} {100 * result.accuracy[c]:6.1f}")
    scope = "the vertices the map labelled" if args.observed_only else "all vertices"
    share = f"{100 * coverage:.0f} % of the mesh"
    print(f"mIoU {100 * result.miou:.1f}  mAcc {100 * result.macc:.1f}  over {scope} ({share})")
    return 0


def _per_class(result) -> dict[str, Any]:
    return {"per_class": result.per_class()}


def add_parsers(sub: Any) -> None:
    fields = ", ".join(f.name for f in dataclasses.fields(MapperConfig))
    p = sub.add_parser(
        "run",
        help="map an RGB-D sequence into a labelled 3D map",
        description="Integrates every frame into the voxel map; on key-frames labels the frame with "
        "the LPN, fuses it and updates the segments. Writes OUT/<timestamp>/ (and OUT/latest): "
        "mesh.ply (class colours + label), mesh_rgb.ply, map.semlaps, segments.npz, timing.csv, "
        "config.yaml, summary.json; prints the per-stage timing.",
    )
    p.add_argument("data", help="sequence folder or synthetic spec (layout detected)")
    p.add_argument("--out", default="semlaps-runs", help="output folder (default ./semlaps-runs)")
    p.add_argument("--dataloader", choices=[k for k in LAYOUTS], default=None, help="layout (default: detected)")
    p.add_argument("-n", "--frames", type=int, default=None, help="map only the first N frames")
    p.add_argument("--config", default=None, help="YAML file with settings")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help=f"override a setting ({fields})")
    p.add_argument("--key-every", type=int, default=None, help="frames between key-frames (default 10)")
    p.add_argument("--model", default=None, help="LPN ONNX file (default: the shipped demo model)")
    p.add_argument("--oracle-labels", action="store_true", help="fuse the dataset's own labels instead of the LPN")
    p.add_argument("--save-labels", action="store_true", help="also write the 2D label image of each key-frame")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "eval",
        help="score a run's map against a labelled ground-truth mesh",
        description="Transfers the map's labels to the vertices of a ScanNet-style *_vh_clean_2.labels.ply "
        "(NYU40 'label' per vertex; the generator writes the same) by the nearest labelled voxel, and "
        "prints per-class IoU and accuracy with mIoU and mAcc (ScanNet's class order).",
    )
    p.add_argument("run", help="a run folder (e.g. OUT/latest)")
    p.add_argument("gt_mesh", help="ground-truth mesh .ply with a per-vertex label")
    p.add_argument("--radius", type=float, default=0.05, help="label transfer radius in metres (default 0.05)")
    p.add_argument("--observed-only", action="store_true", help="score only vertices the map has a label for")
    p.add_argument("--json", action="store_true", help="print one JSON object (miou, macc, per_class)")
    p.set_defaults(func=cmd_eval)
