"""The LPN commands: `class-weights`, `train-lpn`, `export-lpn`, `eval-2d`. Training and
export import torch lazily, so the runtime commands work without the train extra."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from .cli_common import (
    CliError,
    add_recipe_argument,
    add_split_arguments,
    need_torch,
    open_datasets,
    parse_size,
    split_paths,
)
from .datasets import DatasetError


def cmd_class_weights(args: argparse.Namespace) -> int:
    from .classes import CLASS_NAMES

    need_torch("class-weights")
    from .train.lpn import enet_weights, label_histogram, save_class_weights

    datasets = open_datasets(args.data)
    try:
        counts = label_histogram(datasets, every=args.every)
        weights = enet_weights(counts)
    except ValueError as e:
        raise CliError(str(e)) from e
    save_class_weights(Path(args.out), counts, weights)
    total = counts[1:].sum()
    for c in range(1, len(CLASS_NAMES)):
        print(f"  {CLASS_NAMES[c]:15s} {100 * counts[c] / total:6.2f} %  weight {weights[c]:6.2f}")
    print(f"wrote {args.out}")
    return 0


def cmd_train_lpn(args: argparse.Namespace) -> int:
    need_torch("train-lpn")
    from .models.lpn import LPNConfig
    from .train.lpn import CheckpointError, TrainOptions, train

    try:
        model = LPNConfig(
            backbone=args.backbone,
            depth_encoder=not args.rgb_only,
            fusion=args.fusion,
            warp=args.warp,
        )
    except ValueError as e:
        raise CliError(str(e)) from e
    options = TrainOptions(
        out=Path(args.out),
        model=model,
        views=args.views,
        step=args.step,
        window=args.window,
        size=args.size,
        crop=args.crop,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        aux=args.aux,
        max_steps=args.max_steps,
        class_weights=Path(args.class_weights) if args.class_weights else None,
        backbone_weights=Path(args.backbone_weights) if args.backbone_weights else None,
        resume=args.resume,
        workers=args.workers,
        seed=args.seed,
    )
    if args.resume and not (options.out / "last.pt").is_file():
        raise CliError(f"--resume: no checkpoint at {options.out / 'last.pt'}")
    train_sets = open_datasets((args.train or []) + split_paths(args, args.train_split))
    val_sets = open_datasets((args.val or []) + split_paths(args, args.val_split))
    if not train_sets:
        raise CliError("no training scenes: give --train, or --scans DIR --train-split FILE")
    try:
        result = train(options, train_sets, val_sets)
    except (CheckpointError, DatasetError, ValueError) as e:
        raise CliError(str(e)) from e
    print(f"{result['steps']} steps; checkpoints in {options.out}")
    return 0


def cmd_export_lpn(args: argparse.Namespace) -> int:
    need_torch("export-lpn")
    from .models.export import export_onnx
    from .train.lpn import CheckpointError, export_metadata, load_checkpoint, model_of, with_warp

    try:
        ckpt = load_checkpoint(Path(args.checkpoint))
        model = model_of(ckpt)
        if args.warp and args.warp != model.config.warp:
            model = with_warp(model, args.warp)
        path = export_onnx(model, Path(args.out), args.size, args.slots, export_metadata(ckpt))
    except (CheckpointError, ValueError) as e:
        raise CliError(str(e)) from e
    print(f"wrote {path} ({model.config.name}, {args.size[1]}x{args.size[0]}, {path.stat().st_size / 1e6:.1f} MB)")
    return 0


def cmd_eval_2d(args: argparse.Namespace) -> int:
    import json

    from tqdm import tqdm

    from .eval2d import evaluate_2d, table
    from .runtime import ModelError

    datasets = open_datasets(args.data)
    models: list[tuple[Path | None, list[int]]] = [(Path(args.model) if args.model else None, args.views)]
    if args.base_model:
        models.insert(0, (Path(args.base_model), [1]))
    total = sum(len(range(0, len(d), args.every)) for d in datasets)
    try:
        with tqdm(total=total, desc="2D evaluation", unit="frame") as bar:
            variants = evaluate_2d(models, datasets, args.every, args.key_every, progress=bar.update)
    except (ModelError, DatasetError, ValueError) as e:
        raise CliError(str(e)) from e
    print(table(variants))
    if args.json:
        report = {
            v.name: {
                "miou": v.scores().miou,
                "per_class": v.scores().per_class(),
                "ms_median": float(sorted(v.ms)[len(v.ms) // 2]),
            }
            for v in variants
        }
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    return 0


def add_parsers(sub: Any) -> None:
    p = sub.add_parser(
        "class-weights",
        help="ENet class weights from the label frequencies of some sequences",
        description="Counts the ScanNet-20 labels of every N-th frame and writes ENet weights "
        "1/ln(1.02 + p) (class 0 gets 0) as JSON, for train-lpn --class-weights.",
    )
    p.add_argument("data", nargs="+", help="sequences (paths or synthetic specs; seed=A..B expands)")
    p.add_argument("--every", type=int, default=10, help="use every N-th frame (default 10)")
    p.add_argument("--out", default="class-weights.json", help="output JSON (default class-weights.json)")
    p.set_defaults(func=cmd_class_weights)

    p = sub.add_parser(
        "train-lpn",
        help="train the Latent Prior Network (needs the train extra)",
        description="Trains the LPN on N-view samples of labelled RGB-D sequences (ScanNet layout, TUM, "
        "folders, or synthetic specs such as 'synthetic:seed=0..39,frames=240,width=320,height=240,"
        "sensor=kinect'). Writes last.pt (resumable), best.pt (by validation mIoU) and history.json. "
        "For several processes use: torchrun --nproc_per_node N -m semlaps.cli train-lpn ...",
    )
    p.add_argument("--train", nargs="+", default=None, help="training sequences")
    p.add_argument("--val", nargs="*", default=None, help="validation sequences (2D mIoU after each epoch)")
    add_split_arguments(p, "train", "val")
    p.add_argument("--out", required=True, help="run folder for checkpoints and history")
    p.add_argument("--backbone", choices=("large", "small"), default="large", help="MobileNetV3 size (default large)")
    p.add_argument("--rgb-only", action="store_true", help="drop the depth encoder (depth still re-projects)")
    p.add_argument(
        "--fusion",
        choices=("latent", "none", "logits"),
        default="latent",
        help="latent: LPN (default); none: single view (LPN-base); logits: late fusion (MVCNet-like)",
    )
    p.add_argument("--warp", choices=("backward", "splat"), default="backward", help="re-projection (default backward)")
    p.add_argument(
        "--views", type=int, default=3, help="views per sample N (default 3; a single-view model learns from each)"
    )
    p.add_argument("--step", type=int, default=20, help="frames between sampled views (default 20)")
    p.add_argument("--window", type=int, default=80, help="how far neighbours may be, in frames (default 80)")
    p.add_argument("--size", type=parse_size, default=(240, 320), help="frames are resized to HxW (default 240x320)")
    p.add_argument("--crop", type=parse_size, default=None, help="random crop HxW after scaling (default: --size)")
    p.add_argument("--epochs", type=int, default=20, help="default 20")
    p.add_argument("--batch-size", type=int, default=4, help="samples per step and process (default 4)")
    p.add_argument("--lr", type=float, default=1e-3, help="peak learning rate of the one-cycle schedule")
    p.add_argument(
        "--aux",
        type=float,
        default=0.2,
        help="weight of the single-view auxiliary loss (default 0.2, the paper's; 1.0 did better in short runs)",
    )
    p.add_argument("--max-steps", type=int, default=None, help="stop this run after N steps (resume later)")
    p.add_argument("--class-weights", default=None, help="JSON from class-weights (default: computed now)")
    p.add_argument("--backbone-weights", default=None, help="torchvision MobileNetV3 ImageNet state dict (.pth)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--workers", type=int, default=0, help="data-loading processes (default 0)")
    p.add_argument("--seed", type=int, default=0, help="default 0")
    add_recipe_argument(p)
    p.set_defaults(func=cmd_train_lpn)

    p = sub.add_parser(
        "export-lpn",
        help="export a trained LPN checkpoint to ONNX for the runtime (needs the train extra)",
        description="Writes the per-frame step (encoder, re-projection of up to SLOTS cached prior views, "
        "fusion, decoder) as one ONNX graph for HxW inputs, with the metadata the runtime reads.",
    )
    p.add_argument("checkpoint", help="checkpoint from train-lpn (last.pt or best.pt)")
    p.add_argument("--out", required=True, help="ONNX file to write")
    p.add_argument("--size", type=parse_size, default=(240, 320), help="input HxW (default 240x320)")
    p.add_argument("--slots", type=int, default=6, help="prior-view slots M: up to M+1 views (default 6)")
    p.add_argument(
        "--warp", choices=("backward", "splat"), default=None, help="re-projection to export (default: as trained)"
    )
    p.set_defaults(func=cmd_export_lpn)

    p = sub.add_parser(
        "eval-2d",
        help="2D semantic segmentation scores of LPN models on labelled sequences",
        description="Runs exported LPNs sequentially over every N-th frame of labelled sequences and "
        "prints per-class IoU, mIoU, mAcc and the median network time per frame, one column per "
        "variant: LPN-S (1 view), LPN-M3, M5, M7 (3/5/7 views) of the multi-view model, and LPN-base "
        "when --base-model gives a single-view model.",
    )
    p.add_argument("data", nargs="+", help="labelled sequences (paths or synthetic specs; seed=A..B expands)")
    p.add_argument("--model", default=None, help="multi-view LPN ONNX file (default: the shipped demo model)")
    p.add_argument("--base-model", default=None, help="single-view (LPN-base) ONNX file to compare with")
    p.add_argument("--views", type=int, nargs="+", default=[1, 3, 5, 7], help="views per prediction (default 1 3 5 7)")
    p.add_argument("--every", type=int, default=10, help="evaluate every N-th frame (default 10)")
    p.add_argument("--key-every", type=int, default=20, help="key-frame spacing in frames (default 20)")
    p.add_argument("--json", default=None, help="also write the scores as JSON here")
    p.set_defaults(func=cmd_eval_2d)
