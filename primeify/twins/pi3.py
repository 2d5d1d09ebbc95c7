"""Structural twin of Pi3 (yyfz/Pi3 @ 9fa3ddb3) for tests, demos and benchmarks.

Pure torch, no dependency on the upstream package. It reproduces what primeify's adapter relies on:

- class names ``Pi3``, ``BlockRope``, ``Block``, ``FlashAttentionRope``, ``FlashAttention``, ``RoPE2D``,
  ``PositionGetter``, ``TransformerDecoder``, ``LinearPts3d``, ``CameraHead``;
- module paths ``encoder`` (DINOv2-style, its blocks use ``FlashAttention``), ``rope``,
  ``decoder.{i}`` (one ModuleList: even i = frame attention on (B*N, P, C), odd i = global attention on
  (B, N*P, C)), ``register_token`` (1, 1, 5, C), and the heads ``point_decoder``, ``conf_decoder``,
  ``camera_decoder`` whose ``blocks.{j}.attn`` are *also* ``FlashAttentionRope`` (frame layout, no q/k
  norm): global-attention targets must be found by path, never by class;
- attention attributes ``qkv, q_norm, k_norm, attn_drop, proj, proj_drop, rope, num_heads, head_dim,
  scale``; qkv rows are ``[q | k | v]``, heads contiguous; q/k norms are ``nn.LayerNorm(head_dim)``
  (eps 1e-5) when ``qk_norm`` else ``nn.Identity``; forward ``(x, attn_bias=None, xpos=None)``
  (``attn_bias`` is accepted and ignored, as upstream); order: qkv -> q_norm/k_norm -> ``rope(q, xpos)``,
  ``rope(k, xpos)`` -> SDPA (default scale) inside ``sdpa_kernel`` -> ``proj`` -> ``proj_drop``;
- the block calls ``attn(norm1(x), xpos=xpos)`` (keyword) with LayerScale ``ls1``/``ls2``; the decoder
  loop calls ``blk(hidden, xpos=pos)``;
- tokens per frame ``[register(5), patches]`` (``patch_start_idx`` 5), positions int64 (row+1, col+1)
  for patches, (0, 0) for registers, no frame index, shape (B*N, P, 2) / (B, N*P, 2);
- state-dict keys of ``decoder.{i}`` identical to upstream (``norm1, attn.qkv, attn.q_norm,
  attn.k_norm, attn.proj, ls1.gamma, norm2, mlp.fc1, mlp.fc2, ls2.gamma``);
- input imgs (B, N, 3, H, W) RGB in [0, 1] (ImageNet-normalised inside), H, W multiples of 14; output
  dict ``points`` (B,N,H,W,3), ``local_points`` (B,N,H,W,3), ``conf`` (B,N,H,W,1), ``camera_poses``
  (B,N,4,4).

Simplified: the encoder has no learned position embedding (upstream interpolates DINOv2's), no mask
token and any depth; the camera head is a mean-pool MLP (upstream: residual MLPs + avg pool) with the
same SVD orthogonalisation. Extra keyword-only constructor arguments (upstream hard-codes them):
``embed_dim``, ``num_heads``, ``dec_depth``, ``enc_depth``, ``head_depth``, ``head_dim``, and for training
teachers ``patch_embed`` / ``stem_convs`` (`primeify.twins.stem.ConvStem`), ``dense_refine`` (the point and
confidence heads end in `primeify.twins.refine.PixelRefine`; 0, the default, is upstream's linear head) and
``dense_skip`` (that refinement also reads the stem's half-resolution features).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.nn.attention import SDPBackend, sdpa_kernel

from .refine import PixelRefine
from .stem import ConvStem

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
class Mlp(nn.Module):
    def __init__(self, in_features: int, hidden_features: int, bias: bool = True) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features, bias=bias)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features, in_features, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_values: float = 1e-5) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class RoPE2D(nn.Module):
    """2D RoPE: first half of each head's channels rotated by the row, second half by the column."""

    def __init__(self, freq: float = 100.0, F0: float = 1.0) -> None:
        super().__init__()
        self.base = freq
        self.F0 = F0

    def _cos_sin(self, dim: int, n_pos: int, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        inv_freq = 1.0 / (self.base ** (torch.arange(0, dim, 2, device=device).float() / dim))
        angles = torch.outer(torch.arange(n_pos, device=device, dtype=torch.float32), inv_freq).to(dtype)
        angles = torch.cat((angles, angles), dim=-1)
        return angles.cos(), angles.sin()

    @staticmethod
    def _rotate_half(x: Tensor) -> Tensor:
        half = x.shape[-1] // 2
        return torch.cat((-x[..., half:], x[..., :half]), dim=-1)

    def forward(self, tokens: Tensor, positions: Tensor) -> Tensor:
        """tokens (B, heads, N, head_dim), positions (B, N, 2) int (y, x)."""
        assert tokens.size(3) % 2 == 0 and positions.ndim == 3 and positions.shape[-1] == 2
        cos, sin = self._cos_sin(tokens.size(3) // 2, int(positions.max()) + 1, tokens.device, tokens.dtype)
        halves = []
        for part, pos1d in zip(tokens.chunk(2, dim=-1), (positions[..., 0], positions[..., 1])):
            c, s = cos[pos1d][:, None], sin[pos1d][:, None]
            halves.append(part * c + self._rotate_half(part) * s)
        return torch.cat(halves, dim=-1)


class PositionGetter:
    """(row, col) grid positions of the patches, int64, shape (b, h*w, 2)."""

    def __call__(self, b: int, h: int, w: int, device: torch.device) -> Tensor:
        grid = torch.cartesian_prod(torch.arange(h, device=device), torch.arange(w, device=device))
        return grid.view(1, h * w, 2).expand(b, -1, 2).clone()


class FlashAttention(nn.Module):
    """The encoder's attention (no RoPE, no q/k norm)."""

    def __init__(self, dim: int, num_heads: int = 8, qkv_bias: bool = True, proj_bias: bool = True) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.attn_drop = nn.Dropout(0.0)
        self.proj = nn.Linear(dim, dim, bias=proj_bias)
        self.proj_drop = nn.Dropout(0.0)

    def forward(self, x: Tensor, attn_bias: Tensor | None = None) -> Tensor:
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        x = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, N, C)
        return self.proj_drop(self.proj(x))


class FlashAttentionRope(nn.Module):
    """Decoder attention: fused qkv, per-head q/k LayerNorm, 2D RoPE, SDPA, proj."""

    def __init__(self, dim: int, num_heads: int = 8, qkv_bias: bool = False, proj_bias: bool = True,
                 attn_drop: float = 0.0, proj_drop: float = 0.0, qk_norm: bool = False,
                 norm_layer: type = nn.LayerNorm, rope: RoPE2D | None = None) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.scale = self.head_dim ** -0.5
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.attn_drop = nn.Dropout(attn_drop)
        self.proj = nn.Linear(dim, dim, bias=proj_bias)
        self.proj_drop = nn.Dropout(proj_drop)
        self.q_norm = norm_layer(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = norm_layer(self.head_dim) if qk_norm else nn.Identity()
        self.rope = rope

    def forward(self, x: Tensor, attn_bias: Tensor | None = None, xpos: Tensor | None = None) -> Tensor:
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads).transpose(1, 3)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]  # each (B, heads, N, head_dim)
        q, k = self.q_norm(q).to(v.dtype), self.k_norm(k).to(v.dtype)
        if self.rope is not None:
            q = self.rope(q, xpos)
            k = self.rope(k, xpos)
        if q.dtype == torch.bfloat16:
            backends = [SDPBackend.FLASH_ATTENTION]
        else:
            backends = [SDPBackend.MATH, SDPBackend.EFFICIENT_ATTENTION]
        with sdpa_kernel(backends):
            x = F.scaled_dot_product_attention(q, k, v)
        x = x.transpose(1, 2).reshape(B, N, C)
        return self.proj_drop(self.proj(x))


class BlockRope(nn.Module):
    """Pre-norm block: ``x + ls1(attn(norm1(x), xpos=xpos))``, then ``x + ls2(mlp(norm2(x)))``."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, init_values: float | None = None,
                 qk_norm: bool = False, rope: RoPE2D | None = None) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = FlashAttentionRope(dim, num_heads=num_heads, qkv_bias=True, proj_bias=True,
                                       qk_norm=qk_norm, rope=rope)
        self.ls1 = LayerScale(dim, init_values) if init_values else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values) if init_values else nn.Identity()

    def forward(self, x: Tensor, xpos: Tensor | None = None) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), xpos=xpos))
        return x + self.ls2(self.mlp(self.norm2(x)))


class Block(nn.Module):
    """Encoder block (no RoPE): ``x + ls1(attn(norm1(x)))``, then ``x + ls2(mlp(norm2(x)))``."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = FlashAttention(dim, num_heads)
        self.ls1 = LayerScale(dim, 1.0)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, 4 * dim)
        self.ls2 = LayerScale(dim, 1.0)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, embed_dim: int, in_chans: int = 3) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoVisionTransformer(nn.Module):
    """DINOv2-with-registers stand-in: [cls, 4 registers, patches] -> blocks -> norm."""

    def __init__(self, patch_size: int, embed_dim: int, depth: int, num_heads: int,
                 num_register_tokens: int = 4, patch_embed: str = "conv", stem_convs: int = 1) -> None:
        super().__init__()
        if patch_embed not in ("conv", "conv_stem", "conv_stem_pos"):
            raise ValueError(f"unknown patch_embed {patch_embed!r}; choose 'conv', 'conv_stem' or 'conv_stem_pos'")
        self.patch_size = patch_size
        self.num_register_tokens = num_register_tokens
        self.patch_embed = (PatchEmbed(patch_size, embed_dim) if patch_embed == "conv"
                            else ConvStem(patch_size, embed_dim, pos_embed=patch_embed == "conv_stem_pos",
                                          convs=stem_convs))
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_register_tokens, embed_dim))
        self.blocks = nn.ModuleList([Block(embed_dim, num_heads) for _ in range(depth)])
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        nn.init.normal_(self.cls_token, std=1e-6)
        nn.init.normal_(self.register_tokens, std=1e-6)

    def forward(self, x: Tensor, is_training: bool = False, return_stem: bool = False) -> dict[str, Tensor]:
        """``return_stem`` (a `ConvStem` only, as `Pi3` checks): the output also holds its half-resolution maps,
        ``stem_features``."""
        stem = None
        if return_stem:
            x, stem = self.patch_embed(x, return_features=True)
        else:
            x = self.patch_embed(x)
        n = x.shape[0]
        x = torch.cat([self.cls_token.expand(n, -1, -1), self.register_tokens.expand(n, -1, -1), x], dim=1)
        for blk in self.blocks:
            x = blk(x)
        x = self.norm(x)
        r = self.num_register_tokens
        out = {"x_norm_clstoken": x[:, 0], "x_norm_regtokens": x[:, 1:r + 1], "x_norm_patchtokens": x[:, r + 1:]}
        return out if stem is None else {**out, "stem_features": stem}


class TransformerDecoder(nn.Module):
    """Head trunk: Linear(in_dim -> dim), ``blocks`` of frame attention, Linear(dim -> out_dim)."""

    def __init__(self, in_dim: int, out_dim: int, dec_embed_dim: int = 512, depth: int = 5,
                 dec_num_heads: int = 8, rope: RoPE2D | None = None) -> None:
        super().__init__()
        self.projects = nn.Linear(in_dim, dec_embed_dim)
        self.blocks = nn.ModuleList([BlockRope(dec_embed_dim, dec_num_heads, rope=rope) for _ in range(depth)])
        self.linear_out = nn.Linear(dec_embed_dim, out_dim)

    def forward(self, hidden: Tensor, xpos: Tensor | None = None) -> Tensor:
        hidden = self.projects(hidden)
        for blk in self.blocks:
            hidden = blk(hidden, xpos=xpos)
        return self.linear_out(hidden)


class LinearPts3d(nn.Module):
    """Per-patch linear map to ``output_dim * patch**2`` values, pixel-shuffled to (B, H, W, output_dim).

    ``refine`` > 0 (not upstream's): the map gives that many channels per pixel to a `PixelRefine` over ``images``
    (``guide_chans`` channels: the image, and the stem's features under ``dense_skip``)."""

    def __init__(self, patch_size: int, dec_embed_dim: int, output_dim: int = 3, refine: int = 0,
                 guide_chans: int = 3) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Linear(dec_embed_dim, (refine or output_dim) * patch_size ** 2)
        self.refine = PixelRefine(refine, output_dim, image_chans=guide_chans) if refine else None

    def forward(self, decout: list, img_shape: tuple[int, int], images: Tensor | None = None) -> Tensor:
        H, W = img_shape
        tokens = decout[-1]
        feat = self.proj(tokens).transpose(-1, -2).reshape(tokens.shape[0], -1, H // self.patch_size,
                                                           W // self.patch_size)  # (B*N, C*p*p, h, w)
        feat = F.pixel_shuffle(feat, self.patch_size)  # (B*N, C, H, W)
        if self.refine is not None:
            if images is None:
                raise ValueError("a refined LinearPts3d needs the images it refines over")
            feat = self.refine(feat, images)
        return feat.permute(0, 2, 3, 1)  # (B*N, H, W, C)


class CameraHead(nn.Module):
    """Mean-pooled patch features -> MLP -> translation (3) + rotation (9, SVD-orthogonalised) -> 4x4."""

    def __init__(self, dim: int = 512) -> None:
        super().__init__()
        self.more_mlps = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim), nn.ReLU())
        self.fc_t = nn.Linear(dim, 3)
        self.fc_rot = nn.Linear(dim, 9)

    def forward(self, feat: Tensor, patch_h: int, patch_w: int) -> Tensor:
        feat = self.more_mlps(feat.mean(dim=1)).float()
        m = F.normalize(self.fc_rot(feat).reshape(-1, 3, 3), dim=-1).transpose(-1, -2)
        u, _, vh = torch.linalg.svd(m)
        v = vh.transpose(-1, -2)
        det = torch.det(v @ u.transpose(-1, -2))
        rot = torch.cat([v[:, :, :-1], v[:, :, -1:] * det.view(-1, 1, 1)], dim=2) @ u.transpose(-1, -2)
        pose = torch.zeros(feat.shape[0], 4, 4, device=feat.device)
        pose[:, :3, :3] = rot
        pose[:, :3, 3] = self.fc_t(feat)
        pose[:, 3, 3] = 1.0
        return pose


class Pi3(nn.Module):
    """Top model: ``encoder`` -> ``decoder`` (frame/global by parity) -> point / conf / camera heads."""

    image_mean: Tensor
    image_std: Tensor

    def __init__(self, pos_type: str = "rope100", decoder_size: str = "large", *, embed_dim: int = 1024,
                 num_heads: int = 16, dec_depth: int = 36, enc_depth: int = 24, head_depth: int = 5,
                 head_dim: int = 1024, head_heads: int = 16, num_register_tokens: int = 5,
                 patch_embed: str = "conv", stem_convs: int = 1, dense_refine: int = 0, dense_skip: bool = False) -> None:
        super().__init__()
        if decoder_size != "large" or not pos_type.startswith("rope"):
            raise NotImplementedError("like upstream, only decoder_size='large' with 'ropeF' positions is supported")
        if dec_depth < 2 or dec_depth % 2:
            raise ValueError("dec_depth must be even and >= 2 (frame/global pairs)")
        if dense_skip and (not dense_refine or patch_embed == "conv"):
            raise ValueError("dense_skip feeds the stem's features to the dense heads' refinement: it needs "
                             f"dense_refine > 0 and a convolutional stem (got dense_refine={dense_refine}, "
                             f"patch_embed={patch_embed!r})")
        self.dense_skip = dense_skip
        self.patch_size = 14
        self.pos_type = pos_type
        self.encoder = DinoVisionTransformer(14, embed_dim, enc_depth, num_heads, patch_embed=patch_embed,
                                             stem_convs=stem_convs)
        self.rope = RoPE2D(freq=float(pos_type[len("rope"):]))
        self.position_getter = PositionGetter()
        self.decoder = nn.ModuleList([BlockRope(embed_dim, num_heads, init_values=0.01, qk_norm=True, rope=self.rope)
                                      for _ in range(dec_depth)])
        self.dec_embed_dim = embed_dim
        self.patch_start_idx = num_register_tokens
        self.register_token = nn.Parameter(torch.randn(1, 1, num_register_tokens, embed_dim) * 1e-6)
        self.point_decoder = TransformerDecoder(2 * embed_dim, head_dim, head_dim, head_depth, head_heads, self.rope)
        stem = self.encoder.patch_embed
        guide = 3 + (stem.width if dense_skip and isinstance(stem, ConvStem) else 0)
        self.point_head = LinearPts3d(14, head_dim, 3, refine=dense_refine, guide_chans=guide)
        self.conf_decoder = TransformerDecoder(2 * embed_dim, head_dim, head_dim, head_depth, head_heads, self.rope)
        self.conf_head = LinearPts3d(14, head_dim, 1, refine=dense_refine, guide_chans=guide)
        cam_dim = max(head_dim // 2, 8)
        self.camera_decoder = TransformerDecoder(2 * embed_dim, cam_dim, head_dim, head_depth, head_heads, self.rope)
        self.camera_head = CameraHead(cam_dim)
        self.register_buffer("image_mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1))

    def decode(self, hidden: Tensor, N: int, H: int, W: int) -> tuple[Tensor, Tensor]:
        BN, _, _ = hidden.shape
        B = BN // N
        reg = self.register_token.repeat(B, N, 1, 1).reshape(B * N, *self.register_token.shape[-2:])
        hidden = torch.cat([reg, hidden], dim=1)
        hw = hidden.shape[1]
        pos = self.position_getter(B * N, H // self.patch_size, W // self.patch_size, hidden.device) + 1
        pos = torch.cat([torch.zeros(B * N, self.patch_start_idx, 2, dtype=pos.dtype, device=pos.device), pos], 1)
        last = []
        for i, blk in enumerate(self.decoder):
            if i % 2 == 0:  # frame attention
                pos, hidden = pos.reshape(B * N, hw, -1), hidden.reshape(B * N, hw, -1)
            else:  # global attention over all frames
                pos, hidden = pos.reshape(B, N * hw, -1), hidden.reshape(B, N * hw, -1)
            hidden = blk(hidden, xpos=pos)
            if i + 1 >= len(self.decoder) - 1:
                last.append(hidden.reshape(B * N, hw, -1))
        return torch.cat(last, dim=-1), pos.reshape(B * N, hw, -1)

    def forward(self, imgs: Tensor) -> dict[str, Tensor]:
        imgs = (imgs - self.image_mean) / self.image_std
        B, N, C, H, W = imgs.shape
        patch_h, patch_w = H // self.patch_size, W // self.patch_size
        encoded = self.encoder(imgs.reshape(B * N, C, H, W), is_training=True, return_stem=self.dense_skip)
        hidden, pos = self.decode(encoded["x_norm_patchtokens"], N, H, W)
        s = self.patch_start_idx
        point_hidden = self.point_decoder(hidden, xpos=pos).float()
        conf_hidden = self.conf_decoder(hidden, xpos=pos).float()
        camera_hidden = self.camera_decoder(hidden, xpos=pos).float()
        guide = imgs.reshape(B * N, C, H, W)  # what a refined dense head sees beside its own channels
        if self.dense_skip:  # the stem's half-resolution maps as well, upsampled to the pixels
            stem = F.interpolate(encoded["stem_features"], size=(H, W), mode="bilinear", align_corners=False)
            guide = torch.cat([guide, stem.to(guide.dtype)], dim=1)  # (B*N, 3 + width, H, W)
        ret = self.point_head([point_hidden[:, s:]], (H, W), images=guide).reshape(B, N, H, W, -1)
        xy, z = ret.split([2, 1], dim=-1)
        z = torch.exp(z)
        local_points = torch.cat([xy * z, z], dim=-1)
        conf = self.conf_head([conf_hidden[:, s:]], (H, W), images=guide).reshape(B, N, H, W, -1)
        camera_poses = self.camera_head(camera_hidden[:, s:], patch_h, patch_w).reshape(B, N, 4, 4)
        homog = torch.cat([local_points, torch.ones_like(local_points[..., :1])], dim=-1)
        points = torch.einsum("bnij,bnhwj->bnhwi", camera_poses, homog)[..., :3]
        return {"points": points, "local_points": local_points, "conf": conf, "camera_poses": camera_poses}


def tiny(seed: int | None = 0) -> Pi3:
    """Tiny Pi3 twin: dim 64, 4 heads of 16, decoder depth 4 (global at 1, 3), encoder 1 block, heads 1 block."""
    if seed is not None:
        torch.manual_seed(seed)
    return Pi3(embed_dim=64, num_heads=4, dec_depth=4, enc_depth=1, head_depth=1, head_dim=64, head_heads=4).eval()
