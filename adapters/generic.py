"""The ``generic`` adapter: any model whose attention follows the common recipe.

Targets are given, as exact module paths or ``re:`` patterns, in ``PrimeConfig.targets``; the
call convention is read off each module's forward signature (a ``pos``/``xpos`` argument is the
RoPE position, an ``attn_mask``/``attn_bias`` argument the mask; a ``rope`` attribute is the
RoPE callable). It works for timm ViTs, MapAnything, StreamVGGT and the like.
"""

from __future__ import annotations

from torch import nn

from primeify.errors import InputError
from primeify.layers.spec import AttentionSpec

from .base import SurgeryAdapter

__all__ = ["GenericAdapter"]


class GenericAdapter(SurgeryAdapter):
    """Surgery only: primeify cannot build, run or measure a model it does not know (`no_builtin_model`)."""

    name = "generic"
    description = "any fused-qkv attention, targets given as paths or re: patterns"

    def targets(self, model: nn.Module) -> list[str]:
        raise InputError(
            "the generic adapter needs its targets: wrap(model, 'generic', config={'targets': "
            "['blocks.1.attn', r're:blocks\\.\\d*[13579]\\.attn']})"
        )

    def spec(self, model: nn.Module, path: str, module: nn.Module) -> AttentionSpec:
        return AttentionSpec.infer(module)

    def check_model(self, model: nn.Module) -> None:
        """Any model: the targets' own checks (`AttentionSpec.check`) say whether they fit."""
