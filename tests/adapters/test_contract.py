"""The adapter contract, checked on every backbone with a built-in model (peft's common-tester pattern).

Each adapter's own test file keeps what is specific to it (target paths, output names, upstream loading).
"""

import pytest
import torch
from adapter_checks import assert_outputs_equal, max_difference

import primeify
from primeify.adapters import detect_adapter, get_adapter, list_backbones

BACKBONES = [name for name in list_backbones() if name != "generic"]


@pytest.fixture(params=BACKBONES)
def case(request):
    adapter = get_adapter(request.param)
    p = adapter.patch_size
    images = torch.rand(1, 3, 3, 2 * p, 3 * p, generator=torch.Generator().manual_seed(0))
    return adapter, adapter.tiny_model(0).eval(), images


def outputs(adapter, model, images):
    with torch.no_grad():
        return adapter.forward(model, images)


def test_the_tiny_model_is_detected_as_its_backbone_and_only_its_global_attention_is_targeted(case):
    adapter, model, _ = case
    assert adapter.detect(model) and detect_adapter(model) is adapter
    targets = adapter.targets(model)
    assert targets and len(set(targets)) == len(targets)
    for path in targets:
        adapter.spec(model, path, model.get_submodule(path)).check(model.get_submodule(path), path)
    assert list(primeify.prime_layers(primeify.wrap(model, adapter.name))) == targets


def test_forward_gives_a_flat_dict_of_tensors_and_geometry_the_common_convention(case):
    adapter, model, images = case
    out = outputs(adapter, model, images)
    assert out and all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in out.items())
    B, S, _, H, W = images.shape
    geo = adapter.geometry(out, H, W)
    assert geo["depth"].shape == (B, S, H, W)
    assert geo["extrinsics"].shape[:2] == (B, S) and geo["extrinsics"].shape[-2:] == (3, 4)
    assert geo["points"].shape == (B, S, H, W, 3)


def test_the_exact_policy_is_the_original_model(case):
    adapter, model, images = case
    before = outputs(adapter, model, images)
    primeify.wrap(model, adapter.name)
    assert_outputs_equal(outputs(adapter, model, images), before, atol=0)


def test_routing_changes_the_outputs_and_unwrap_gives_back_the_same_objects(case):
    adapter, model, images = case
    targets = adapter.targets(model)
    originals = {path: model.get_submodule(path) for path in targets}
    before = outputs(adapter, model, images)
    primeify.wrap(model, adapter.name)
    primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))
    routed = outputs(adapter, model, images)
    assert max_difference(routed, before) > 0 and all(torch.isfinite(v).all() for v in routed.values())
    primeify.unwrap(model)
    assert all(model.get_submodule(path) is module for path, module in originals.items())
    assert_outputs_equal(outputs(adapter, model, images), before, atol=0)


def test_tokens_per_frame_counts_the_preprocessed_grid(case):
    adapter, _, _ = case
    h, w = adapter.target_size(480, 640)
    assert h % adapter.patch_size == 0 and w % adapter.patch_size == 0
    grid = (h // adapter.patch_size) * (w // adapter.patch_size)
    assert adapter.tokens_per_frame(h, w) == grid + adapter.special_tokens
