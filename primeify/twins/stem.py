"""A small convolutional patch embedding for the trained teachers' encoders.

Upstream VGGT and Pi3 start from a pretrained DINOv2 encoder, whose first layers already see edges
and textures. The teachers train from scratch on a few thousand scenes, and a ViT whose only
view of the pixels is one strided convolution learns local structure slowly (its depth maps come
out as a mosaic of patches). Early convolutions fix that at little cost (Xiao et al., "Early
Convolutions Help Transformers See Better", 2021): a 3 x 3 stride-2 convolution, a 3 x 3 one, and
a patchifying convolution over the rest of the patch. Same input and output as ``PatchEmbed``.
"""

from __future__ import annotations

from torch import Tensor, nn

__all__ = ["ConvStem"]


class ConvStem(nn.Module):
    """(N, 3, H, W) -> (N, H/p * W/p, D): two 3 x 3 convolutions at half resolution, then a patchify.

    Args:
        patch_size: the token grid's stride p in pixels (even).
        embed_dim: token width D.
        in_chans: input channels.
        width: channels of the two 3 x 3 convolutions.
    """

    def __init__(self, patch_size: int, embed_dim: int, in_chans: int = 3, width: int = 48, *,
                 device=None, dtype=None) -> None:
        super().__init__()
        if patch_size % 2:
            raise ValueError(f"ConvStem needs an even patch size, got {patch_size}")
        kw = {"device": device, "dtype": dtype}
        self.patch_size = (patch_size, patch_size)
        self.conv1 = nn.Conv2d(in_chans, width, 3, stride=2, padding=1, **kw)
        self.conv2 = nn.Conv2d(width, width, 3, padding=1, **kw)
        self.act = nn.GELU()
        self.proj = nn.Conv2d(width, embed_dim, patch_size // 2, stride=patch_size // 2, **kw)

    def forward(self, x: Tensor) -> Tensor:
        p = self.patch_size[0]
        if x.shape[-2] % p or x.shape[-1] % p:
            raise ValueError(f"image size {tuple(x.shape[-2:])} is not a multiple of the patch size {p}")
        x = self.act(self.conv2(self.act(self.conv1(x))))  # (N, width, H/2, W/2)
        return self.proj(x).flatten(2).transpose(1, 2)  # (N, H/p * W/p, D)
