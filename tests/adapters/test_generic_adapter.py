"""The generic adapter on a timm-style ViT (the structure of timm's ``Attention``, written here)."""

import re

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.testing import assert_close

import primeify
from primeify.errors import UnsupportedModuleError


class TimmStyleAttention(nn.Module):
    def __init__(self, dim: int, num_heads: int = 4, qk_norm: bool = False) -> None:
        super().__init__()
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        self.scale = self.head_dim**-0.5
        self.fused_attn = True
        self.qkv = nn.Linear(dim, dim * 3, bias=False)
        self.q_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.attn_drop = nn.Dropout(0.0)
        self.proj = nn.Linear(dim, dim)
        self.proj_drop = nn.Dropout(0.0)

    def forward(self, x: Tensor, attn_mask: Tensor | None = None) -> Tensor:
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        x = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        return self.proj_drop(self.proj(x.transpose(1, 2).reshape(B, N, C)))


class TimmStyleBlock(nn.Module):
    def __init__(self, dim: int, qk_norm: bool) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = TimmStyleAttention(dim, qk_norm=qk_norm)
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(self, x: Tensor, attn_mask: Tensor | None = None) -> Tensor:
        x = x + self.attn(self.norm1(x), attn_mask=attn_mask)
        return x + self.mlp(self.norm2(x))


class TimmStyleViT(nn.Module):
    def __init__(self, dim: int = 32, depth: int = 3, qk_norm: bool = True) -> None:
        super().__init__()
        self.patch_embed = nn.Linear(48, dim)
        self.blocks = nn.Sequential(*(TimmStyleBlock(dim, qk_norm) for _ in range(depth)))
        self.norm = nn.LayerNorm(dim)

    def forward(self, patches: Tensor, attn_mask: Tensor | None = None) -> Tensor:
        x = self.patch_embed(patches)
        for block in self.blocks:
            x = block(x, attn_mask=attn_mask)
        return self.norm(x)


@pytest.mark.parametrize("qk_norm", [True, False])
def test_generic_wraps_a_timm_style_vit_exactly(qk_norm):
    torch.manual_seed(0)
    model = TimmStyleViT(qk_norm=qk_norm).eval()
    x = torch.randn(2, 20, 48)
    with torch.no_grad():
        before = model(x)
    primeify.wrap(model, "generic", config={"targets": [r"re:blocks\.\d+\.attn"]})
    assert list(primeify.prime_layers(model)) == ["blocks.0.attn", "blocks.1.attn", "blocks.2.attn"]
    with torch.no_grad():
        assert_close(model(x), before, atol=1e-6, rtol=0)
        primeify.set_policy(model, "fixed", fractions=(0.25, 0.5, 0.25))
        routed = model(x)
    assert routed.shape == before.shape and not torch.allclose(routed, before, atol=1e-4)
    assert [r["exact"] for r in primeify.routing_report(model)] == [2, 2, 2]  # 1 of 4 heads x 2 samples


def test_generic_passes_the_mask_to_exact_attention_and_refuses_routing_with_one():
    torch.manual_seed(0)
    model = TimmStyleViT().eval()
    x = torch.randn(1, 12, 48)
    mask = torch.ones(12, 12, dtype=torch.bool).tril()
    with torch.no_grad():
        before = model(x, attn_mask=mask)
        primeify.wrap(model, "generic", config={"targets": ["blocks.1.attn"]})
        assert_close(model(x, attn_mask=mask), before, atol=1e-6, rtol=0)
        primeify.set_policy(model, "routed")
        with pytest.raises(NotImplementedError, match="attention mask"):
            model(x, attn_mask=mask)


def test_generic_has_no_built_in_model_and_says_how_to_use_the_python_api():
    from primeify import NoBuiltinModelError
    from primeify.adapters import get_adapter
    from primeify.teachers.source import resolve_teacher

    with pytest.raises(NoBuiltinModelError, match=r"no built-in architecture.*primeify\.wrap\(model, 'generic'"):
        resolve_teacher(get_adapter("generic"))  # what a command without --weights builds
    with pytest.raises(NoBuiltinModelError, match=r"examples/distill_your_model\.py"):
        resolve_teacher(get_adapter("generic"), "model.pt")
    assert not hasattr(get_adapter("generic"), "build")  # surgery only: no stubs that raise


class TimmLikeAttention(nn.Module):
    """timm's `Attention` recipe (layers/attention.py): optional qk_norm, scale_norm and gate, is_causal."""

    def __init__(self, dim=32, num_heads=4, scale_norm=False, gated=False):
        super().__init__()
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        self.scale = self.head_dim ** -0.5
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm, self.k_norm = nn.LayerNorm(self.head_dim), nn.LayerNorm(self.head_dim)
        self.attn_drop = nn.Dropout(0.0)
        self.norm = nn.LayerNorm(dim) if scale_norm else nn.Identity()
        self.gate = nn.Linear(dim, dim) if gated else None
        self.proj, self.proj_drop = nn.Linear(dim, dim), nn.Dropout(0.0)

    def forward(self, x, attn_mask=None, is_causal=False):
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)  # (B, H, N, d)
        q, k = self.q_norm(q), self.k_norm(k)
        y = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, is_causal=is_causal)
        y = y.transpose(1, 2).reshape(B, N, C)
        if self.gate is not None:
            y = y * torch.sigmoid(self.gate(x))
        return self.proj_drop(self.proj(self.norm(y)))


class TimmLikeModel(nn.Module):
    def __init__(self, **kwargs):
        super().__init__()
        self.blocks = nn.ModuleList(nn.ModuleDict({"attn": TimmLikeAttention(**kwargs)}) for _ in range(2))

    def forward(self, x, is_causal=False):
        for block in self.blocks:
            x = x + block["attn"](x, is_causal=is_causal)
        return x


@pytest.mark.parametrize("kwargs,child", [({"scale_norm": True}, "`norm` (LayerNorm)"),
                                          ({"gated": True}, "`gate` (Linear)")])
def test_a_child_the_routed_path_would_skip_is_refused_at_wrap_time(kwargs, child):
    model = TimmLikeModel(**kwargs)
    with pytest.raises(UnsupportedModuleError, match=re.escape(f"child module(s) {child} are not part of the recipe")):
        primeify.wrap(model, "generic", config={"targets": [r"re:blocks\.\d+\.attn"]})
    assert not hasattr(model, "primeify_state") and isinstance(model.blocks[0]["attn"], TimmLikeAttention)


def test_exact_runs_the_original_module_even_for_what_the_spec_does_not_model():
    torch.manual_seed(0)
    model = TimmLikeModel().eval()
    x = torch.randn(2, 12, 32)
    with torch.no_grad():
        want = model(x, is_causal=True)
        primeify.wrap(model, "generic", config={"targets": [r"re:blocks\.\d+\.attn"]})
        primeify.set_policy(model, "exact")
        torch.testing.assert_close(model(x, is_causal=True), want, atol=0, rtol=0)
        primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))
        with pytest.raises(UnsupportedModuleError, match="routing cannot honour is_causal=True"):
            model(x, is_causal=True)
        assert torch.isfinite(model(x)).all()  # the default is_causal=False routes
