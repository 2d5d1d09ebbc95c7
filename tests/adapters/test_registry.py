"""register_adapter: a user's backbone joins wrap, detection and --backbone without editing primeify."""

import pytest
import torch
from torch.testing import assert_close

import primeify
from primeify import adapters
from primeify.adapters import get_adapter, list_backbones, register_adapter
from primeify.adapters.vggt import VGGTAdapter


class MyVGGT(VGGTAdapter):
    name = "my-vggt"


@pytest.fixture
def registered():
    adapter = register_adapter(MyVGGT())
    yield adapter
    adapters._ADAPTERS.pop("my-vggt")


def test_a_registered_adapter_is_named_wrapped_and_listed_before_generic(registered):
    assert get_adapter("my-vggt") is registered
    assert list_backbones()[-2:] == ["my-vggt", "generic"] and "my-vggt" in primeify.list_backbones()
    torch.manual_seed(0)
    model = get_adapter("vggt").tiny_model()
    images = torch.rand(1, 2, 3, 28, 28)
    with torch.no_grad():
        want = model(images)["depth"]
        primeify.wrap(model, "my-vggt")
        assert_close(model(images)["depth"], want, atol=0, rtol=0)  # exact policy: the original
    assert model.primeify_state.backbone == "my-vggt"


def test_a_taken_name_or_a_non_adapter_is_refused(registered):
    with pytest.raises(ValueError, match="'my-vggt' is already registered .*replace=True"):
        register_adapter(MyVGGT())
    assert register_adapter(MyVGGT(), replace=True).name == "my-vggt"
    with pytest.raises(TypeError, match=r"needs an Adapter \(or SurgeryAdapter\) instance"):
        register_adapter(object())
