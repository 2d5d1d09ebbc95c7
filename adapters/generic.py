"""The ``generic`` adapter: any model whose attention follows the common recipe.

Targets are given, as exact module paths or ``re:`` patterns, in ``PrimeConfig.targets``; the
call convention is read off each module's forward signature (a ``pos``/``xpos`` argument is the
RoPE position, an ``attn_mask``/``attn_bias`` argument the mask; a ``rope`` attribute is the
RoPE callable). It works for timm ViTs, MapAnything, StreamVGGT and the like.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torch import nn

from primeify.errors import NoBuiltinModelError
from primeify.spec import AttentionSpec

from .base import Adapter

__all__ = ["GenericAdapter", "NO_BUILTIN_MODEL"]

NO_BUILTIN_MODEL = (
    "the generic backbone has no built-in architecture, so primeify cannot build it (from --weights, a trained "
    "teacher or a tiny configuration): build your model in Python and use the Python API, "
    "primeify.wrap(model, 'generic', config={'targets': [...module paths or re: patterns...]}) and "
    "primeify.distill.trainer.Distiller to distil it (see examples/distill_your_model.py)"
)


class GenericAdapter(Adapter):
    name = "generic"
    description = "any fused-qkv attention, targets given as paths or re: patterns"

    def targets(self, model: nn.Module) -> list[str]:
        raise ValueError(
            "the generic adapter needs its targets: wrap(model, 'generic', config={'targets': "
            "['blocks.1.attn', r're:blocks\\.\\d*[13579]\\.attn']})"
        )

    def spec(self, model: nn.Module, path: str, module: nn.Module) -> AttentionSpec:
        return AttentionSpec.infer(module)

    def check_model(self, model: nn.Module) -> None:
        """Any model: the targets' own checks (`AttentionSpec.check`) say whether they fit."""

    def tiny_model(self, seed: int = 0) -> nn.Module:
        raise NoBuiltinModelError(NO_BUILTIN_MODEL)

    def build(self, weights: str | Path, **kwargs: Any) -> nn.Module:
        raise NoBuiltinModelError(NO_BUILTIN_MODEL)
