"""The SegConvNet commands: `make-segments` (training data from the pipeline, no torch),
`train-segconv` and `export-segconv` (torch, imported lazily)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from .cli_common import (
    CliError,
    add_parallel_arguments,
    add_recipe_argument,
    add_split_arguments,
    need_torch,
    split_paths,
)
from .datasets import DatasetError


def cmd_make_segments(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .cli_run import config_from_args
    from .runtime import ModelError
    from .synthetic import expand_spec
    from .train.segments import make_segments

    cfg = config_from_args(args)
    try:
        specs = [s for spec in args.data for s in expand_spec(spec)] + split_paths(args, args.split)
    except ValueError as e:
        raise CliError(str(e)) from e
    if not specs:
        raise CliError("no scenes: give them as arguments, or --scans DIR --split FILE")
    try:
        with tqdm(total=len(specs), desc="make-segments", unit="scene") as bar:

            def done(message: str) -> None:
                bar.update(1)
                bar.write(message)

            make_segments(specs, Path(args.out), cfg, args.k, args.jobs, args.dataloader, done, args.snapshots,
                          args.recipe, args.ray)  # fmt: skip
    except (DatasetError, ModelError, ValueError, OSError, RuntimeError) as e:
        raise CliError(str(e)) from e
    print(f"segments of {len(specs)} scene(s) in {args.out}")
    return 0


def cmd_train_segconv(args: argparse.Namespace) -> int:
    need_torch("train-segconv")
    from .models.segconv import SegConvConfig
    from .train.common import CheckpointError
    from .train.segconv import SegConvTrainOptions, train_segconv

    for name in ("channels", "kernel_weights"):
        if getattr(args, name) < 1:
            raise CliError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    if args.correction_bound is not None and not args.correction_bound > 0:
        raise CliError(f"--correction-bound must be positive, got {args.correction_bound}")
    options = SegConvTrainOptions(
        out=Path(args.out),
        model=SegConvConfig(
            channels=args.channels,
            kernel_weights=args.kernel_weights,
            view_invariant=not args.no_view_invariant,
            directional_variances=not args.no_variances,
            geometric_inputs=not args.no_geometric_inputs,
            gravity_inputs=args.gravity_inputs,
            height_input=not args.no_height_input,
            correction_bound=args.correction_bound,
        ),
        k=args.k,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        augment=not args.no_augment,
        resume=args.resume,
        seed=args.seed,
        max_steps=args.max_steps,
    )
    if args.resume and not (options.out / "last.pt").is_file():
        raise CliError(f"--resume: no checkpoint at {options.out / 'last.pt'}")
    try:
        result = train_segconv(options, [Path(p) for p in args.train], [Path(p) for p in args.val or []])
    except (CheckpointError, ValueError) as e:
        raise CliError(str(e)) from e
    print(f"{result['steps']} steps; checkpoints in {options.out}")
    return 0


def cmd_export_segconv(args: argparse.Namespace) -> int:
    need_torch("export-segconv")
    from .models.segconv import export_onnx
    from .train.common import CheckpointError
    from .train.segconv import load_segconv

    try:
        model, k = load_segconv(Path(args.checkpoint))
        export_onnx(model, Path(args.out), k=k)
    except (CheckpointError, ValueError, OSError) as e:
        raise CliError(str(e)) from e
    print(f"wrote {args.out} (K = {k}, {Path(args.out).stat().st_size / 1e3:.0f} kB)")
    return 0


def add_parsers(sub: Any) -> None:
    from .cli_run import add_config_arguments

    p = sub.add_parser(
        "make-segments",
        help="SegConvNet training data: map scenes with the pipeline, save their labelled segments",
        description="Runs the pipeline (LPN, Bayesian fusion, QPOS) over each scene and writes, for the map "
        "after 1/N, 2/N, ... of the frames, OUT/<scene>-f<frames>.npz: the segments' SegConvNet inputs, their "
        "K nearest segments, and the majority ground-truth class of each segment's voxels (from the scene's "
        "labelled mesh). Scenes already done (OUT/<scene>.done) are skipped, so an "
        "interrupted run resumes. Needs no torch.",
    )
    p.add_argument("data", nargs="*", help="scenes (paths or synthetic specs; seed=A..B expands)")
    add_split_arguments(p, "")
    p.add_argument("--out", required=True, help="folder for the scene files")
    p.add_argument("--k", type=int, default=64, help="neighbours saved per segment (default 64; train with K <= it)")
    add_parallel_arguments(p, "scenes mapped")
    p.add_argument(
        "--snapshots", type=int, default=4, help="save the map after 1/N, 2/N, ... of each sequence (default 4)"
    )
    p.add_argument("--dataloader", default=None, help="layout of the scenes (default: detected)")
    p.add_argument(
        "--recipe",
        choices=("pipeline", "mesh"),
        default="pipeline",
        help="pipeline: the live map's QPOS segments (default); mesh: the paper's offline recipe, QPOS on the "
        "ground-truth mesh with the fused probabilities moved to its vertices",
    )
    add_config_arguments(p)
    p.set_defaults(func=cmd_make_segments)

    p = sub.add_parser(
        "train-segconv",
        help="train SegConvNet on make-segments output",
        description="Adam with a one-cycle schedule on class-weighted cross-entropy (class 0 ignored); "
        "several scenes per batch; random rotation about the vertical axis and shifts; voxel-level "
        "validation mIoU next to that of Bayesian fusion alone. Writes OUT/last.pt, best.pt, history.json. "
        "For several processes: torchrun --nproc_per_node N -m semlaps.cli train-segconv ...",
    )
    p.add_argument("--train", nargs="+", required=True, help="folders of training scenes (make-segments)")
    p.add_argument("--val", nargs="*", default=None, help="folders of validation scenes")
    p.add_argument("--out", required=True, help="run folder for checkpoints and history")
    p.add_argument("--k", type=int, default=64, help="neighbours per segment (default 64)")
    p.add_argument("--epochs", type=int, default=100, help="default 100")
    p.add_argument("--batch-size", type=int, default=12, help="scenes per step, over all processes (default 12)")
    p.add_argument("--lr", type=float, default=5e-4, help="peak learning rate (default 5e-4)")
    p.add_argument("--channels", type=int, default=64, help="width of every layer (default 64)")
    p.add_argument("--kernel-weights", type=int, default=8, help="M, the kernel's outputs per neighbour (default 8)")
    p.add_argument("--no-view-invariant", action="store_true", help="ablation: W sees only s_y - s_x")
    p.add_argument("--no-variances", action="store_true", help="ablation: drop the directional variances")
    p.add_argument(
        "--no-geometric-inputs", action="store_true", help="leave out the world-frame colour, centre and normal"
    )
    p.add_argument(
        "--gravity-inputs",
        action="store_true",
        help="also give each segment its height above the floor and its normal's up component",
    )
    p.add_argument(
        "--no-height-input",
        action="store_true",
        help="of the gravity inputs, only the up normal (not the height above the floor)",
    )
    p.add_argument(
        "--correction-bound",
        type=float,
        default=None,
        help="at most how far (logits per class) the network may move fusion's answer (default: no bound)",
    )
    p.add_argument("--no-augment", action="store_true", help="no rotation / shift augmentation")
    p.add_argument("--max-steps", type=int, default=None, help="stop this run after N steps (resume later)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--seed", type=int, default=0, help="default 0")
    add_recipe_argument(p)
    p.set_defaults(func=cmd_train_segconv)

    p = sub.add_parser(
        "export-segconv",
        help="export a SegConvNet checkpoint to ONNX for the runtime",
        description="Writes the network's update step (full and incremental runs) with a dynamic segment count.",
    )
    p.add_argument("checkpoint", help="checkpoint from train-segconv (last.pt or best.pt)")
    p.add_argument("--out", required=True, help="ONNX file to write")
    p.set_defaults(func=cmd_export_segconv)
