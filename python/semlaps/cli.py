"""The `semlaps` command line."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from .cli_common import CliError
from .cli_lpn import add_parsers as add_lpn_parsers
from .cli_run import add_parsers as add_run_parsers
from .cli_segconv import add_parsers as add_segconv_parsers
from .evaluation import FrameLabelScores
from .mapping import evaluate_on_mesh
from .synthetic import ROOM_KINDS, SENSORS, SyntheticSequence


def _writable_dir(path: Path) -> Path:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CliError(f"cannot create output folder {path}: {e.strerror}") from e
    probe = path / ".semlaps-write-test"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise CliError(f"output folder {path} is not writable: {e.strerror}") from e
    return path


def _add_synth_args(p: argparse.ArgumentParser, frames: int, width: int, height: int) -> None:
    p.add_argument("--seed", type=int, default=0, help="scene seed; the same seed gives the same bytes (default 0)")
    p.add_argument("--frames", type=int, default=frames, help=f"number of frames (default {frames})")
    p.add_argument("--width", type=int, default=width, help=f"image width in pixels (default {width})")
    p.add_argument("--height", type=int, default=height, help=f"image height in pixels (default {height})")
    p.add_argument("--sensor", choices=SENSORS, default="kinect", help="depth sensor model (default kinect)")
    p.add_argument("--kind", choices=ROOM_KINDS, default=None, help="room kind (default: chosen by the seed)")
    p.add_argument("--no-ceiling", action="store_true", help="leave the ceiling out")


def _synthesise(args: argparse.Namespace, out: Path) -> SyntheticSequence:
    try:
        seq = SyntheticSequence(
            seed=args.seed,
            frames=args.frames,
            width=args.width,
            height=args.height,
            sensor=args.sensor,
            kind=args.kind,
            ceiling=not args.no_ceiling,
        )
    except ValueError as e:
        raise CliError(str(e)) from e
    _writable_dir(out)
    start = time.perf_counter()
    with tqdm(total=len(seq), desc=f"rendering {seq.scene.kind} (seed {seq.seed})", unit="frame") as bar:
        seq.write_scannet(out, progress=bar.update)
    took = time.perf_counter() - start
    print(f"wrote {len(seq)} frames ({args.width}x{args.height}, {args.sensor} depth) in {took:.1f} s to {out}")
    return seq


def cmd_synth(args: argparse.Namespace) -> int:
    seq = _synthesise(args, Path(args.out))
    print(f"ground-truth mesh: {Path(args.out) / seq.gt_mesh_name()}")
    return 0


def _seeds(text: str) -> list[int]:
    """'0..3' -> [0, 1, 2, 3]; '5' -> [5]; '' -> []."""
    if not text:
        return []
    lo, sep, hi = text.partition("..")
    try:
        return list(range(int(lo), int(hi) + 1)) if sep else [int(lo)]
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected a seed or a range such as 0..3, got {text!r}") from e


def cmd_synth_scannet(args: argparse.Namespace) -> int:
    from .synthetic_scannet import write_tree

    if set(args.train) & set(args.val):
        raise CliError(f"seeds {sorted(set(args.train) & set(args.val))} are in both splits")
    out = _writable_dir(Path(args.out))
    splits = {"train": args.train, "val": args.val}
    try:
        with tqdm(total=args.frames * (len(args.train) + len(args.val)), desc="synth-scannet", unit="frame") as bar:
            names = write_tree(out, splits, args.frames, args.width, args.height, args.sensor, args.color_scale,
                               args.label_every, progress=bar.update)  # fmt: skip
    except (ValueError, OSError) as e:
        raise CliError(str(e)) from e
    for split, scenes in names.items():
        print(f"{split}: {len(scenes)} scene(s) in {out / 'scans'}, listed in {out / f'scannetv2_{split}.txt'}")
    return 0


def cmd_export_sens(args: argparse.Namespace) -> int:
    from .sens_export import export_sens

    try:
        with tqdm(desc="export-sens", unit="frame") as bar:
            total = export_sens(args.sens, args.out, args.every, args.resize_color, progress=bar.update)
    except (ValueError, OSError) as e:
        raise CliError(str(e)) from e
    print(f"wrote {total} frames to {args.out}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .cli_run import timing_table
    from .pipeline import Mapper, MapperConfig, run
    from .runtime import ModelError

    out = Path(args.out)
    seq = _synthesise(args, out)
    sx, sy, _ = seq.scene.size
    print(f"\nDemo scene: {seq.scene.kind}, {sx:.1f} x {sy:.1f} m, {len(seq.scene.objects())} objects.")
    try:
        config = MapperConfig(key_every=args.key_every, oracle_labels=args.oracle_labels, lpn_model=args.model)
        mapper = Mapper(config)
    except (ModelError, ValueError) as e:
        raise CliError(str(e)) from e
    source = "oracle labels" if mapper.runtime is None else f"{mapper.runtime.name}, {mapper.runtime.views} views"
    frame_scores = FrameLabelScores()
    with tqdm(total=len(seq), desc=f"mapping ({source})", unit="frame") as bar:
        folder, summary = run(seq, mapper, out / "runs", progress=bar.update, on_frame=frame_scores.add)
    gt = seq.scene.gt_mesh()
    seen = seq.visible_vertices(gt["vertices"], every=5)
    fused, coverage = evaluate_on_mesh(mapper.map, gt["vertices"], gt["labels"], mask=seen)
    print(f"map: {summary['blocks']} blocks, {summary['triangles']} triangles, {summary['segments']} segments")
    print(timing_table(summary["timing"], summary["work"]))
    print(f"3D scores ({source}) on the {100 * coverage:.0f} % of the ground-truth mesh the walk saw:")
    print(f"  Bayesian fusion:    mIoU {100 * fused.miou:.1f}  mAcc {100 * fused.macc:.1f}")
    r = mapper.refined
    if r is not None:
        refined, _ = evaluate_on_mesh(
            mapper.map, gt["vertices"], gt["labels"], mask=seen, refined=(r.centers, r.voxel_labels)
        )
        print(f"  + SegConvNet:       mIoU {100 * refined.miou:.1f}  mAcc {100 * refined.macc:.1f}")
    if report := frame_scores.report(source):
        print(report)
    from .classes import colorize
    from .render import legend, render

    mesh = mapper.mesh()
    labels = mesh["labels"].astype(np.int64)
    legend(render(mesh["vertices"], mesh["faces"], colorize(labels)), labels).save(folder / "mesh.png")
    print("Look at:")
    print(f"  picture of the map: {folder / 'mesh.png'}  (semlaps render draws others)")
    print(f"  labelled map mesh:  {folder / 'mesh.ply'}  (class colours; mesh_rgb.ply beside it in colour)")
    print(f"  ground-truth mesh:  {out / seq.gt_mesh_name()}")
    print(f"  frames:             {out}/color, depth, pose, label-nyu40 (ScanNet layout)")
    print(f"  score it yourself:  semlaps eval {out / 'runs' / 'latest'} {out / seq.gt_mesh_name()}")
    return 0


def cmd_oseg(args: argparse.Namespace) -> int:
    from .segmentation import MeshError, read_mesh, score, segment_mesh, write_segs_json

    try:
        mesh = read_mesh(args.mesh)
        start = time.perf_counter()
        segments = segment_mesh(mesh, args.method, args.size, use_colors=not args.no_color)
    except (MeshError, ValueError) as e:
        raise CliError(str(e)) from e
    took = time.perf_counter() - start
    name = Path(args.mesh).name.split(".")[0]
    out = Path(args.out) if args.out else Path(args.mesh).with_name(f"{name}.{args.method}.segs.json")
    try:
        params = {"method": args.method, "size": args.size}
        if args.method == "qpos":
            params["colors"] = "colors" in mesh and not args.no_color
        write_segs_json(out, segments, name, params)
    except OSError as e:
        raise CliError(f"cannot write {out}: {e.strerror}") from e
    n = int(segments.max()) + 1 if len(segments) else 0
    print(f"{args.method}: {n} segments over {len(segments)} vertices in {1000 * took:.0f} ms -> {out}")
    metrics = score(mesh, segments)
    if metrics is not None:
        print(
            f"mean size {metrics['mean_size']:.1f} (std {metrics['std_size']:.1f}), "
            f"USE {100 * metrics['use']:.1f} %, OSE {100 * metrics['ose']:.1f} %, "
            f"mismatched {100 * metrics['mismatch']:.1f} %"
        )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="semlaps",
        description="Real-time semantic mapping for RGB-D cameras. Each command has its own --help.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser(
        "demo",
        help="generate the built-in demo scene and map it",
        description="Generates a synthetic room (seed 0), renders a short walk through it and runs the "
        "pipeline on it: depth integration, the shipped LPN (onnxruntime, CPU) on key-frames, Bayesian "
        "fusion, incremental QPOS and SegConvNet; writes the run folder (labelled mesh and its picture, "
        "map, segments, timing) and the frames, prints the timing table and scores the map against the "
        "ground-truth mesh, after fusion alone and after SegConvNet.",
    )
    _add_synth_args(p, frames=60, width=320, height=240)
    p.add_argument("--model", default=None, help="LPN ONNX file (default: the shipped demo model)")
    p.add_argument("--oracle-labels", action="store_true", help="fuse the scene's own labels instead of the LPN's")
    p.add_argument("--key-every", type=int, default=2, help="frames between key-frames (default 2)")
    p.add_argument("--out", default="semlaps-demo", help="output folder (default ./semlaps-demo)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser(
        "synth",
        help="generate a synthetic RGB-D sequence with exact ground truth",
        description="Renders a procedural furnished room along a walking camera path and writes it in "
        "ScanNet's export layout: color/{i}.jpg, depth/{i}.png (uint16 mm), pose/{i}.txt, "
        "intrinsic/, label-nyu40/{i}.png, instance/{i}.png, plus the ground-truth mesh "
        "(*_vh_clean_2.labels.ply) and meta.json.",
    )
    _add_synth_args(p, frames=300, width=640, height=480)
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser(
        "synth-scannet",
        help="generate synthetic scenes in ScanNet's raw folder structure (for trying the ScanNet commands)",
        description="Writes OUT/scans/sceneNNNN_00/ per seed with sceneNNNN_00.sens (JPEG colour, zlib depth, "
        "poses), sceneNNNN_00_2d-label-filt.zip (raw label ids) and sceneNNNN_00_vh_clean_2.labels.ply (NYU40 "
        "per vertex), plus OUT/scannetv2-labels.combined.tsv and the split lists OUT/scannetv2_train.txt and "
        "OUT/scannetv2_val.txt: everything the README's ScanNet commands read.",
    )
    p.add_argument("--out", required=True, help="output folder (the ScanNet root)")
    p.add_argument("--train", type=_seeds, default=_seeds("0..1"), help="seeds of the training scenes (default 0..1)")
    p.add_argument("--val", type=_seeds, default=_seeds("2"), help="seeds of the validation scenes (default 2)")
    p.add_argument("--frames", type=int, default=60, help="frames per scene (default 60)")
    p.add_argument("--width", type=int, default=160, help="depth width (default 160)")
    p.add_argument("--height", type=int, default=120, help="depth height (default 120)")
    p.add_argument("--sensor", choices=SENSORS, default="kinect", help="depth sensor model (default kinect)")
    p.add_argument("--color-scale", type=int, default=2, help="colour is this many times the depth size (default 2)")
    p.add_argument("--label-every", type=int, default=1, help="a label image every N frames (default 1)")
    p.set_defaults(func=cmd_synth_scannet)

    p = sub.add_parser(
        "oseg",
        help="over-segment a mesh (QPOS, Felzenszwalb or supervoxels) and score it",
        description="Over-segments a triangle mesh PLY and writes a ScanNet-style segs.json (segIndices). "
        "When the mesh has a per-vertex NYU40 'label' (ScanNet's *_vh_clean_2.labels.ply, or the "
        "generator's ground truth), prints the segment statistics, USE, OSE and the mismatched share.",
    )
    p.add_argument("mesh", help="triangle mesh (.ply)")
    p.add_argument(
        "--method",
        choices=("qpos", "felzenszwalb", "supervoxel"),
        default="qpos",
        help="qpos (default), felzenszwalb, or supervoxel (Lin et al. 2018)",
    )
    p.add_argument("--size", type=float, default=60.0, help="expected segment size in vertices (default 60)")
    p.add_argument("--out", default=None, help="segs.json to write (default: beside the mesh)")
    p.add_argument(
        "--no-color",
        action="store_true",
        help="qpos: ignore the vertex colours (by default its clean-up also weighs how well a vertex's colour "
        "fits a segment's, when the mesh has colours)",
    )
    p.set_defaults(func=cmd_oseg)

    p = sub.add_parser(
        "export-sens",
        help="write a ScanNet .sens file out in ScanNet's export layout",
        description="Decodes a .sens sensor stream and writes color/{i}.jpg, depth/{i}.png (uint16, the file's "
        "depth units), pose/{i}.txt and intrinsic/*.txt, which `semlaps run` and the ScanNet reader read. "
        "(`semlaps run FILE.sens` also reads the .sens file directly.)",
    )
    p.add_argument("sens", help="the .sens file")
    p.add_argument("out", help="output folder")
    p.add_argument("--every", type=int, default=1, help="write every N-th frame (default 1)")
    p.add_argument("--resize-color", action="store_true", help="resize colour to the depth size")
    p.set_defaults(func=cmd_export_sens)
    add_run_parsers(sub)
    add_lpn_parsers(sub)
    add_segconv_parsers(sub)
    return parser


def _apply_recipe(parser: argparse.ArgumentParser, args: argparse.Namespace, argv: list[str] | None):
    """With `--config RECIPE`, the recipe's options for the command become its defaults
    (so options on the command line still win) and the arguments are parsed again."""
    from . import recipes

    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    command = subparsers.choices[args.command]
    try:
        config = recipes.load(args.config, args.command, takes_mapper=hasattr(args, "set"))
    except ValueError as e:
        raise CliError(str(e)) from e
    actions = {a.dest: a for a in command._actions if a.dest not in ("help", "config")}
    unknown = sorted(set(config.options) - set(actions))
    if unknown:
        raise CliError(f"{config.source}: {args.command} has no option(s) {', '.join(unknown)}")
    where = f"{config.source}: {args.command}"
    command.set_defaults(**{k: _recipe_value(where, actions[k], v) for k, v in config.options.items()})
    args = parser.parse_args(argv)
    args.loaded_config = config  # the pipeline settings, for config_from_args
    return args


def _recipe_value(where: str, action: argparse.Action, value: Any) -> Any:
    """A recipe's value for an option, checked and converted as the option would take it
    on the command line: argparse converts only the defaults that are strings, so a
    number of the wrong kind (`k: 2.5` for a whole number) would pass unchecked."""
    name = "--" + action.dest.replace("_", "-")
    if action.nargs == 0:  # a switch
        if not isinstance(value, bool):
            raise CliError(f"{where}: {name} is a switch: true or false, got {value!r}")
        return value
    many = action.nargs in ("+", "*") or isinstance(action.nargs, int)
    items = value if many and isinstance(value, list) else [value]
    out = []
    for item in items:
        try:
            x = action.type(str(item)) if callable(action.type) else item
        except (TypeError, ValueError, argparse.ArgumentTypeError) as e:
            raise CliError(f"{where}: {name}: invalid value {item!r} ({e})") from e
        if action.choices is not None and x not in action.choices:
            raise CliError(f"{where}: {name} must be one of {', '.join(map(str, action.choices))}, got {item!r}")
        out.append(x)
    return out if many else out[0]


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        if getattr(args, "config", None):
            args = _apply_recipe(parser, args, argv)
        return int(args.func(args))
    except CliError as e:
        print(f"semlaps: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("semlaps: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
