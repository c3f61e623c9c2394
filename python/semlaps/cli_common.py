"""What the command modules share: the one-line error, argument parsers, dataset lists."""

from __future__ import annotations

import argparse
from typing import Any

from .datasets import Dataset, DatasetError, open_dataset
from .synthetic import expand_spec


class CliError(Exception):
    """An error to report as one line, without a traceback ."""


def parse_size(text: str) -> tuple[int, int]:
    """'240x320' -> (240, 320): height x width."""
    try:
        h, w = (int(x) for x in text.lower().split("x"))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH such as 240x320, got {text!r}") from e
    return h, w


def open_datasets(specs: list[str]) -> list[Dataset]:
    out = []
    try:
        for spec in specs:
            out.extend(open_dataset(s) for s in expand_spec(spec))
    except (DatasetError, ValueError) as e:
        raise CliError(str(e)) from e
    return out


def add_parallel_arguments(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--jobs", type=int, default=1, help=f"{what} in parallel processes (default 1)")
    p.add_argument(
        "--ray",
        default=None,
        metavar="ADDRESS",
        help=f"{what} as tasks on a Ray cluster (extra semlaps[ray]): 'local' starts one here with --jobs CPUs; "
        "else the address for ray.init, e.g. auto. semlaps must be installed on every node",
    )


def add_recipe_argument(p: argparse.ArgumentParser) -> None:
    """--config for the commands that take no pipeline settings, only a recipe."""
    p.add_argument("--config", default=None, help="a recipe of option defaults (scannet: the paper's settings)")


def add_split_arguments(p: argparse.ArgumentParser, *splits: str) -> None:
    """--scans DIR and one --<name>-split FILE (or --split FILE) per split name."""
    p.add_argument("--scans", default=None, help="folder of scene folders (ScanNet's scans/), for the split lists")
    for name in splits:
        flag = f"--{name}-split" if name else "--split"
        p.add_argument(
            flag,
            default=None,
            metavar="FILE",
            help=f"scene names, one per line (e.g. scannetv2_{name or 'train'}.txt): the scenes under --scans",
        )


def split_paths(args: argparse.Namespace, split: str | None) -> list[str]:
    """The scene folders a split list names (empty without one)."""
    if split is None:
        return []
    if args.scans is None:
        raise CliError("a split list needs --scans, the folder that holds its scenes")
    from .scannet_eval import split_scenes

    try:
        return [str(p) for p in split_scenes(args.scans, split)]
    except ValueError as e:
        raise CliError(str(e)) from e


def need_torch(command: str) -> Any:
    try:
        import torch
    except ImportError as e:
        raise CliError(f"{command} needs torch: install the train extra, pip install 'semlaps[train]'") from e
    return torch
