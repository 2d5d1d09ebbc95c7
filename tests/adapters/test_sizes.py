"""Published sizes with random weights: built by the upstream package where installed, else by the twin."""

import pytest
from torch import nn

from primeify.adapters import Adapter, get_adapter, list_backbones
from primeify.adapters.base import upstream_or_twin


def test_every_built_in_backbone_names_its_sizes_with_full_among_them():
    for name in list_backbones():
        adapter = get_adapter(name)
        if isinstance(adapter, Adapter) and name != "generic":
            assert "full" in adapter.sizes, name
            with pytest.raises(ValueError, match="sizes: full"):
                adapter.full_model("no-such-size")


def test_the_twin_stands_in_only_when_upstream_is_missing():
    model, note = upstream_or_twin("no_such_upstream_package.models", "Model", lambda: nn.Linear(2, 2), "X-1B")
    assert isinstance(model, nn.Linear) and "twin of X-1B" in note and "not installed" in note
    model, note = upstream_or_twin("torch.nn", "Identity", lambda: nn.Linear(2, 2), "X-1B")
    assert isinstance(model, nn.Identity) and note.startswith("upstream torch.nn.Identity")


def test_da3_builds_its_presets_from_the_installed_package():
    pytest.importorskip("depth_anything_3")
    adapter = get_adapter("da3")
    model, note = adapter.full_model("da3-small")
    assert "da3-small" in note and len(adapter.targets(model)) > 0
    assert not model.training
