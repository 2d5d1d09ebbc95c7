"""ConvStem's extra residual convolutions (``convs``, ``model.stem_convs``)."""

import pytest
import torch

from primeify.twins.stem import ConvStem


def test_one_convolution_is_the_original_stem() -> None:
    assert sorted(ConvStem(14, 32).state_dict()) == ["conv1.bias", "conv1.weight", "conv2.bias", "conv2.weight",
                                                    "proj.bias", "proj.weight"]


def test_extra_convolutions_are_residual() -> None:
    torch.manual_seed(0)
    stem = ConvStem(14, 32, convs=3)
    assert len(stem.blocks) == 2
    base = ConvStem(14, 32)
    base.load_state_dict({k: v for k, v in stem.state_dict().items() if not k.startswith("blocks.")})
    x = torch.rand(2, 3, 28, 42, generator=torch.Generator().manual_seed(1))
    for block in stem.blocks:  # a residual branch that outputs 0 everywhere leaves the stem as it was
        torch.nn.init.zeros_(block.weight)
        torch.nn.init.zeros_(block.bias)
    torch.testing.assert_close(stem(x), base(x))
    torch.nn.init.normal_(stem.blocks[0].weight)
    assert not torch.allclose(stem(x), base(x))


def test_stem_needs_one_convolution() -> None:
    with pytest.raises(ValueError, match="at least one convolution"):
        ConvStem(14, 32, convs=0)


def test_the_features_returned_are_those_the_patchify_reads() -> None:
    torch.manual_seed(0)
    stem = ConvStem(14, 32, width=8, convs=2)
    x = torch.rand(2, 3, 28, 42, generator=torch.Generator().manual_seed(1))
    tokens, features = stem(x, return_features=True)
    assert features.shape == (2, 8, 14, 21)
    torch.testing.assert_close(tokens, stem(x))
    torch.testing.assert_close(tokens, stem.proj(features).flatten(2).transpose(1, 2))
