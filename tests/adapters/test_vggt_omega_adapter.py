import math
import re
import sys

import pytest
import torch
from adapter_checks import assert_outputs_equal
from safetensors.torch import save_file
from torch import nn
from torch.testing import assert_close

import primeify
from primeify import BackboneMismatchError, PrimeAttention, PrimeifyError, UninitializedWeightsError
from primeify.adapters import detect_adapter, get_adapter
from primeify.adapters.vggt_omega import OmegaAttentionSpec
from primeify.data.preprocess import center_crop, resize
from primeify.twins import vggt as vggt_twin
from primeify.twins import vggt_omega as twin

adapter = get_adapter("vggt-omega")
TARGETS = [f"aggregator.inter_frame_blocks.{i}.attn" for i in (0, 1, 3)]  # block 2 is register-only
TINY = dict(embed_dim=64, depth=4, num_heads=4, register_attention_block_indices=(2,), cached_layer_indices=(1, 3),
            encoder_depth=1, encoder_heads=4, camera_heads=4)  # twin.tiny()
INSTALL = "pip install git+https://github.com/facebookresearch/vggt-omega"


def images(batch=2, frames=3, seed=1):
    return torch.rand(batch, frames, 3, 32, 48, generator=torch.Generator().manual_seed(seed))


def tiny(seed=0):
    """The adapter's tiny model with LayerScale 0.5 (upstream initialises 1e-5), so attention weighs in the outputs."""
    model = adapter.tiny_model(seed)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, twin.LayerScale):
                module.gamma.fill_(0.5)
    return model


def outputs(model, x):
    with torch.no_grad():
        return adapter.forward(model, x)


@pytest.fixture
def upstream(monkeypatch):
    """`import vggt_omega.models` gives the twin, which has upstream's class names and state-dict keys."""
    monkeypatch.setitem(sys.modules, "vggt_omega.models", twin)


def test_detect_and_targets_are_the_global_inter_frame_blocks_only():
    model = adapter.tiny_model()
    assert model.aggregator.inter_frame_attention_types == ["global", "global", "register", "global"]
    assert adapter.detect(model) and detect_adapter(model) is adapter
    assert adapter.targets(model) == TARGETS
    assert not adapter.detect(vggt_twin.tiny())
    assert list(primeify.prime_layers(primeify.wrap(model))) == TARGETS  # no backbone named: detected
    assert not isinstance(model.aggregator.inter_frame_blocks[2].attn, PrimeAttention)
    assert adapter.targets(twin.VGGTOmega(embed_dim=64, num_heads=4, encoder_depth=1, encoder_heads=4)) == [
        f"aggregator.inter_frame_blocks.{i}.attn" for i in range(24) if i not in (2, 6, 9, 14, 20)]


def test_spec_applies_a_rope_argument_as_self_attention_does():
    model = adapter.tiny_model()
    attn = model.aggregator.frame_blocks[0].attn  # frame blocks get RoPE tables, global blocks None
    x = torch.randn(2, 17 + 6, 64, generator=torch.Generator().manual_seed(0))
    sin, cos = model.aggregator.rope_embed(H=2, W=3)
    rope = (sin * 20, cos)  # exaggerated angles, so the rotation shows in the output
    with torch.no_grad():
        expected = attn(x, rope=rope)
        assert not torch.allclose(attn(x), expected, atol=1e-3)
        prime = PrimeAttention(attn, OmegaAttentionSpec())
        assert_close(prime(x, rope=rope), expected, atol=1e-5, rtol=0)
        assert_close(prime(x, None, rope), expected, atol=1e-5, rtol=0)  # positional form


def test_frame_blocks_as_explicit_targets_stay_exact_with_their_rope():
    model, x = tiny(), images()
    before = outputs(model, x)
    frames = [f"aggregator.frame_blocks.{i}.attn" for i in range(4)]
    primeify.wrap(model, "vggt-omega", config={"targets": frames})
    assert list(primeify.prime_layers(model)) == frames
    assert_outputs_equal(outputs(model, x), before)


def test_an_unloaded_model_is_refused_with_the_fix():
    model = twin.tiny(reset=False)  # NaN bias_mask, as upstream right after construction
    with pytest.raises(UninitializedWeightsError, match=r"3 of 3 .*checkpoint was not loaded.*reset_uninitialized"):
        primeify.wrap(model)
    assert not primeify.prime_layers(model)
    twin.reset_uninitialized(model)
    model.aggregator.inter_frame_blocks[3].attn.qkv.bias_mask[0] = math.nan
    first = r"1 of 3 .*\(first: aggregator\.inter_frame_blocks\.3\.attn\.qkv\.bias_mask\)"
    with pytest.raises(PrimeifyError, match=first):
        primeify.wrap(model, "vggt-omega")


def test_another_model_named_vggt_omega_is_refused_with_what_was_found():
    model = vggt_twin.tiny()
    with pytest.raises(BackboneMismatchError, match=r"VGGT with top-level children \[aggregator.*use backbone='vggt'"):
        primeify.wrap(model, "vggt-omega")
    assert not primeify.prime_layers(model)
    with pytest.raises(BackboneMismatchError, match=r"no VGGT-Omega aggregator.*backbone='generic'"):
        primeify.wrap(nn.Sequential(nn.Linear(2, 2)), "vggt-omega")


def test_build_without_upstream_names_the_install_command(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "vggt_omega.models", None)  # makes the import fail
    with pytest.raises(ImportError, match=re.escape(INSTALL) + "$"):
        adapter.build(tmp_path / "vggt_omega_1b_512.pt")


@pytest.mark.parametrize("layout", ["weights.pt", "weights.safetensors", "folder"])
def test_build_loads_a_local_checkpoint(upstream, tmp_path, layout):
    source, x = tiny(seed=3), images()
    state = source.state_dict()
    if layout == "weights.safetensors":
        save_file(state, tmp_path / layout)
    else:
        torch.save(state, tmp_path / ("vggt_omega_1b_512.pt" if layout == "folder" else layout))
    model = adapter.build(tmp_path if layout == "folder" else tmp_path / layout, **TINY)
    assert isinstance(model, twin.VGGTOmega) and not model.training
    assert all(torch.equal(model.state_dict()[k], v) for k, v in state.items())  # bias_mask buffers included
    assert_outputs_equal(outputs(model, x), outputs(source, x), atol=0)
    primeify.wrap(model)  # loaded: no NaN bias_mask left


def test_build_from_a_checkpoint_of_another_backbone_or_size_names_the_keys(upstream, tmp_path):
    torch.save(vggt_twin.tiny().state_dict(), tmp_path / "vggt.pt")
    with pytest.raises(BackboneMismatchError, match=r"missing keys [1-9]\d* \(aggregator.*unexpected keys [1-9]"):
        adapter.build(tmp_path / "vggt.pt", **TINY)
    torch.save(twin.VGGTOmega(**{**TINY, "embed_dim": 128}).state_dict(), tmp_path / "wider.pt")
    with pytest.raises(BackboneMismatchError, match=r"missing keys 0 .*wrong shapes [1-9]"):
        adapter.build(tmp_path / "wider.pt", **TINY)


@pytest.mark.parametrize("size, expected", [
    ((864, 1296), (416, 624)), ((1080, 1920), (384, 688)), ((480, 640), (448, 592)), ((1024, 1024), (512, 512)),
    ((333, 1000), (368, 720)),  # aspect 0.333: centre-cropped to 666 wide first
])
def test_target_size_follows_upstream_balanced_mode(size, expected):
    assert adapter.target_size(*size) == expected


def test_tokens_per_frame():
    assert adapter.default_resolution == adapter.target_size(480, 640)  # a 4:3 image
    assert adapter.tokens_per_frame() == 1053  # 448 x 592: 28 x 37 patches + camera + 16 registers
    assert adapter.tokens_per_frame(416, 624) == 17 + 26 * 39


def test_preprocess_crops_extreme_aspect_ratios_before_resizing():
    x = torch.rand(2, 3, 333, 1000, generator=torch.Generator().manual_seed(0))
    out = adapter.preprocess(x)
    assert out.shape == (2, 3, 368, 720)
    assert torch.equal(out, resize(x[..., 167:833], (368, 720)))  # crop 666 of 1000 columns, 167 off the left
    assert torch.equal(center_crop(x, (333, 666)), x[..., 167:833])
