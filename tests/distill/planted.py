"""A planted teacher: one global-attention layer whose six heads are built to be of known kinds.

Tokens per frame: 1 camera token, 4 register tokens, 36 patches (42 x 42 images, patch 7), over
3 frames: N = 123. Channels of the 48-wide tokens:

    0..31  content: a fixed random projection of the patch pixels (constants for special tokens)
    32..34 frm_f:   1 on every token of frame f
    36..38 cam_f:   1 on the camera token of frame f
    40     anchor:  1 on every special token (camera and register)

Heads of 8 channels, attention logits q.k / sqrt(8):

- heads 0, 1, diffuse: q = 0, so attention is uniform: saliency 1/N ~ 0.008 (mean pooling);
- heads 2, 3, selective but the same for every query: q = a u for all tokens and k = a u on the
  15 special tokens, so every query spreads its attention over the same 15 anchors: saliency
  ~ 1/15 (surrogate);
- heads 4, 5, query-specific: the tokens of frame f attend to the camera token of frame f
  (q = a e_f on frm_f, k = a e_f on cam_f): three keys take almost all the attention, each from
  its own frame's queries, a pattern no single pooled context reproduces (exact).
"""

import torch
from torch import Tensor, nn

from primeify.layers.modes import EXACT, MEAN, SURROGATE
from primeify.layers.reference import ReferenceAttention

FRAMES, PATCH, SIDE, SPECIAL = 3, 7, 42, 5
DIM, HEADS, HEAD_DIM = 48, 6, 8
PLANTED_MODES = [MEAN, MEAN, SURROGATE, SURROGATE, EXACT, EXACT]


class Block(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.attn = ReferenceAttention(DIM, HEADS, qk_norm=False, rope=False)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.attn(x)


class PlantedTeacher(nn.Module):
    def __init__(self, scale: float = 4.8, seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.register_buffer("patch_proj", torch.randn(3 * PATCH * PATCH, 32, generator=g) / (3 * PATCH * PATCH) ** 0.5)
        self.register_buffer("special_content", torch.randn(SPECIAL, 32, generator=g) * 0.5)
        self.blocks = nn.ModuleList([Block()])
        self.head = nn.Linear(DIM, 8)
        self._plant(self.blocks[0].attn, scale, g)

    @torch.no_grad()
    def _plant(self, attn: ReferenceAttention, a: float, g: torch.Generator) -> None:
        wq, wk, wv = torch.zeros(DIM, DIM), torch.zeros(DIM, DIM), torch.zeros(DIM, DIM)  # (out, in) each
        bq = torch.zeros(DIM)
        for h in range(HEADS):
            rows = slice(h * HEAD_DIM, (h + 1) * HEAD_DIM)
            wv[rows, :32] = torch.randn(HEAD_DIM, 32, generator=g) / 32**0.5
            if h in (0, 1):  # diffuse: q = 0
                wk[rows, :32] = torch.randn(HEAD_DIM, 32, generator=g) / 32**0.5
            elif h in (2, 3):  # the same anchors for every query
                u = torch.nn.functional.normalize(torch.randn(HEAD_DIM, generator=g), dim=0)
                bq[rows] = a * u
                wk[rows, 40] = a * u
            else:  # each frame's patches -> that frame's camera token
                basis = torch.linalg.qr(torch.randn(HEAD_DIM, HEAD_DIM, generator=g))[0][:, :FRAMES]  # (d, F)
                wq[rows, 32:32 + FRAMES] = a * basis
                wk[rows, 36:36 + FRAMES] = a * basis
        attn.qkv.weight.copy_(torch.cat([wq, wk, wv]))
        attn.qkv.bias.copy_(torch.cat([bq, torch.zeros(2 * DIM)]))

    def tokens(self, images: Tensor) -> Tensor:
        """Images (B, S, 3, 42, 42) -> tokens (B, S * 41, 48)."""
        B, S = images.shape[:2]
        patches = images.unfold(3, PATCH, PATCH).unfold(4, PATCH, PATCH)  # (B, S, 3, 6, 6, 7, 7)
        patches = patches.permute(0, 1, 3, 4, 2, 5, 6).reshape(B, S, 36, 3 * PATCH * PATCH)  # (B, S, P, 147)
        x = images.new_zeros(B, S, SPECIAL + 36, DIM)
        x[:, :, SPECIAL:, :32] = (patches - 0.5) @ self.patch_proj
        x[:, :, :SPECIAL, :32] = self.special_content
        x[:, :, :SPECIAL, 40] = 1.0
        for f in range(S):
            x[:, f, :, 32 + f] = 1.0
            x[:, f, 0, 36 + f] = 1.0
        return x.reshape(B, S * (SPECIAL + 36), DIM)

    def forward(self, images: Tensor) -> Tensor:
        x = self.tokens(images)
        for block in self.blocks:
            x = block(x)
        return self.head(x)
