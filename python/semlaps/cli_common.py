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


def need_torch(command: str) -> Any:
    try:
        import torch
    except ImportError as e:
        raise CliError(f"{command} needs torch: install the train extra, pip install 'semlaps[train]'") from e
    return torch
