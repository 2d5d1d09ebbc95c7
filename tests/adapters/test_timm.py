"""The generic adapter on real timm models (random weights): exact where the spec can be, refused clearly where not."""

import re

import pytest
import timm
import torch
from timm.layers import Attention
from torch import nn
from torch.testing import assert_close

import primeify
from primeify.errors import UnsupportedModuleError

TARGETS = {"targets": [r"re:blocks\.\d+\.attn"]}


class Blocks(nn.Module):
    """Two timm `Attention` layers with residuals: the smallest model the generic adapter can wrap."""

    def __init__(self, **kwargs):
        super().__init__()
        self.blocks = nn.ModuleList(nn.ModuleDict({"attn": Attention(32, num_heads=4, norm_layer=nn.LayerNorm, **kwargs)})
                                    for _ in range(2))

    def forward(self, x, is_causal=False):
        for block in self.blocks:
            x = x + block["attn"](x, is_causal=is_causal)
        return x


def tokens(seed=0):
    return torch.randn(2, 24, 32, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("qk_norm", [False, True])
def test_timm_attention_is_exact_when_every_head_is_exact(fused, qk_norm):
    torch.manual_seed(0)
    model = Blocks(qk_norm=qk_norm, qkv_bias=True).eval()
    for block in model.blocks:
        block["attn"].fused_attn = fused
    x = tokens()
    with torch.no_grad():
        want = model(x)
        primeify.wrap(model, "generic", config=TARGETS)
        assert_close(model(x), want, atol=0, rtol=0)  # the exact policy runs timm's own module
        primeify.set_policy(model, "fixed", fractions=(0.0, 0.0, 1.0))  # the routed path, every head exact
        assert_close(model(x), want, atol=1e-5, rtol=1e-5)
        primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))
        routed = model(x)
    assert torch.isfinite(routed).all() and not torch.allclose(routed, want, atol=1e-4)


@pytest.mark.parametrize("kwargs,child", [({"scale_norm": True}, "`norm` (LayerNorm)"), ({"gated": True}, "`gate` (Linear)")])
def test_timm_variants_the_routed_path_cannot_reproduce_are_refused_at_wrap_time(kwargs, child):
    model = Blocks(**kwargs)
    with pytest.raises(UnsupportedModuleError, match=re.escape(f"child module(s) {child} are not part of the recipe")):
        primeify.wrap(model, "generic", config=TARGETS)
    assert not hasattr(model, "primeify_state")


def test_a_causal_call_runs_exact_and_is_refused_by_routing():
    torch.manual_seed(0)
    model = Blocks().eval()
    x = tokens()
    with torch.no_grad():
        want = model(x, is_causal=True)
        primeify.wrap(model, "generic", config=TARGETS)
        assert_close(model(x, is_causal=True), want, atol=0, rtol=0)
        primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))
        with pytest.raises(UnsupportedModuleError, match="routing cannot honour is_causal=True"):
            model(x, is_causal=True)


def test_a_timm_vit_wraps_exactly_and_routes():
    torch.manual_seed(0)
    model = timm.create_model("vit_tiny_patch16_224", pretrained=False, img_size=64, num_classes=0).eval()
    images = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        want = model(images)
        primeify.wrap(model, "generic", config=TARGETS)
        assert len(primeify.prime_layers(model)) == len(model.blocks)
        assert_close(model(images), want, atol=0, rtol=0)
        primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))
        assert torch.isfinite(model(images)).all()
    primeify.unwrap(model)
    with torch.no_grad():
        assert_close(model(images), want, atol=0, rtol=0)


def test_an_eva_model_is_refused_clearly_and_left_unchanged():
    """EVA adds q_bias / v_bias to qkv's output by hand and takes its RoPE as a tensor argument."""
    model = timm.create_model("eva02_tiny_patch14_224", pretrained=False, img_size=56, num_classes=0).eval()
    with pytest.raises(UnsupportedModuleError, match=r"EvaAttention at 'blocks\.0\.attn' .*parameter\(s\) `q_bias`, `v_bias`"):
        primeify.wrap(model, "generic", config=TARGETS)
    assert type(model.blocks[0].attn).__name__ == "EvaAttention"


def test_an_eva_attention_without_biases_is_exact_and_refuses_to_route_a_rope_it_cannot_apply():
    from timm.models.eva import EvaAttention

    torch.manual_seed(0)
    attn = EvaAttention(32, num_heads=4, qkv_bias=False, scale_norm=False).eval()
    model = nn.Module()
    model.blocks = nn.ModuleList([nn.ModuleDict({"attn": attn})])
    x, rope = tokens(), torch.randn(23, 16)  # sin and cos of a head_dim-8 rotary embedding, for all but the cls token
    with torch.no_grad():
        want = attn(x, rope=rope)
        primeify.wrap(model, "generic", config=TARGETS)
        assert_close(model.blocks[0]["attn"](x, rope=rope), want, atol=0, rtol=0)
        primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))
        with pytest.raises(UnsupportedModuleError, match="routing cannot honour rope="):
            model.blocks[0]["attn"](x, rope=rope)
