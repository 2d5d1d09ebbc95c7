import pytest
import torch
from helpers import GLOBAL_TARGETS, TinyAlternating
from torch import nn
from torch.testing import assert_close

import primeify
from primeify import (
    AlreadyWrappedError,
    BackboneMismatchError,
    NotWrappedError,
    PrimeAttention,
    TargetNotFoundError,
    UnsupportedModuleError,
)
from primeify.adapters import get_adapter


def tiny(seed=0, **kw):
    torch.manual_seed(seed)
    return TinyAlternating(**kw).eval()


def tokens(batch=2, seed=1):
    return torch.randn(batch, 2, 9, 32, generator=torch.Generator().manual_seed(seed))


def test_wrap_targets_only_the_global_layers_and_unwrap_restores_the_same_objects():
    model = tiny()
    originals = {i: model.blocks[i].attn for i in range(4)}
    x = tokens()
    with torch.no_grad():
        before = model(x)
    assert primeify.wrap(model, "generic", config={"targets": GLOBAL_TARGETS}) is model
    assert [p for p in primeify.prime_layers(model)] == ["blocks.1.attn", "blocks.3.attn"]
    assert model.blocks[0].attn is originals[0] and model.blocks[1].attn.base is originals[1]
    assert not model.blocks[1].attn.training  # an eval-mode model stays in eval mode
    with torch.no_grad():
        assert_close(model(x), before, atol=1e-6, rtol=0)  # exact policy by default
    primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))
    with torch.no_grad():
        routed = model(x)
    assert not torch.allclose(routed, before, atol=1e-4)
    assert primeify.unwrap(model) is model
    assert all(model.blocks[i].attn is originals[i] for i in range(4))
    assert not primeify.prime_layers(model) and not hasattr(model, "primeify_state")
    with torch.no_grad():
        assert torch.equal(model(x), before)


def test_wrap_freezes_the_base_and_unwrap_restores_requires_grad():
    model = tiny()
    model.head.weight.requires_grad_(False)
    flags = {n: p.requires_grad for n, p in model.named_parameters()}
    primeify.wrap(model, "generic", config={"targets": GLOBAL_TARGETS})
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trainable and all(".router." in n or ".surrogate." in n for n in trainable)
    assert len(trainable) == 2 * 9  # 3 router + 6 surrogate tensors per layer
    primeify.unwrap(model)
    assert {n: p.requires_grad for n, p in model.named_parameters()} == flags


def test_soft_policy_backward_reaches_only_prime_parameters_of_a_whole_model():
    model = tiny().train()
    primeify.wrap(model, "generic", config={"targets": GLOBAL_TARGETS})
    primeify.set_policy(model, "soft")
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.SGD(params, lr=0.1)
    for _ in range(2):  # zero-initialised output layers pass gradient on only after one step
        optimizer.zero_grad()
        model(tokens()).square().mean().backward()
        optimizer.step()
    with_grad = {n for n, p in model.named_parameters() if p.grad is not None}
    assert with_grad == {n for n, p in model.named_parameters() if p.requires_grad}
    for name in with_grad:
        assert float(model.get_parameter(name).grad.abs().sum()) > 0, name


def test_upstream_checkpoint_loads_into_a_wrapped_model_strictly():
    source, model = tiny(seed=5), tiny(seed=0)
    checkpoint = source.state_dict()
    primeify.wrap(model, "generic", config={"targets": GLOBAL_TARGETS})
    router_before = model.blocks[1].attn.router.gate_tanh.detach().clone()
    result = model.load_state_dict(checkpoint, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    assert torch.equal(model.blocks[1].attn.base.qkv.weight, source.blocks[1].attn.qkv.weight)
    assert torch.equal(model.blocks[1].attn.router.gate_tanh, router_before)
    x = tokens()
    with torch.no_grad():
        assert_close(model(x), source(x), atol=1e-6, rtol=0)
    # and a wrapped state dict (with base. keys and primeify keys) loads back into a wrapped model
    wrapped_sd = {k: v.clone() for k, v in model.state_dict().items()}
    other = primeify.wrap(tiny(seed=7), "generic", config={"targets": GLOBAL_TARGETS})
    other.load_state_dict(wrapped_sd, strict=True)
    assert torch.equal(other.blocks[3].attn.surrogate.fc1_v, model.blocks[3].attn.surrogate.fc1_v)


def test_routing_report_counts_heads_per_layer():
    model = primeify.wrap(tiny(), "generic", config={"targets": GLOBAL_TARGETS})
    primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))
    with torch.no_grad():
        model(tokens(batch=3))
    report = primeify.routing_report(model)
    assert [r["layer"] for r in report] == ["blocks.1.attn", "blocks.3.attn"]
    for row in report:
        assert (row["mean"], row["surrogate"], row["exact"], row["samples"], row["heads"]) == (6, 3, 3, 3, 4)
    table = primeify.format_routing_report(report)
    assert "blocks.3.attn" in table and "total" in table and "25.0%" in table


def test_wrapping_twice_is_refused():
    model = primeify.wrap(tiny(), "generic", config={"targets": GLOBAL_TARGETS})
    with pytest.raises(AlreadyWrappedError, match="unwrap"):
        primeify.wrap(model, "generic", config={"targets": GLOBAL_TARGETS})


def test_missing_target_lists_the_nearest_paths_and_changes_nothing():
    model = tiny()
    before = list(model.named_modules())
    with pytest.raises(TargetNotFoundError, match=r"blocks\.1\.attn"):
        primeify.wrap(model, "generic", config={"targets": ["blocks.1.atn"]})
    with pytest.raises(TargetNotFoundError, match="matches no module"):
        primeify.wrap(model, "generic", config={"targets": [r"re:decoder\.\d+\.attn"]})
    assert list(model.named_modules()) == before and not hasattr(model, "primeify_state")


def test_non_attention_target_says_what_was_expected_and_changes_nothing():
    model = tiny()
    with pytest.raises(UnsupportedModuleError, match="expected nn.Linear"):
        primeify.wrap(model, "generic", config={"targets": ["blocks.1.attn", "blocks.1.mlp"]})
    assert not primeify.prime_layers(model)
    assert all(p.requires_grad for p in model.parameters())


def test_wrong_backbone_and_unknown_model_are_named():
    with pytest.raises(BackboneMismatchError, match=r"unknown backbone 'vggt-2'; known: .*generic"):
        primeify.wrap(tiny(), "vggt-2")
    with pytest.raises(BackboneMismatchError, match="backbone='generic'"):
        primeify.wrap(nn.Sequential(nn.Linear(2, 2)))


def test_generic_without_targets_and_bad_config_keys():
    with pytest.raises(ValueError, match="needs its targets"):
        primeify.wrap(tiny(), "generic")
    with pytest.raises(ValueError, match="did you mean 'tau_low'"):
        primeify.wrap(tiny(), "generic", config={"targets": GLOBAL_TARGETS, "tau_lo": 0.1})
    with pytest.raises(ValueError, match="tau_low < tau_high"):
        primeify.wrap(tiny(), "generic", config={"targets": GLOBAL_TARGETS, "tau_low": 0.3, "tau_high": 0.2})


def test_policy_errors_and_unwrapped_model():
    model = tiny()
    with pytest.raises(NotWrappedError):
        primeify.set_policy(model, "exact")
    with pytest.raises(NotWrappedError):
        primeify.unwrap(model)
    primeify.wrap(model, "generic", config={"targets": GLOBAL_TARGETS})
    with pytest.raises(ValueError, match="sum to 1"):
        primeify.set_policy(model, "fixed", fractions=(0.5, 0.5, 0.5))
    assert all(layer.policy.name == "exact" for layer in primeify.prime_layers(model).values())


def test_prime_layer_forwards_unknown_attributes_to_base():
    model = primeify.wrap(tiny(), "generic", config={"targets": GLOBAL_TARGETS})
    layer = model.blocks[1].attn
    assert isinstance(layer, PrimeAttention)
    assert layer.head_dim == layer.base.head_dim and layer.qkv is layer.base.qkv
    layer.base.forward_list = lambda xs: xs  # an alternative entry point of the original (as VGGT-Omega has)
    with pytest.raises(AttributeError, match="bypass routing"):
        layer.forward_list


def test_inspect_reports_targets_and_added_parameters_without_changing_the_model():
    model = tiny()
    info = primeify.inspect(model, "generic", config={"targets": GLOBAL_TARGETS, "router_hidden": 8})
    assert not primeify.prime_layers(model)
    assert [layer["path"] for layer in info["layers"]] == ["blocks.1.attn", "blocks.3.attn"]
    assert info["heads_total"] == 8 and info["layers"][0]["head_dim"] == 8
    wrapped = primeify.wrap(model, "generic", config={"targets": GLOBAL_TARGETS, "router_hidden": 8})
    added = sum(p.numel() for p in wrapped.parameters() if p.requires_grad)
    assert info["added_parameters"] == added
    assert "blocks.3.attn" in primeify.format_inspection(info)


def test_policy_set_restores_each_layers_previous_policy_even_after_an_error():
    from primeify.model.surgery import temporary_policy

    model = primeify.wrap(get_adapter("vggt").tiny_model(), "vggt")
    primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))
    before = {p: layer.policy for p, layer in primeify.prime_layers(model).items()}
    with pytest.raises(RuntimeError, match="inside"):
        with temporary_policy(model, "exact"):
            assert all(layer.policy.name == "exact" for layer in primeify.prime_layers(model).values())
            raise RuntimeError("inside")
    assert {p: layer.policy for p, layer in primeify.prime_layers(model).items()} == before


def test_apply_thresholds_checks_every_layer_before_changing_any():
    from primeify.model.surgery import apply_thresholds

    model = primeify.wrap(get_adapter("vggt").tiny_model(), "vggt")
    layers = list(primeify.prime_layers(model).values())
    with pytest.raises(ValueError, match="tau_low < tau_high"):
        apply_thresholds(model, 0.3, 0.2)
    assert all(layer.thresholds == (0.01, 0.2) for layer in layers)
    apply_thresholds(model, 0.02, 0.3)
    assert all(layer.thresholds == (0.02, 0.3) for layer in layers)


def test_apply_thresholds_after_set_policy_changes_the_next_routing():
    from primeify.model.surgery import apply_thresholds, mode_counts

    adapter = get_adapter("vggt")
    model = primeify.wrap(adapter.tiny_model(), "vggt")
    primeify.set_policy(model, "routed")
    images = torch.rand(1, 2, 3, 28, 28, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        apply_thresholds(model, 0.0, 1e-9)  # every saliency above tau_high: every head exact
        adapter.forward(model, images)
        assert all(counts["exact"] == sum(counts.values()) for counts in mode_counts(model).values())
        apply_thresholds(model, 1.0 - 1e-9, 1.0)  # every saliency at or below tau_low: every head mean-pooled
        adapter.forward(model, images)
        assert all(counts["mean"] == sum(counts.values()) for counts in mode_counts(model).values())
