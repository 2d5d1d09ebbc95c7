"""A convolutional refinement of a dense head's per-pixel output, guided by the image.

The twins' dense heads are linear per patch (Pi3's ``LinearPts3d``, the simplified ``DPTHead``): each
patch's p x p outputs come from its own token alone, so an edge inside a patch is placed only as
well as a 14 x 14 basis can place it and neighbouring patches meet at a seam. Upstream VGGT's DPT
head ends in 3 x 3 convolutions at full resolution; here two of them see the head's per-pixel
features beside the image, whose colour edges are where depth jumps (a guided upsampling, as in
depth-refinement networks). The last convolution starts at zero, so an untrained refinement is the
linear head through a 1 x 1 projection.
"""

from __future__ import annotations

from typing import cast

import torch
from torch import Tensor, nn

__all__ = ["PixelRefine"]


class PixelRefine(nn.Module):
    """(N, C, H, W) features and (N, 3, H, W) image -> (N, out_chans, H, W).

    Args:
        in_chans: feature channels per pixel C.
        out_chans: output channels.
        width: channels of the hidden 3 x 3 convolution.
        image_chans: channels of the guiding image.
    """

    def __init__(self, in_chans: int, out_chans: int, width: int = 16, image_chans: int = 3, *,
                 device=None, dtype=None) -> None:
        super().__init__()
        kw = {"device": device, "dtype": dtype}
        self.skip = nn.Conv2d(in_chans, out_chans, 1, **kw)
        self.conv1 = nn.Conv2d(in_chans + image_chans, width, 3, padding=1, **kw)
        self.act = nn.GELU()
        self.conv2 = nn.Conv2d(width, out_chans, 3, padding=1, **kw)
        nn.init.zeros_(self.conv2.weight)
        nn.init.zeros_(cast(Tensor, self.conv2.bias))

    def forward(self, feat: Tensor, image: Tensor) -> Tensor:
        if feat.shape[-2:] != image.shape[-2:]:
            raise ValueError(f"features {tuple(feat.shape[-2:])} and image {tuple(image.shape[-2:])} differ in size")
        detail = self.conv2(self.act(self.conv1(torch.cat([feat, image.to(feat.dtype)], dim=1))))
        return self.skip(feat) + detail
