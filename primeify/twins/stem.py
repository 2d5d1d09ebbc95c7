"""A small convolutional patch embedding for the trained teachers' encoders.

Upstream VGGT and Pi3 start from a pretrained DINOv2 encoder, whose first layers already see edges
and textures. The teachers train from scratch on a few thousand scenes, and a ViT whose only
view of the pixels is one strided convolution learns local structure slowly (its depth maps come
out as a mosaic of patches). Early convolutions fix that at little cost (Xiao et al., "Early
Convolutions Help Transformers See Better", 2021): a 3 x 3 stride-2 convolution, a 3 x 3 one, and
a patchifying convolution over the rest of the patch (``convs`` > 1 adds residual 3 x 3 convolutions at half
resolution before it). Same input and output as ``PatchEmbed``.

``pos_embed=True`` adds a fixed 2D sine-cosine embedding of each token's grid position (MAE's). DINOv2
adds a learned absolute embedding at this point, and without one a token's value does not say where
it is: RoPE only biases which tokens attend to which, so global attention can match a patch across
views but its output does not say how far the patch moved (vggt-s trains with it, pi3-s without;
the README's "Trained teachers" says what it changed). A fixed embedding works at any grid size
without interpolation.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["ConvStem", "sincos_2d"]


def sincos_2d(rows: int, cols: int, dim: int, *, temperature: float = 10000.0, device=None) -> Tensor:
    """(rows * cols, dim) sine-cosine embedding of a row-major grid: a quarter of the channels each for
    sin(row), cos(row), sin(col), cos(col) at geometric frequencies (``dim`` divisible by 4)."""
    if dim % 4:
        raise ValueError(f"a 2D sine-cosine embedding needs dim % 4 == 0, got {dim}")
    omega = temperature ** -(torch.arange(dim // 4, dtype=torch.float32, device=device) / (dim // 4))  # (dim/4,)
    r, c = torch.meshgrid(torch.arange(rows, dtype=torch.float32, device=device),
                          torch.arange(cols, dtype=torch.float32, device=device), indexing="ij")
    r, c = r.reshape(-1, 1) * omega, c.reshape(-1, 1) * omega  # (rows * cols, dim/4)
    return torch.cat([r.sin(), r.cos(), c.sin(), c.cos()], dim=1)


class ConvStem(nn.Module):
    """(N, 3, H, W) -> (N, H/p * W/p, D): two 3 x 3 convolutions at half resolution, then a patchify.

    Args:
        patch_size: the token grid's stride p in pixels (even).
        embed_dim: token width D.
        in_chans: input channels.
        width: channels of the 3 x 3 convolutions.
        pos_embed: add `sincos_2d` of the token grid (see the module docstring).
        convs: 3 x 3 convolutions at half resolution; those after the first are residual (``x + act(conv(x))``).
    """

    def __init__(self, patch_size: int, embed_dim: int, in_chans: int = 3, width: int = 48,
                 pos_embed: bool = False, convs: int = 1, *, device=None, dtype=None) -> None:
        super().__init__()
        if patch_size % 2:
            raise ValueError(f"ConvStem needs an even patch size, got {patch_size}")
        if convs < 1:
            raise ValueError(f"ConvStem needs at least one convolution at half resolution, got convs={convs}")
        kw = {"device": device, "dtype": dtype}
        self.patch_size = (patch_size, patch_size)
        self.pos_embed, self.width = pos_embed, width
        self.conv1 = nn.Conv2d(in_chans, width, 3, stride=2, padding=1, **kw)
        self.conv2 = nn.Conv2d(width, width, 3, padding=1, **kw)
        self.blocks = nn.ModuleList(nn.Conv2d(width, width, 3, padding=1, **kw) for _ in range(convs - 1))
        self.act = nn.GELU()
        self.proj = nn.Conv2d(width, embed_dim, patch_size // 2, stride=patch_size // 2, **kw)

    def forward(self, x: Tensor, return_features: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Tokens (N, H/p * W/p, D); with ``return_features`` also the half-resolution maps (N, width, H/2, W/2)
        the patchify reads, for a dense head that wants the pixels' detail back (``dense_skip``)."""
        p = self.patch_size[0]
        if x.shape[-2] % p or x.shape[-1] % p:
            raise ValueError(f"image size {tuple(x.shape[-2:])} is not a multiple of the patch size {p}")
        x = self.act(self.conv2(self.act(self.conv1(x))))  # (N, width, H/2, W/2)
        for block in self.blocks:
            x = x + self.act(block(x))
        features = x
        x = self.proj(x)  # (N, D, H/p, W/p)
        rows, cols = x.shape[-2:]
        x = x.flatten(2).transpose(1, 2)  # (N, H/p * W/p, D)
        if self.pos_embed:
            x = x + sincos_2d(rows, cols, x.shape[-1], device=x.device).to(x.dtype)
        return (x, features) if return_features else x
