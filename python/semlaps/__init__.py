"""semlaps: real-time semantic mapping for RGB-D cameras."""

from ._core import __version__
from .classes import CLASS_NAMES, NUM_CLASSES
from .datasets import Dataset, DatasetError, Frame, iterate, open_dataset
from .pipeline import Mapper, MapperConfig, run
from .synthetic import SyntheticSequence

__all__ = [
    "CLASS_NAMES",
    "NUM_CLASSES",
    "Dataset",
    "DatasetError",
    "Frame",
    "Mapper",
    "MapperConfig",
    "SyntheticSequence",
    "__version__",
    "iterate",
    "open_dataset",
    "run",
]
