"""`semlaps run` (map a sequence) and `semlaps eval` (score a run against a labelled mesh)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from . import recipes
from .cli_common import CliError, add_parallel_arguments
from .datasets import LAYOUTS, DatasetError, open_dataset
from .pipeline import LPN_STAGES, STAGES, MapperConfig


def config_from_args(args: argparse.Namespace, base: MapperConfig | None = None) -> MapperConfig:
    """The MapperConfig from `base` (default: the defaults), then --config, --set and the
    shortcut options."""
    try:
        cfg = base or MapperConfig()
        if args.config:
            config = getattr(args, "loaded_config", None) or recipes.load(args.config, args.command, True)
            cfg = cfg.updated(config.mapper, config.source)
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

    cfg = config_from_args(args)
    if not args.save_labels:
        cfg = dataclasses.replace(cfg, frame_labels=False)  # no one would see them
    try:
        dataset = open_run_dataset(args)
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
    print(timing_table(summary["timing"], summary["work"]))
    print(f"outputs in {folder} (also {out / 'latest'}): mesh.ply, mesh_rgb.ply, map.semlaps, timing.csv")
    return 0


MCAP_OPTIONS = ("color_topic", "depth_topic", "info_topic", "pose_topic", "world_frame", "camera_frame")


def open_run_dataset(args: argparse.Namespace):
    """The dataset of `semlaps run`; the MCAP topic and frame options go to the MCAP reader."""
    chosen = {k: getattr(args, k) for k in MCAP_OPTIONS if getattr(args, k, None)}
    if not chosen:
        return open_dataset(args.data, args.dataloader)
    from .datasets import McapDataset, detect_layout

    if (args.dataloader or detect_layout(args.data)) != "mcap":
        raise DatasetError(f"--{next(iter(chosen)).replace('_', '-')} applies to MCAP logs only")
    return McapDataset(args.data, **chosen)


def timing_table(timing: dict[str, dict[str, float]], work: dict[str, float] | None = None) -> str:
    lines = [f"{'stage':14s} {'median ms':>10s} {'p90 ms':>8s}   (key-frames)"]
    for stage in (*STAGES, "total"):
        rows = [(stage, stage)]
        if stage == "lpn":  # its parts (with lpn_profile) go under it
            rows += [("  " + s.removeprefix("lpn_"), s) for s in LPN_STAGES]
        for label, name in rows:
            t = timing.get(f"key:{name}")
            if t:
                lines.append(f"{label:14s} {t['median_ms']:10.1f} {t['p90_ms']:8.1f}")
    every = timing.get("all:total")
    if every:
        hz = 1000.0 / every["median_ms"] if every["median_ms"] > 0 else float("inf")
        lines.append(f"{'all frames':14s} {every['median_ms']:10.1f} {every['p90_ms']:8.1f}   ({hz:.1f} Hz median)")
    if work and work.get("segments"):
        lines.append(
            f"segments per key-frame (median): {work['segments']:.0f} in the map, {work['segments_changed']:.0f}"
            f" changed by QPOS, {work['segconv_rows']:.0f} re-run by SegConvNet"
        )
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
    refined = None if args.fused else refined_labels(run_dir)
    result, coverage = evaluate_on_mesh(
        vmap, mesh["vertices"], mesh["labels"], radius=args.radius, mask=mask, refined=refined
    )
    if args.json:
        labels = "segconv" if refined is not None else "fusion"
        report = {"miou": result.miou, "macc": result.macc, "coverage": coverage, "labels": labels}
        print(json.dumps({**report, **_per_class(result)}))
        return 0
    print(f"{'class':15s} {'IoU':>6s} {'Acc':>6s}")
    for c in range(1, len(CLASS_NAMES)):
        if result.present[c]:
            print(f"{CLASS_NAMES[c]:15s} {100 * result.iou[c]:6.1f} {100 * result.accuracy[c]:6.1f}")
    scope = "the vertices the map labelled" if args.observed_only else "all vertices"
    share = f"{100 * coverage:.0f} % of the mesh"
    labels = "SegConvNet" if refined is not None else "Bayesian fusion"
    print(f"mIoU {100 * result.miou:.1f}  mAcc {100 * result.macc:.1f}  over {scope} ({share}), {labels} labels")
    return 0


def cmd_eval_scannet(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .runtime import ModelError
    from .scannet_eval import evaluate_split, read_split, table

    if args.key_every is None:
        args.key_every = 20  # the paper's key-frame spacing
    # ... and no key-frames in between, whatever the camera does (unless asked for).
    cfg = config_from_args(args, MapperConfig(key_move_m=0.0, key_turn_deg=0.0))
    try:
        names = read_split(args.split)
        if args.limit:
            names = names[: args.limit]
        out = Path(args.out)
        label_map = Path(args.label_map) if args.label_map else None
        with tqdm(total=len(names), desc="eval-scannet", unit="scene") as bar:

            def done(message: str) -> None:
                bar.update(1)
                bar.write(message)

            results = evaluate_split(Path(args.scans), names, out, cfg, label_map, args.jobs, done, args.ray)
    except (DatasetError, ModelError, ValueError, OSError, RuntimeError) as e:
        raise CliError(str(e)) from e
    print(table(results))
    print(f"{len(names)} scenes; results.json and results.csv in {out} (per-scene matrices in {out / 'scenes'})")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from PIL import Image

    from .classes import colorize
    from .pipeline import read_vertical_axis
    from .render import legend, render
    from .segmentation import MeshError, read_mesh

    run_dir = Path(args.run)
    path = run_dir / ("mesh_rgb.ply" if args.rgb else "mesh.ply") if run_dir.is_dir() else run_dir
    up = args.up or read_vertical_axis(run_dir if run_dir.is_dir() else run_dir.parent) or "z"
    try:
        mesh = read_mesh(path)
    except MeshError as e:
        raise CliError(f"{e} (give a run folder or a .ply mesh)") from e
    labels = mesh.get("labels")
    if args.rgb or labels is None:
        from plyfile import PlyData

        v = PlyData.read(str(path))["vertex"]
        colors = np.stack([v["red"], v["green"], v["blue"]], axis=1)
    else:
        colors = colorize(labels.astype(np.int64))
    try:
        clip = None if args.clip_height <= 0 else args.clip_height
        image = render(mesh["vertices"], mesh["faces"], colors, args.width, args.azimuth, args.elevation, clip, up)
    except ValueError as e:
        raise CliError(f"{path}: {e}") from e
    picture = legend(image, labels.astype(np.int64)) if labels is not None and not args.rgb else None
    out = Path(args.out)
    try:
        (picture if picture is not None else Image.fromarray(image)).save(out)
    except (OSError, ValueError) as e:
        raise CliError(f"cannot write {out}: {e}") from e
    print(f"wrote {out}")
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    try:
        import rerun  # noqa: F401
    except ImportError as e:
        raise CliError("semlaps view needs rerun: install the viz extra, pip install 'semlaps[viz]'") from e
    from .viewer import log_run

    run_dir = Path(args.run)
    if not (run_dir / "mesh.ply").is_file():
        raise CliError(f"{run_dir}: not a run folder (no mesh.ply)")
    try:
        dataset = open_dataset(args.data, args.dataloader) if args.data else None
        logged = log_run(run_dir, dataset, args.every, Path(args.save) if args.save else None)
    except (DatasetError, ValueError, OSError) as e:
        raise CliError(str(e)) from e
    where = args.save or "the viewer"
    print(f"logged to {where}: " + ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in logged.items()))
    return 0


def refined_labels(run_dir: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """SegConvNet's voxel labels from a run's segments.npz, if it has them."""
    path = run_dir / "segments.npz"
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            if "refined_centers" not in z.files:
                return None
            return z["refined_centers"], z["refined_labels"]
    except (OSError, ValueError) as e:
        raise CliError(f"{path}: unreadable ({e})") from e


def _per_class(result) -> dict[str, Any]:
    return {"per_class": result.per_class()}


def add_config_arguments(p: argparse.ArgumentParser, key_every: int = 10) -> None:
    """The options `config_from_args` reads (`key_every`: the default the help names)."""
    fields = ", ".join(f.name for f in dataclasses.fields(MapperConfig))
    p.add_argument(
        "--config",
        default=None,
        help="YAML file of pipeline settings, or a recipe: a packaged name (scannet: the paper's settings) or file",
    )
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help=f"override a setting ({fields})")
    p.add_argument(
        "--key-every",
        type=int,
        default=None,
        help=f"most frames between key-frames (default {key_every}); sooner where the camera moved or turned "
        "enough (settings key_move_m, key_turn_deg; 0: never)",
    )
    p.add_argument("--model", default=None, help="LPN ONNX file (default: the shipped demo model)")
    p.add_argument("--oracle-labels", action="store_true", help="fuse the dataset's own labels instead of the LPN")


def add_parsers(sub: Any) -> None:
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
    add_config_arguments(p)
    p.add_argument(
        "--save-labels",
        action="store_true",
        help="also write every frame's 2D label image (labels/NNNNNN.png: the map's labels where the frame's depth "
        "lands; with frame_labels: false in the config, the LPN's of each key-frame)",
    )
    mcap = p.add_argument_group("MCAP logs (chosen automatically when unambiguous)")
    helps = {
        "color_topic": "the colour image topic",
        "depth_topic": "the depth image topic",
        "info_topic": "the camera info topic",
        "pose_topic": "a camera pose topic (PoseStamped or Odometry) instead of /tf",
        "world_frame": "the world frame in /tf (default: the root above the camera)",
        "camera_frame": "the camera frame in /tf (default: the depth images' frame_id)",
    }
    for name in MCAP_OPTIONS:
        mcap.add_argument(f"--{name.replace('_', '-')}", default=None, help=helps[name])
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "eval",
        help="score a run's map against a labelled ground-truth mesh",
        description="Transfers the map's labels to the vertices of a ScanNet-style *_vh_clean_2.labels.ply "
        "(NYU40 'label' per vertex; the generator writes the same) by the nearest labelled voxel, and "
        "prints per-class IoU and accuracy with mIoU and mAcc (ScanNet's class order). Scores SegConvNet's "
        "labels when the run has them (segments.npz), else (or with --fused) Bayesian fusion's.",
    )
    p.add_argument("run", help="a run folder (e.g. OUT/latest)")
    p.add_argument("gt_mesh", help="ground-truth mesh .ply with a per-vertex label")
    p.add_argument("--radius", type=float, default=0.05, help="label transfer radius in metres (default 0.05)")
    p.add_argument("--observed-only", action="store_true", help="score only vertices the map has a label for")
    p.add_argument("--fused", action="store_true", help="score Bayesian fusion's labels, not SegConvNet's")
    p.add_argument("--json", action="store_true", help="print one JSON object (miou, macc, labels, per_class)")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser(
        "eval-scannet",
        help="the paper's evaluation over a ScanNet split (3D after fusion and SegConvNet, and 2D)",
        description="Maps every scene of the split sequentially (key-frames every 20 frames by default), "
        "scores the labels on each scene's *_vh_clean_2.labels.ply vertices (after Bayesian fusion and after "
        "SegConvNet) and the LPN on the labelled key-frames, and prints the summed per-class IoU, mIoU and "
        "mAcc. Scene folders hold the export layout or <scene>.sens. Per-scene results are saved as they "
        "finish, so a rerun resumes; results.json and results.csv hold the totals.",
    )
    p.add_argument("--scans", required=True, help="folder of scene folders (ScanNet's scans/)")
    p.add_argument("--split", required=True, help="text file with one scene name per line (e.g. scannetv2_val.txt)")
    p.add_argument("--out", default="semlaps-eval", help="results folder (default ./semlaps-eval)")
    p.add_argument("--label-map", default=None, help="scannetv2-labels.combined.tsv (default: found near the scans)")
    add_parallel_arguments(p, "scenes evaluated")
    p.add_argument("--limit", type=int, default=None, help="only the first N scenes of the split")
    add_config_arguments(p, key_every=20)
    p.set_defaults(func=cmd_eval_scannet)

    p = sub.add_parser(
        "render",
        help="save a picture of a run's labelled mesh (no viewer needed)",
        description="Renders mesh.ply of a run (or any .ply mesh) from an oblique view above, in class colours "
        "with a legend (or in colour with --rgb), to a PNG. The ceiling is clipped away.",
    )
    p.add_argument("run", help="a run folder (e.g. OUT/latest) or a .ply mesh")
    p.add_argument("--out", default="mesh.png", help="picture to write (default mesh.png)")
    p.add_argument("--rgb", action="store_true", help="the colour mesh (mesh_rgb.ply) instead of class colours")
    p.add_argument("--width", type=int, default=1200, help="picture width in pixels (default 1200)")
    p.add_argument("--azimuth", type=float, default=-60.0, help="view direction about the vertical, degrees")
    p.add_argument("--elevation", type=float, default=55.0, help="view angle above the horizon, degrees")
    p.add_argument(
        "--up",
        default=None,
        help="the world's vertical axis: x, y, z, -x, -y or -z (default: the run's, found from its camera "
        "poses; z for a mesh without a run)",
    )
    p.add_argument(
        "--clip-height", type=float, default=2.0, help="leave out what is higher above the floor, metres (0: keep all)"
    )
    p.set_defaults(func=cmd_render)

    p = sub.add_parser(
        "view",
        help="show a run in rerun (needs the viz extra)",
        description="Logs a run folder to rerun: the labelled and colour meshes, the segments, the saved 2D "
        "label images (run --save-labels) and, with --data, the camera path and its frames. Opens the "
        "viewer, or writes an .rrd file with --save (open it later with `rerun FILE.rrd`).",
    )
    p.add_argument("run", help="a run folder (e.g. OUT/latest)")
    p.add_argument("--data", default=None, help="the run's sequence, to log its frames and camera path")
    p.add_argument("--dataloader", choices=[k for k in LAYOUTS], default=None, help="layout (default: detected)")
    p.add_argument("--every", type=int, default=5, help="log every N-th frame of --data (default 5)")
    p.add_argument("--save", default=None, help="write this .rrd file instead of opening the viewer")
    p.set_defaults(func=cmd_view)
