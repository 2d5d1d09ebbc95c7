"""VGGT's forward pass keeping only the aggregator layers its heads read.

Upstream's aggregator returns the concatenated frame and global tokens of all 24 layers, (B, S, P,
2C) each, and the heads read five of them: the camera head the last, the DPT heads layers 4, 11, 17
and 23. At long sequences those 24 tensors are most of the memory (100 frames of 1041 tokens: 20
GB in float32, against 3.4 GB for the five), and routing does not touch them. `lean_outputs` runs
the very same blocks (wrapped by Prime or not) in the same order, but hands the heads a list that
holds only the layers they read (None elsewhere), so the others are freed as soon as the next
layer is computed. The outputs are those of the model's own forward, bit for bit.
"""

from __future__ import annotations

import contextlib
import sys
import types
from collections.abc import Iterator
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["layers_read", "lean_outputs"]


def layers_read(model: nn.Module) -> set[int]:
    """Indices of the aggregator outputs the model's heads read: the last one, and each dense head's layers."""
    aggregator: Any = model.aggregator  # upstream's or the twin's: attributes read by name
    depth = len(aggregator.frame_blocks)  # one output per frame/global block pair
    needed = {depth - 1}  # the camera head reads the last layer
    for name in ("depth_head", "point_head", "track_head"):
        head = getattr(model, name, None)
        if head is None:
            continue
        dense = getattr(head, "feature_extractor", head)  # the track head holds a DPT head inside
        needed.update(int(i) % depth for i in getattr(dense, "intermediate_layer_idx", range(depth)))
    return needed


def _lean_forward(aggregator: Any, images: Tensor, keep: set[int]) -> tuple[list[Tensor | None], int]:
    """Upstream ``Aggregator.forward``, with only the layers in ``keep`` kept (None elsewhere)."""
    expand = sys.modules[type(aggregator).__module__].slice_expand_and_flatten  # upstream's own helper
    B, S, C_in, H, W = images.shape
    x = ((images - aggregator._resnet_mean) / aggregator._resnet_std).reshape(B * S, C_in, H, W)
    patches = aggregator.patch_embed(x)
    if isinstance(patches, dict):
        patches = patches["x_norm_patchtokens"]
    tokens = torch.cat([expand(aggregator.camera_token, B, S), expand(aggregator.register_token, B, S), patches], dim=1)
    pos = None
    if aggregator.rope is not None:
        p = aggregator.patch_size
        pos = aggregator.position_getter(B * S, H // p, W // p, device=images.device) + 1  # specials sit at 0
        special = torch.zeros(B * S, aggregator.patch_start_idx, 2, device=images.device, dtype=pos.dtype)
        pos = torch.cat([special, pos], dim=1)  # (B*S, P, 2)
    _, P, C = tokens.shape
    index = {"frame": 0, "global": 0}
    outputs: list[Tensor | None] = []
    for _ in range(aggregator.aa_block_num):
        kept: dict[str, list[Tensor]] = {}
        for kind in aggregator.aa_order:
            shape = (B * S, P, C) if kind == "frame" else (B, S * P, C)
            tokens = tokens.reshape(shape)
            blocks = aggregator.frame_blocks if kind == "frame" else aggregator.global_blocks
            kept[kind] = []
            for _ in range(aggregator.aa_block_size):
                tokens = blocks[index[kind]](tokens, pos=None if pos is None else pos.reshape(*shape[:2], 2))
                index[kind] += 1
                kept[kind].append(tokens.reshape(B, S, P, C))
        for frame, glob in zip(kept["frame"], kept["global"]):
            outputs.append(torch.cat([frame, glob], dim=-1) if len(outputs) in keep else None)  # (B, S, P, 2C)
    return outputs, aggregator.patch_start_idx


@contextlib.contextmanager
def lean_outputs(model: nn.Module) -> Iterator[nn.Module]:
    """Within the block, ``model(images)`` keeps only the aggregator layers its heads read (inference only)."""
    if model.training:
        raise RuntimeError("the lean forward is for inference: call model.eval() (training recomputes the layers)")
    aggregator = getattr(model, "aggregator", None)
    if not isinstance(aggregator, nn.Module):
        raise ValueError(f"the lean forward needs VGGT's layout, a top-level `aggregator` beside the heads; "
                         f"{type(model).__name__} has none")
    keep = layers_read(model)
    aggregator.forward = types.MethodType(lambda self, images, *a, **k: _lean_forward(self, images, keep), aggregator)
    try:
        yield model
    finally:
        del aggregator.forward  # the class's own forward again
