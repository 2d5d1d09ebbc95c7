"""Images and scenes for distillation, evaluation and benchmarks."""

from __future__ import annotations

from typing import Any, Protocol

from .folders import IMAGE_EXTENSIONS, ImageSequences, collate, load_image
from .preprocess import center_crop, resize
from .synthetic import SyntheticScenes, render, sample_cameras, sample_scene

__all__ = [
    "IMAGE_EXTENSIONS", "ImageSequences", "collate", "load_image",
    "center_crop", "resize",
    "SyntheticScenes", "render", "sample_cameras", "sample_scene",
    "SizedDataset",
]


class SizedDataset(Protocol):
    """Samples by index, with a length: a torch ``Dataset`` that defines ``__len__`` (`ImageSequences`,
    `SyntheticScenes`, a ``Subset`` of one), or a list of sample dicts."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int, /) -> dict[str, Any]: ...
