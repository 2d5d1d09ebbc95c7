"""The pi3 adapter on the Pi3 structural twin (upstream Pi3 itself is checked outside the suite)."""

import sys
import types

import pytest
import torch
from adapter_checks import assert_outputs_equal
from safetensors.torch import save_file
from torch import nn
from torch.testing import assert_close

import primeify
import primeify.twins.pi3 as twin
from primeify import BackboneMismatchError
from primeify.adapters import detect_adapter, get_adapter
from primeify.twins import vggt as vggt_twin
from primeify.twins import vggt_omega as omega_twin

ADAPTER = get_adapter("pi3")
TINY = dict(embed_dim=64, num_heads=4, dec_depth=4, enc_depth=1, head_depth=1, head_dim=64, head_heads=4)


def images(views=3, height=28, width=42, seed=1):
    return torch.rand(1, views, 3, height, width, generator=torch.Generator().manual_seed(seed))


def outputs(model, x):
    with torch.no_grad():
        return ADAPTER.forward(model, x)


class Pi3XLike(twin.Pi3):
    """Pi3X's extra attention: pose-injection blocks and a metric cross-attention trunk (not targets)."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        dim, heads = kwargs["embed_dim"], kwargs["num_heads"]
        self.pose_inject_blk = nn.ModuleList([twin.BlockRope(dim, heads, qk_norm=True, rope=self.rope) for _ in range(2)])
        self.metric_decoder = twin.TransformerDecoder(dim, dim, dim, 1, heads, self.rope)


class Outer(nn.Module):
    def __init__(self, inner):
        super().__init__()
        self.net = inner

    def forward(self, x):
        return self.net(x)


def test_targets_are_the_odd_decoder_blocks_only_at_upstream_depth():
    torch.manual_seed(0)
    model = twin.Pi3(**{**TINY, "dec_depth": 36, "head_depth": 5}).eval()
    assert ADAPTER.detect(model)
    assert ADAPTER.targets(model) == [f"decoder.{i}.attn" for i in range(1, 36, 2)]
    # the head trunks use the same attention class: the path decides, not the class
    assert isinstance(model.point_decoder.blocks[0].attn, type(model.decoder[1].attn))


def test_call_convention_positional_keyword_and_ignored_attn_bias():
    model = ADAPTER.tiny_model(seed=0)
    attn = model.decoder[1].attn
    x = torch.randn(2, 2 * 11, 64)
    pos = torch.randint(0, 3, (2, 2 * 11, 2))
    bias = torch.randn(2, 4, 22, 22)  # upstream ignores it, so must we
    with torch.no_grad():
        expected = attn(x, xpos=pos)
        primeify.wrap(model)
        wrapped = model.decoder[1].attn
        assert_close(wrapped(x, xpos=pos), expected, atol=1e-6, rtol=0)
        assert_close(wrapped(x, bias, pos), expected, atol=1e-6, rtol=0)
        assert_close(wrapped(x, attn_bias=bias, xpos=pos), expected, atol=1e-6, rtol=0)
        primeify.set_policy(model, "routed")
        wrapped(x, attn_bias=bias, xpos=pos)  # an ignored bias does not block routing


def test_subclassed_pi3x_like_and_nested_models_are_detected():
    torch.manual_seed(0)
    pi3x = Pi3XLike(**TINY).eval()
    assert detect_adapter(pi3x).name == "pi3"
    assert ADAPTER.targets(pi3x) == ["decoder.1.attn", "decoder.3.attn"]  # not pose_inject_blk / metric_decoder
    outer = Outer(ADAPTER.tiny_model(seed=0)).eval()
    assert ADAPTER.targets(outer) == ["net.decoder.1.attn", "net.decoder.3.attn"]
    x = images(views=2)
    before = outputs(outer, x)
    primeify.wrap(outer)
    assert_outputs_equal(outputs(outer, x), before)


def test_no_false_positives_between_pi3_and_vggt_like_models():
    vggt, omega, pi3 = vggt_twin.tiny(seed=0), omega_twin.tiny(seed=0), ADAPTER.tiny_model(seed=0)
    assert not ADAPTER.detect(vggt) and not ADAPTER.detect(omega)
    assert detect_adapter(pi3).name == "pi3"
    assert not any(get_adapter(name).detect(pi3) for name in ("vggt", "vggt-omega", "da3"))


def test_wrong_backbone_named_says_what_the_model_is_and_changes_nothing():
    vggt = vggt_twin.tiny(seed=0)
    expected = r"'pi3' was named.*VGGT with top-level children \[aggregator.*use backbone='vggt'"
    with pytest.raises(BackboneMismatchError, match=expected):
        primeify.wrap(vggt, "pi3")
    assert not primeify.prime_layers(vggt)
    with pytest.raises(BackboneMismatchError, match="looks like a pi3 model"):
        primeify.wrap(ADAPTER.tiny_model(seed=0), "vggt")


@pytest.mark.parametrize("x, module", [(False, "pi3.models.pi3"), (True, "pi3.models.pi3x")])
def test_build_without_upstream_names_the_install_command(monkeypatch, tmp_path, x, module):
    monkeypatch.setitem(sys.modules, module, None)  # makes the import fail whatever is installed
    with pytest.raises(ImportError, match=r"pip install git\+https://github.com/yyfz/Pi3"):
        ADAPTER.build(tmp_path, x=x)


@pytest.mark.parametrize("layout", ["file", "folder"])
def test_build_loads_a_safetensors_checkpoint_into_the_upstream_class(monkeypatch, tmp_path, layout):
    monkeypatch.setitem(sys.modules, "pi3.models.pi3", twin)
    source = ADAPTER.tiny_model(seed=3)
    path = tmp_path / "ckpt.safetensors" if layout == "file" else tmp_path
    save_file(source.state_dict(), path if layout == "file" else path / "model.safetensors")
    torch.manual_seed(0)  # different random weights before the load
    model = ADAPTER.build(path, **TINY)
    assert type(model) is twin.Pi3 and not model.training
    x = images(views=2)
    built, expected = outputs(model, x), outputs(source, x)
    assert all(torch.equal(built[k], expected[k]) for k in expected)


def test_build_pi3x_without_multimodal_skips_only_the_multimodal_keys(monkeypatch, tmp_path):
    class Pi3X(twin.Pi3):
        def __init__(self, use_multimodal=True, **kwargs):
            super().__init__(**kwargs)

    monkeypatch.setitem(sys.modules, "pi3.models.pi3x", types.SimpleNamespace(Pi3X=Pi3X))
    state = dict(ADAPTER.tiny_model(seed=3).state_dict())
    save_file({**state, "pose_inject_blk.0.attn.qkv.weight": torch.zeros(2)}, tmp_path / "model.safetensors")
    model = ADAPTER.build(tmp_path, x=True, use_multimodal=False, **TINY)
    assert torch.equal(model.decoder[1].attn.qkv.weight, state["decoder.1.attn.qkv.weight"])
    save_file({**state, "metric_decoder.w": torch.zeros(2)}, tmp_path / "model.safetensors")
    with pytest.raises(BackboneMismatchError, match=r"unexpected keys 1 \(metric_decoder\.w\)"):
        ADAPTER.build(tmp_path, x=True, use_multimodal=False, **TINY)


def test_checkpoint_of_another_backbone_names_missing_and_unexpected_keys(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "pi3.models.pi3", twin)
    save_file(vggt_twin.tiny(seed=0).state_dict(), tmp_path / "model.safetensors")
    with pytest.raises(BackboneMismatchError, match=r"missing keys \d+ \(.*unexpected keys \d+ \(aggregator\."):
        ADAPTER.build(tmp_path, **TINY)


@pytest.mark.parametrize("size, expected", [((504, 504), (504, 504)), ((1080, 1920), (378, 672)),
                                            ((480, 640), (434, 574)), ((1920, 1080), (672, 378))])
def test_target_size_follows_the_pixel_budget(size, expected):
    assert ADAPTER.target_size(*size) == expected
    h, w = expected
    assert h * w <= 255_000 and h % 14 == 0 and w % 14 == 0


def test_tokens_per_frame_and_preprocess():
    assert ADAPTER.tokens_per_frame() == 1301
    assert ADAPTER.tokens_per_frame(28, 42) == 5 + 2 * 3
    out = ADAPTER.preprocess(torch.rand(2, 3, 480, 640))
    assert out.shape == (2, 3, 434, 574) and 0 <= float(out.min()) and float(out.max()) <= 1
