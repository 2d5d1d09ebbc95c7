"""Structural twin of VGGT (facebookresearch/vggt @ 44b3afbd) for tests, demos and benchmarks; pure torch.

Same class names (``VGGT``, ``Aggregator``, ``Block``, ``Attention``, ``MemEffAttention``,
``RotaryPositionEmbedding2D``, ``PositionGetter``, ``PatchEmbed``, ``CameraHead``, ``DPTHead``), module
paths (``aggregator.global_blocks.{i}.attn``, ``aggregator.frame_blocks``, ``aggregator.patch_embed``,
``aggregator.rope``, ``camera_head.trunk.{i}.attn`` which reuses ``Attention``; the DINOv2 encoder uses
the subclass ``MemEffAttention``: find targets by path, not class), attention attributes, q/k norms
(``nn.Identity`` when off), qkv row order ``[q | k | v]`` and call conventions: ``attn(x, pos=pos)`` is
always keyword; the aggregator calls ``block(tokens, pos=pos)`` in eval and
``checkpoint(block, tokens, pos, use_reentrant=False)`` (positional) in train mode. Tokens per frame are
``[camera, 4 registers, patches]`` (``patch_start_idx`` 5); RoPE positions are int64 (row+1, col+1) for
patches and (0, 0) for special tokens. The aggregator (conv or ``dinov2_vitl14_reg`` encoder) has
upstream's state-dict keys and numerics. Images (B,S,3,H,W) or (S,3,H,W) in [0, 1], H, W multiples of 14;
outputs ``pose_enc`` (B,S,9), ``pose_enc_list``, ``depth`` (B,S,H,W,1), ``depth_conf`` (B,S,H,W),
``world_points`` (B,S,H,W,3), ``world_points_conf``, ``images`` (eval only).

Simplified: dense heads are per-patch linear decoders (not DPT), the camera head's pose branch is one
Linear, there is no track head, and the twin adds ``depth``/``num_heads``/``patch_embed``/
``camera_heads``/``camera_trunk_depth``/``camera_fl_act``/``intermediate_layer_idx`` constructor arguments
that upstream ``VGGT`` hard-codes (``camera_fl_act`` is upstream ``CameraHead``'s ``fl_act``: "relu" there;
the trained teacher takes "exp", as a field of view stuck below zero under a ReLU never recovers).
``patch_embed="conv_stem"`` is `primeify.twins.stem.ConvStem` (the teachers' stand-in for a pretrained
encoder; ``stem_convs`` its convolutions; with ``encoder_depth`` > 0 a DINOv2-style encoder of that many blocks
runs over the stem's tokens, as upstream's encoder is a ViT, with the keys of Pi3's twin's ``encoder``), and
``Aggregator.checkpointing = False`` skips the activation recomputation in training. Options for training
teachers, off by default: ``dense_refine`` (the dense heads end in `primeify.twins.refine.PixelRefine`) and
``camera_patch_mean`` (the camera head also reads the mean patch token).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from .refine import PixelRefine
from .stem import ConvStem

_RESNET_MEAN = (0.485, 0.456, 0.406)
_RESNET_STD = (0.229, 0.224, 0.225)
_DINO_DIMS = {"dinov2_vits14_reg": (384, 12, 6), "dinov2_vitb14_reg": (768, 12, 12),
              "dinov2_vitl14_reg": (1024, 24, 16)}  # giant2 (SwiGLU FFN) is not twinned


class Mlp(nn.Module):
    def __init__(self, in_features: int, hidden_features: int, out_features: int | None = None,
                 bias: bool = True) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features, bias=bias)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features, out_features or in_features, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_values: float = 1e-5) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class PatchEmbed(nn.Module):
    """(N, 3, H, W) -> (N, H/p * W/p, D) with a strided convolution ``proj``."""

    def __init__(self, img_size: int = 518, patch_size: int = 14, in_chans: int = 3, embed_dim: int = 1024) -> None:
        super().__init__()
        self.img_size, self.patch_size = (img_size, img_size), (patch_size, patch_size)
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        p = self.patch_size[0]
        if x.shape[-2] % p or x.shape[-1] % p:
            raise ValueError(f"image size {tuple(x.shape[-2:])} is not a multiple of the patch size {p}")
        return self.proj(x).flatten(2).transpose(1, 2)


class PositionGetter:
    """Row-major (row, col) integer grid per frame, shape (batch, h*w, 2), cached per grid size."""

    def __init__(self) -> None:
        self.position_cache: dict[tuple[int, int], Tensor] = {}

    def __call__(self, batch_size: int, height: int, width: int, device: torch.device) -> Tensor:
        if (height, width) not in self.position_cache:
            rows = torch.arange(height, device=device).repeat_interleave(width)
            cols = torch.arange(width, device=device).repeat(height)
            self.position_cache[height, width] = torch.stack([rows, cols], dim=-1)
        grid = self.position_cache[height, width].to(device)
        return grid.unsqueeze(0).expand(batch_size, -1, -1).clone()


class RotaryPositionEmbedding2D(nn.Module):
    """2D RoPE: first half of each head's channels rotated by row (pos[..., 0]), second half by column.

    Within each half (width d) the rotation is "rotate-half" style with ``inv_freq = base ** -(2i/d)``,
    angles concatenated twice; cos/sin tables are cast to the token dtype before use, like upstream.
    """

    def __init__(self, frequency: float = 100.0, scaling_factor: float = 1.0) -> None:
        super().__init__()
        self.base_frequency = frequency
        self.scaling_factor = scaling_factor
        self.frequency_cache: dict[tuple, tuple[Tensor, Tensor]] = {}

    def _tables(self, dim: int, length: int, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        key = (dim, length, device, dtype)
        if key not in self.frequency_cache:
            inv_freq = self.base_frequency ** (-torch.arange(0, dim, 2, device=device).float() / dim)
            angles = torch.outer(torch.arange(length, device=device, dtype=torch.float32), inv_freq).to(dtype)
            angles = torch.cat([angles, angles], dim=-1)
            self.frequency_cache[key] = (angles.cos().to(dtype), angles.sin().to(dtype))
        return self.frequency_cache[key]

    @staticmethod
    def _rotate_half(x: Tensor) -> Tensor:
        a, b = x.chunk(2, dim=-1)
        return torch.cat([-b, a], dim=-1)

    def forward(self, tokens: Tensor, positions: Tensor) -> Tensor:
        """tokens (B, heads, N, head_dim), positions (B, N, 2) int64 -> same shape as tokens."""
        if tokens.shape[-1] % 4 or positions.ndim != 3 or positions.shape[-1] != 2:
            raise ValueError("RoPE needs head_dim % 4 == 0 and positions of shape (B, N, 2)")
        cos_t, sin_t = self._tables(tokens.shape[-1] // 2, int(positions.max()) + 1, tokens.device, tokens.dtype)
        halves = []
        for half, coord in zip(tokens.chunk(2, dim=-1), (positions[..., 0], positions[..., 1])):
            cos, sin = F.embedding(coord, cos_t)[:, None], F.embedding(coord, sin_t)[:, None]
            halves.append(half * cos + self._rotate_half(half) * sin)
        return torch.cat(halves, dim=-1)


class Attention(nn.Module):
    """Fused qkv -> per-head q/k LayerNorm -> optional 2D RoPE -> SDPA -> proj, as upstream."""

    def __init__(self, dim: int, num_heads: int = 8, qkv_bias: bool = True, proj_bias: bool = True,
                 attn_drop: float = 0.0, proj_drop: float = 0.0, norm_layer: type = nn.LayerNorm,
                 qk_norm: bool = False, fused_attn: bool = True, rope: nn.Module | None = None) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError("dim should be divisible by num_heads")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.scale = self.head_dim ** -0.5
        self.fused_attn = fused_attn
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.q_norm = norm_layer(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = norm_layer(self.head_dim) if qk_norm else nn.Identity()
        self.attn_drop = nn.Dropout(attn_drop)
        self.proj = nn.Linear(dim, dim, bias=proj_bias)
        self.proj_drop = nn.Dropout(proj_drop)
        self.rope = rope

    def forward(self, x: Tensor, pos: Tensor | None = None) -> Tensor:
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None:
            q, k = self.rope(q, pos), self.rope(k, pos)
        if self.fused_attn:
            x = F.scaled_dot_product_attention(q, k, v, dropout_p=self.attn_drop.p if self.training else 0.0)
        else:
            x = self.attn_drop((q * self.scale @ k.transpose(-2, -1)).softmax(dim=-1)) @ v
        return self.proj_drop(self.proj(x.transpose(1, 2).reshape(B, N, C)))


class MemEffAttention(Attention):
    """The encoder's attention subclass (upstream: xFormers path, falls back to ``Attention``)."""

    # upstream's signature: attn_bias comes before pos
    def forward(self, x: Tensor, attn_bias: Tensor | None = None, pos: Tensor | None = None) -> Tensor:  # type: ignore[override]
        if attn_bias is not None or pos is not None:
            raise ValueError("MemEffAttention twin supports neither attn_bias nor pos")
        return super().forward(x)


class Block(nn.Module):
    """Pre-norm block: ``x + ls1(attn(norm1(x), pos=pos))`` then ``x + ls2(mlp(norm2(x)))``."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, qkv_bias: bool = True,
                 proj_bias: bool = True, ffn_bias: bool = True, init_values: float | None = None,
                 attn_class: type = Attention, qk_norm: bool = False, fused_attn: bool = True,
                 rope: nn.Module | None = None, norm_eps: float = 1e-5) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = attn_class(dim, num_heads=num_heads, qkv_bias=qkv_bias, proj_bias=proj_bias,
                               qk_norm=qk_norm, fused_attn=fused_attn, rope=rope)
        self.ls1 = LayerScale(dim, init_values) if init_values else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), bias=ffn_bias)
        self.ls2 = LayerScale(dim, init_values) if init_values else nn.Identity()

    def forward(self, x: Tensor, pos: Tensor | None = None) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), pos=pos))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoVisionTransformer(nn.Module):
    """DINOv2-with-registers stand-in encoder; ``forward`` returns ``{"x_norm_patchtokens": ...}``."""

    def __init__(self, img_size: int, patch_size: int, embed_dim: int, depth: int, num_heads: int,
                 num_register_tokens: int = 4, stem: nn.Module | None = None) -> None:
        """``stem``: a `ConvStem` in place of the patch embedding, the learned position embedding and the mask
        token (the trained teachers' encoder, Pi3's twin's ``encoder`` key for key)."""
        super().__init__()
        self.patch_size = patch_size
        self.patch_embed: nn.Module = stem if stem is not None else PatchEmbed(img_size, patch_size, 3, embed_dim)
        grid = img_size // patch_size
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = (nn.Parameter(torch.randn(1, grid * grid + 1, embed_dim) * 0.02) if stem is None
                          else None)
        self.register_tokens = nn.Parameter(torch.randn(1, num_register_tokens, embed_dim) * 1e-6)
        self.blocks = nn.ModuleList(Block(embed_dim, num_heads, init_values=1.0, attn_class=MemEffAttention,
                                          norm_eps=1e-6) for _ in range(depth))
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        if stem is None:
            self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))
        self.checkpointing = True

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        h, w = x.shape[-2] // self.patch_size, x.shape[-1] // self.patch_size
        tokens = self.patch_embed(x)
        cls: Tensor = self.cls_token
        if self.pos_embed is not None:
            m = int(math.sqrt(self.pos_embed.shape[1] - 1))
            grid = self.pos_embed[:, 1:]
            if (h, w) != (m, m):  # bicubic, antialiased, to the exact grid size (VGGT's encoder settings)
                grid = grid.float().reshape(1, m, m, -1).permute(0, 3, 1, 2)
                grid = F.interpolate(grid, size=(h, w), mode="bicubic", antialias=True).flatten(2).transpose(1, 2)
            tokens = tokens + grid.to(tokens.dtype)
            cls = cls + self.pos_embed[:, :1]
        n = tokens.shape[0]
        tokens = torch.cat([cls.expand(n, -1, -1), self.register_tokens.expand(n, -1, -1), tokens], dim=1)
        for blk in self.blocks:
            tokens = checkpoint(blk, tokens, use_reentrant=False) if self.training and self.checkpointing else blk(tokens)
        return {"x_norm_patchtokens": self.norm(tokens)[:, 1 + self.register_tokens.shape[1]:]}


def slice_expand_and_flatten(token: Tensor, B: int, S: int) -> Tensor:
    """(1, 2, X, C) -> (B*S, X, C): slot 0 for the first frame, slot 1 for every other frame."""
    first = token[:, :1].expand(B, 1, *token.shape[2:])
    rest = token[:, 1:].expand(B, S - 1, *token.shape[2:])
    return torch.cat([first, rest], dim=1).reshape(B * S, *token.shape[2:])


class Aggregator(nn.Module):
    """Alternating frame / global attention over ``[camera, registers, patches]`` tokens of each frame."""

    _resnet_mean: Tensor
    _resnet_std: Tensor

    def __init__(self, img_size: int = 518, patch_size: int = 14, embed_dim: int = 1024, depth: int = 24,
                 num_heads: int = 16, mlp_ratio: float = 4.0, num_register_tokens: int = 4,
                 qkv_bias: bool = True, proj_bias: bool = True, ffn_bias: bool = True,
                 patch_embed: str = "dinov2_vitl14_reg", aa_order: Sequence[str] = ("frame", "global"),
                 aa_block_size: int = 1, qk_norm: bool = True, rope_freq: int = 100,
                 init_values: float = 0.01, stem_convs: int = 1, encoder_depth: int = 0) -> None:
        super().__init__()
        if encoder_depth and not patch_embed.startswith("conv_stem"):
            raise ValueError(f"encoder_depth={encoder_depth} puts blocks over a convolutional stem; patch_embed "
                             f"{patch_embed!r} is not one (use 'conv_stem' or 'conv_stem_pos')")
        if patch_embed.startswith("conv_stem"):  # the trained teachers' encoder (`primeify.twins.stem`)
            stem = ConvStem(patch_size, embed_dim, pos_embed=patch_embed == "conv_stem_pos", convs=stem_convs)
            self.patch_embed: nn.Module = (DinoVisionTransformer(img_size, patch_size, embed_dim, encoder_depth,
                                                                 num_heads, num_register_tokens, stem=stem)
                                           if encoder_depth else stem)
        elif "conv" in patch_embed:
            self.patch_embed = PatchEmbed(img_size, patch_size, 3, embed_dim)
        elif patch_embed in _DINO_DIMS:
            dim, enc_depth, enc_heads = _DINO_DIMS[patch_embed]
            if dim != embed_dim:
                raise ValueError(f"{patch_embed} produces {dim}-d tokens but embed_dim={embed_dim}; use 'conv'")
            self.patch_embed = DinoVisionTransformer(img_size, patch_size, dim, enc_depth, enc_heads,
                                                     num_register_tokens)
        else:
            raise ValueError(f"unknown patch_embed {patch_embed!r}")
        if depth % aa_block_size:
            raise ValueError(f"depth ({depth}) must be divisible by aa_block_size ({aa_block_size})")
        self.rope = RotaryPositionEmbedding2D(frequency=rope_freq) if rope_freq > 0 else None
        self.position_getter = PositionGetter() if self.rope is not None else None

        def make() -> nn.ModuleList:
            return nn.ModuleList(Block(embed_dim, num_heads, mlp_ratio, qkv_bias, proj_bias, ffn_bias,
                                       init_values=init_values, qk_norm=qk_norm, rope=self.rope)
                                 for _ in range(depth))

        self.frame_blocks, self.global_blocks = make(), make()
        self.depth, self.aa_order, self.patch_size = depth, list(aa_order), patch_size
        self.aa_block_size, self.aa_block_num = aa_block_size, depth // aa_block_size
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, embed_dim) * 1e-6)
        self.register_token = nn.Parameter(torch.randn(1, 2, num_register_tokens, embed_dim) * 1e-6)
        self.patch_start_idx = 1 + num_register_tokens
        self.register_buffer("_resnet_mean", torch.tensor(_RESNET_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("_resnet_std", torch.tensor(_RESNET_STD).view(1, 1, 3, 1, 1), persistent=False)
        self.use_reentrant = False
        self.checkpointing = True  # upstream always recomputes in training; small models need not

    def forward(self, images: Tensor) -> tuple[list[Tensor], int]:
        """images (B, S, 3, H, W) in [0, 1] -> (list of depth tensors (B, S, P, 2C), patch_start_idx)."""
        B, S, C_in, H, W = images.shape
        if C_in != 3:
            raise ValueError(f"Expected 3 input channels, got {C_in}")
        x = ((images - self._resnet_mean) / self._resnet_std).reshape(B * S, C_in, H, W)
        patches = self.patch_embed(x)
        if isinstance(patches, dict):
            patches = patches["x_norm_patchtokens"]
        tokens = torch.cat([slice_expand_and_flatten(self.camera_token, B, S),
                            slice_expand_and_flatten(self.register_token, B, S), patches], dim=1)
        pos = None
        if self.position_getter is not None:  # with the RoPE
            pos = self.position_getter(B * S, H // self.patch_size, W // self.patch_size, images.device) + 1
            special = torch.zeros(B * S, self.patch_start_idx, 2, dtype=pos.dtype, device=pos.device)
            pos = torch.cat([special, pos], dim=1)
        _, P, C = tokens.shape
        idx = {"frame": 0, "global": 0}
        outputs: list[Tensor] = []
        for _ in range(self.aa_block_num):
            inter: dict[str, list[Tensor]] = {}
            for kind in self.aa_order:
                if kind not in idx:
                    raise ValueError(f"Unknown attention type: {kind}")
                shape = (B * S, P, C) if kind == "frame" else (B, S * P, C)
                tokens = tokens.reshape(shape)
                p = None if pos is None else pos.reshape(*shape[:2], 2)
                blocks = self.frame_blocks if kind == "frame" else self.global_blocks
                inter[kind] = []
                for _ in range(self.aa_block_size):
                    blk = blocks[idx[kind]]
                    if self.training and self.checkpointing:
                        tokens = checkpoint(blk, tokens, p, use_reentrant=self.use_reentrant)
                    else:
                        tokens = blk(tokens, pos=p)
                    idx[kind] += 1
                    inter[kind].append(tokens.reshape(B, S, P, C))
            for f_tok, g_tok in zip(inter["frame"], inter["global"]):
                outputs.append(torch.cat([f_tok, g_tok], dim=-1))
        return outputs, self.patch_start_idx


class CameraHead(nn.Module):
    """Iterative pose refinement on the camera tokens of the last layer; trunk of ``Block``/``Attention``."""

    def __init__(self, dim_in: int = 2048, trunk_depth: int = 4, num_heads: int = 16, mlp_ratio: int = 4,
                 init_values: float = 0.01, fl_act: str = "relu", patch_mean_from: int | None = None) -> None:
        """``patch_mean_from`` (not upstream's): add the mean of the tokens from that index on (the patches) to
        each frame's camera token before the trunk."""
        super().__init__()
        if fl_act not in ("relu", "exp"):
            raise ValueError(f"fl_act {fl_act!r}: the twin has 'relu' (upstream's default) and 'exp'")
        self.target_dim, self.fl_act, self.patch_mean_from = 9, fl_act, patch_mean_from
        self.trunk = nn.Sequential(*[Block(dim_in, num_heads, mlp_ratio, init_values=init_values)
                                     for _ in range(trunk_depth)])
        self.token_norm, self.trunk_norm = nn.LayerNorm(dim_in), nn.LayerNorm(dim_in)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, self.target_dim))
        self.embed_pose = nn.Linear(self.target_dim, dim_in)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim_in, 3 * dim_in))
        self.adaln_norm = nn.LayerNorm(dim_in, elementwise_affine=False, eps=1e-6)
        self.pose_branch = nn.Linear(dim_in, self.target_dim)

    def forward(self, aggregated_tokens_list: list[Tensor], num_iterations: int = 4) -> list[Tensor]:
        last = aggregated_tokens_list[-1]  # (B, S, P, C)
        camera = last[:, :, 0] if self.patch_mean_from is None else last[:, :, 0] + last[:, :, self.patch_mean_from:].mean(2)
        tokens = self.token_norm(camera)  # (B, S, C)
        B, S, _ = tokens.shape
        pred: Tensor | None = None
        preds: list[Tensor] = []
        for _ in range(num_iterations):
            cond = self.embed_pose(self.empty_pose_tokens.expand(B, S, -1) if pred is None else pred.detach())
            shift, scale, gate = self.poseLN_modulation(cond).chunk(3, dim=-1)
            x = gate * (self.adaln_norm(tokens) * (1 + scale) + shift) + tokens
            delta = self.pose_branch(self.trunk_norm(self.trunk(x)))
            pred = delta if pred is None else pred + delta
            fov = F.relu(pred[..., 7:]) if self.fl_act == "relu" else torch.exp(pred[..., 7:])
            preds.append(torch.cat([pred[..., :7], fov], dim=-1))
        return preds


class DPTHead(nn.Module):
    """Simplified dense head: LayerNorm + Linear per chosen layer, summed, then a per-patch pixel decoder."""

    def __init__(self, dim_in: int, patch_size: int = 14, output_dim: int = 4, activation: str = "inv_log",
                 intermediate_layer_idx: Sequence[int] = (4, 11, 17, 23), features: int = 64, refine: int = 0) -> None:
        """``refine`` > 0: the decoder gives that many channels per pixel to a `PixelRefine` over the image."""
        super().__init__()
        self.patch_size, self.activation = patch_size, activation
        self.intermediate_layer_idx = list(intermediate_layer_idx)
        self.norm = nn.LayerNorm(dim_in)
        self.projects = nn.ModuleList(nn.Linear(dim_in, features) for _ in self.intermediate_layer_idx)
        self.decoder = nn.Linear(features, (refine or output_dim) * patch_size * patch_size)
        self.refine = PixelRefine(refine, output_dim) if refine else None

    def forward(self, aggregated_tokens_list: list[Tensor], images: Tensor, patch_start_idx: int,
                frames_chunk_size: int | None = 8) -> tuple[Tensor, Tensor]:
        """As upstream: ``frames_chunk_size`` frames at a time (None or 0: all at once) bound the decoder's memory."""
        S = images.shape[1]
        if not frames_chunk_size or S <= frames_chunk_size:
            return self._forward(aggregated_tokens_list, images, patch_start_idx)
        chunks = [self._forward([t if t is None else t[:, i:i + frames_chunk_size] for t in aggregated_tokens_list],
                                images[:, i:i + frames_chunk_size], patch_start_idx)
                  for i in range(0, S, frames_chunk_size)]
        return torch.cat([c[0] for c in chunks], dim=1), torch.cat([c[1] for c in chunks], dim=1)

    def _forward(self, aggregated_tokens_list: list[Tensor], images: Tensor,
                 patch_start_idx: int) -> tuple[Tensor, Tensor]:
        B, S, _, H, W = images.shape
        feat = sum(proj(self.norm(aggregated_tokens_list[i][:, :, patch_start_idx:]))
                   for proj, i in zip(self.projects, self.intermediate_layer_idx))
        h, w, p = H // self.patch_size, W // self.patch_size, self.patch_size
        out = self.decoder(feat).reshape(B * S, h, w, -1).permute(0, 3, 1, 2)  # (B*S, C*p*p, h, w)
        out = F.pixel_shuffle(out, p)  # (B*S, C, H, W)
        if self.refine is not None:
            out = self.refine(out, images.reshape(B * S, -1, H, W))
        out = out.reshape(B, S, -1, h * p, w * p).permute(0, 1, 3, 4, 2)  # (B, S, H, W, C)
        xyz, conf = out[..., :-1], out[..., -1]
        xyz = torch.exp(xyz) if self.activation == "exp" else torch.sign(xyz) * torch.expm1(xyz.abs())
        return xyz, 1 + conf.exp()


class VGGT(nn.Module):
    """Top model: ``aggregator`` + ``camera_head`` / ``depth_head`` / ``point_head`` (no track head)."""

    def __init__(self, img_size: int = 518, patch_size: int = 14, embed_dim: int = 1024,
                 enable_camera: bool = True, enable_point: bool = True, enable_depth: bool = True,
                 enable_track: bool = False, *, depth: int = 24, num_heads: int = 16,
                 patch_embed: str = "dinov2_vitl14_reg", camera_heads: int = 16, camera_trunk_depth: int = 4,
                 camera_fl_act: str = "relu", intermediate_layer_idx: Sequence[int] | None = None,
                 dense_refine: int = 0, camera_patch_mean: bool = False, stem_convs: int = 1,
                 encoder_depth: int = 0) -> None:
        super().__init__()
        if enable_track:
            raise NotImplementedError("the VGGT twin has no track head; pass enable_track=False")
        self.aggregator = Aggregator(img_size, patch_size, embed_dim, depth, num_heads, patch_embed=patch_embed,
                                     stem_convs=stem_convs, encoder_depth=encoder_depth)
        layers = intermediate_layer_idx or ((4, 11, 17, 23) if depth == 24 else
                                            [max(0, int(depth * f) - 1) for f in (0.25, 0.5, 0.75, 1.0)])
        dim2 = 2 * embed_dim
        self.camera_head = (CameraHead(dim2, trunk_depth=camera_trunk_depth, num_heads=camera_heads,
                                       fl_act=camera_fl_act,
                                       patch_mean_from=self.aggregator.patch_start_idx if camera_patch_mean else None)
                            if enable_camera else None)
        self.point_head = DPTHead(dim2, patch_size, 4, "inv_log", layers, refine=dense_refine) if enable_point else None
        self.depth_head = DPTHead(dim2, patch_size, 2, "exp", layers, refine=dense_refine) if enable_depth else None
        self.track_head = None

    def forward(self, images: Tensor, query_points: Tensor | None = None) -> dict[str, object]:
        if query_points is not None:
            raise NotImplementedError("the VGGT twin does not track query points")
        if images.dim() == 4:
            images = images.unsqueeze(0)
        tokens, patch_start_idx = self.aggregator(images)
        out: dict[str, object] = {}
        if self.camera_head is not None:
            pose_enc_list = self.camera_head(tokens)
            out["pose_enc"], out["pose_enc_list"] = pose_enc_list[-1], pose_enc_list
        if self.depth_head is not None:
            out["depth"], out["depth_conf"] = self.depth_head(tokens, images, patch_start_idx)
        if self.point_head is not None:
            out["world_points"], out["world_points_conf"] = self.point_head(tokens, images, patch_start_idx)
        if not self.training:
            out["images"] = images
        return out


def tiny(img_size: int = 56, seed: int | None = 0) -> VGGT:
    """A ~0.3 M-parameter VGGT twin: embed_dim 64, 4 heads of 16, depth 2, conv patch embed, eval mode."""
    if seed is not None:
        torch.manual_seed(seed)
    return VGGT(img_size=img_size, embed_dim=64, depth=2, num_heads=4, patch_embed="conv",
                camera_heads=4).eval()
