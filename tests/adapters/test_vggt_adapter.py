import re
import sys
from collections import Counter

import pytest
import torch
from adapter_checks import assert_outputs_equal
from safetensors.torch import save_file
from torch import nn

import primeify
from primeify import BackboneMismatchError, PrimeAttention
from primeify.adapters import detect_adapter, get_adapter
from primeify.data.preprocess import resize
from primeify.twins import vggt as twin
from primeify.twins import vggt_omega as omega_twin

adapter = get_adapter("vggt")
TARGETS = ["aggregator.global_blocks.0.attn", "aggregator.global_blocks.1.attn"]
TINY = dict(img_size=56, embed_dim=64, depth=2, num_heads=4, patch_embed="conv", camera_heads=4)  # twin.tiny()
INSTALL = "pip install git+https://github.com/facebookresearch/vggt"


def images(batch=2, frames=3, seed=1):
    return torch.rand(batch, frames, 3, 28, 42, generator=torch.Generator().manual_seed(seed))


def outputs(model, x):
    with torch.no_grad():
        return adapter.forward(model, x)


@pytest.fixture
def upstream(monkeypatch):
    """`import vggt.models.vggt` gives the twin, which has upstream's class names and state-dict keys."""
    monkeypatch.setitem(sys.modules, "vggt.models.vggt", twin)


def test_detect_and_targets_are_exactly_the_global_attention_modules():
    model = adapter.tiny_model()
    assert adapter.detect(model) and detect_adapter(model) is adapter
    assert adapter.targets(model) == TARGETS
    assert not get_adapter("vggt-omega").detect(model)
    assert not adapter.detect(get_adapter("vggt-omega").tiny_model())
    assert list(primeify.prime_layers(primeify.wrap(model))) == TARGETS  # no backbone named: detected
    assert not any(isinstance(block.attn, PrimeAttention) for block in model.aggregator.frame_blocks)
    assert not any(isinstance(block.attn, PrimeAttention) for block in model.camera_head.trunk)


def test_forward_flattens_every_output_tensor():
    out = outputs(adapter.tiny_model(), images())
    assert sorted(out) == sorted(["pose_enc", *(f"pose_enc_list.{i}" for i in range(4)), "depth", "depth_conf",
                                  "world_points", "world_points_conf", "images"])
    assert out["pose_enc_list.3"].shape == (2, 3, 9) and out["depth"].shape == (2, 3, 28, 42, 1)


def test_train_mode_with_checkpointing_is_exact_and_trains_only_router_and_surrogate():
    model, x = adapter.tiny_model().train(), images()
    before = outputs(model, x)
    primeify.wrap(model)
    assert_outputs_equal(adapter.forward(model, x), before)
    calls = Counter()
    for path, layer in primeify.prime_layers(model).items():
        layer.register_forward_pre_hook(lambda *_, path=path: calls.update([path]))
    primeify.set_policy(model, "soft")
    out = adapter.forward(model, x)
    sum(v.square().mean() for v in out.values()).backward()
    assert calls == {path: 2 for path in TARGETS}  # the checkpointed blocks re-ran the wrapped layers in backward
    layers = primeify.prime_layers(model).items()
    prime = {f"{path}.{name}" for path, layer in layers for name in layer.prime_parameters()}
    with_grad = {name for name, p in model.named_parameters() if p.grad is not None}
    assert prime and with_grad == prime
    assert sum(float(model.get_parameter(name).grad.abs().sum()) for name in prime) > 0


def test_a_nested_model_a_subclass_and_a_bare_aggregator_are_detected():
    class Holder(nn.Module):  # e.g. a pipeline holding the network as `.model`
        def __init__(self) -> None:
            super().__init__()
            self.model = adapter.tiny_model()

        def forward(self, x):
            return self.model(x)

    class MyVGGT(twin.VGGT):
        pass

    holder, x = Holder(), images()
    before = outputs(holder, x)
    assert adapter.targets(holder) == [f"model.{t}" for t in TARGETS]
    primeify.wrap(holder)
    assert list(primeify.prime_layers(holder)) == [f"model.{t}" for t in TARGETS]
    assert_outputs_equal(outputs(holder, x), before)
    torch.manual_seed(0)
    assert detect_adapter(MyVGGT(**TINY)) is adapter
    assert adapter.targets(adapter.tiny_model().aggregator) == ["global_blocks.0.attn", "global_blocks.1.attn"]


def test_another_model_named_vggt_is_refused_with_what_was_found():
    omega = get_adapter("vggt-omega").tiny_model()
    found = r"VGGTOmega with top-level children \[aggregator.*use backbone='vggt-omega'"
    with pytest.raises(BackboneMismatchError, match=found):
        primeify.wrap(omega, "vggt")
    assert not primeify.prime_layers(omega)
    with pytest.raises(BackboneMismatchError, match=r"Sequential.*no VGGT aggregator.*backbone='generic'"):
        primeify.wrap(nn.Sequential(nn.Linear(2, 2)), "vggt")


def test_build_without_upstream_names_the_install_command(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "vggt.models.vggt", None)  # makes the import fail
    with pytest.raises(ImportError, match=re.escape(INSTALL) + "$"):
        adapter.build(tmp_path / "model.pt")


@pytest.mark.parametrize("layout", ["model.pt", "model.safetensors", "folder"])
def test_build_loads_a_local_checkpoint(upstream, tmp_path, layout):
    source, x = adapter.tiny_model(seed=3), images()
    state = source.state_dict()
    if layout == "model.safetensors":
        save_file(state, tmp_path / layout)
    else:
        torch.save(state, tmp_path / "model.pt")
    model = adapter.build(tmp_path if layout == "folder" else tmp_path / layout, **TINY)
    assert isinstance(model, twin.VGGT) and not model.training
    assert all(torch.equal(model.state_dict()[k], v) for k, v in state.items())
    assert_outputs_equal(outputs(model, x), outputs(source, x), atol=0)


def test_build_skips_the_checkpoint_keys_of_disabled_heads(upstream, tmp_path):
    torch.save(adapter.tiny_model().state_dict(), tmp_path / "model.pt")
    model = adapter.build(tmp_path / "model.pt", enable_point=False, **TINY)
    assert model.point_head is None and "world_points" not in outputs(model, images())


def test_build_from_a_checkpoint_of_another_backbone_or_size_names_the_keys(upstream, tmp_path):
    torch.save(omega_twin.tiny().state_dict(), tmp_path / "omega.pt")
    with pytest.raises(BackboneMismatchError, match=r"missing keys [1-9]\d* \(aggregator.*unexpected keys [1-9]"):
        adapter.build(tmp_path / "omega.pt", **TINY)
    torch.save(twin.VGGT(**{**TINY, "depth": 3}).state_dict(), tmp_path / "deeper.pt")
    extra = r"missing keys 0 .*unexpected keys [1-9]\d* \(aggregator\.frame_blocks\.2"
    with pytest.raises(BackboneMismatchError, match=extra):
        adapter.build(tmp_path / "deeper.pt", **TINY)


@pytest.mark.parametrize("size, expected", [
    ((1080, 1920), (294, 518)), ((480, 640), (392, 518)), ((640, 480), (518, 518)), ((333, 1000), (168, 518)),
])
def test_target_size_follows_upstream_crop_mode(size, expected):
    assert adapter.target_size(*size) == expected


def test_tokens_per_frame():
    assert adapter.tokens_per_frame() == 1041  # 392 x 518: 28 x 37 patches + camera + 4 registers
    assert adapter.tokens_per_frame(294, 518) == 5 + 21 * 37


def test_preprocess_resizes_to_width_518_and_centre_crops_tall_images():
    x = torch.rand(2, 3, 640, 480, generator=torch.Generator().manual_seed(0))
    out = adapter.preprocess(x)
    assert out.shape == (2, 3, 518, 518)
    assert torch.equal(out, resize(x, (686, 518))[..., 84:602, :])  # (686 - 518) // 2 = 84 rows off the top
    wide = torch.rand(1, 3, 480, 640, generator=torch.Generator().manual_seed(1))
    assert torch.equal(adapter.preprocess(wide), resize(wide, (392, 518)))
