"""semlaps: real-time semantic mapping for RGB-D cameras."""

from ._core import __version__
from .classes import CLASS_NAMES, NUM_CLASSES
from .datasets import Dataset, DatasetError, Frame, open_dataset
from .synthetic import SyntheticSequence

__all__ = [
    "CLASS_NAMES",
    "NUM_CLASSES",
    "Dataset",
    "DatasetError",
    "Frame",
    "SyntheticSequence",
    "__version__",
    "open_dataset",
]
