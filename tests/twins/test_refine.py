"""PixelRefine and the twins' refined dense heads (``dense_refine``, Pi3's ``dense_skip``)."""

import pytest
import torch
import torch.nn.functional as F

from primeify.pipeline.recipe import RecipeError
from primeify.teachers.config import build_model, teacher_config
from primeify.twins.pi3 import LinearPts3d
from primeify.twins.refine import PixelRefine


def _inputs(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(2, 5, 14, 28, generator=g), torch.rand(2, 3, 14, 28, generator=g)


def test_untrained_refine_is_the_one_by_one_projection() -> None:
    torch.manual_seed(0)
    refine = PixelRefine(5, 3)
    feat, image = _inputs()
    expected = torch.einsum("oc,nchw->nohw", refine.skip.weight[:, :, 0, 0], feat) + refine.skip.bias.view(1, 3, 1, 1)
    torch.testing.assert_close(refine(feat, image), expected)


def test_trained_refine_sees_the_image_and_the_neighbours() -> None:
    torch.manual_seed(0)
    refine = PixelRefine(5, 3)
    torch.nn.init.normal_(refine.conv2.weight)
    feat, image = _inputs()
    other = image.clone()
    other[:, :, 7, 9] += 1.0  # one pixel of the image
    delta = (refine(feat, other) - refine(feat, image)).abs().sum(dim=(0, 1))  # (H, W)
    changed = delta > 1e-6
    # two 3 x 3 convolutions: the 5 x 5 neighbourhood of the pixel changes, nothing beyond it
    assert changed[5:10, 7:12].all() and changed.sum() == 25


def test_refine_refuses_a_mismatched_image() -> None:
    refine = PixelRefine(5, 3)
    feat, image = _inputs()
    with pytest.raises(ValueError, match="differ in size"):
        refine(feat, F.avg_pool2d(image, 2))


def test_refined_linear_head_needs_images() -> None:
    head = LinearPts3d(14, 32, 3, refine=4)
    with pytest.raises(ValueError, match="needs the images"):
        head([torch.randn(2, 2, 32)], (14, 28))


@pytest.mark.parametrize("backbone", ["vggt", "pi3"])
def test_refined_teacher_matches_the_linear_one_before_training(backbone: str) -> None:
    """An untrained refinement is a 1 x 1 projection of the decoder's channels: with the decoder and the projection
    set to reproduce the linear head, the outputs are the linear teacher's."""
    size = ["data.height=28", "data.width=42", "model.embed_dim=32", "model.num_heads=2", "model.depth=2"]
    if backbone == "pi3":
        size += ["model.head_dim=16", "model.head_heads=2"]
    linear = build_model(teacher_config(backbone, size), seed=0)
    refined = build_model(teacher_config(backbone, [*size, "model.dense_refine=4"]), seed=0)
    state = linear.state_dict()
    heads = ["point_head.proj", "conf_head.proj"] if backbone == "pi3" else ["depth_head.decoder", "point_head.decoder"]
    own = refined.state_dict()
    for name, value in state.items():
        if name in own and own[name].shape == value.shape:
            own[name] = value.clone()
    p = 14
    for head in heads:  # the first `out` of the 4 channels carry the linear head's outputs, the skip passes them on
        weight, bias = state[f"{head}.weight"], state[f"{head}.bias"]  # (out * p * p, D)
        out = weight.shape[0] // (p * p)
        w4 = torch.zeros(4 * p * p, weight.shape[1])
        b4 = torch.zeros(4 * p * p)
        w4.view(4, p * p, -1)[:out] = weight.view(out, p * p, -1)  # pixel_shuffle: channel-major
        b4.view(4, p * p)[:out] = bias.view(out, p * p)
        own[f"{head}.weight"], own[f"{head}.bias"] = w4, b4
        prefix = head.rsplit(".", 1)[0]
        own[f"{prefix}.refine.skip.weight"] = torch.eye(out, 4).view(out, 4, 1, 1)
        own[f"{prefix}.refine.skip.bias"] = torch.zeros(out)
    refined.load_state_dict(own)
    images = torch.rand(1, 3, 3, 28, 42, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        a, b = linear(images), refined(images)
    keys = ("depth", "world_points") if backbone == "vggt" else ("local_points", "conf", "points")
    for key in keys:
        torch.testing.assert_close(b[key], a[key])


_TINY_PI3 = ["data.height=28", "data.width=42", "model.embed_dim=32", "model.num_heads=2", "model.depth=2",
             "model.head_dim=16", "model.head_heads=2", "model.dense_refine=4"]


def test_skip_refinement_reads_the_stem_features_beside_the_image() -> None:
    """The skip model's refinement sees [decoder channels, image, stem features]; with its weights on the stem's
    channels zeroed it is the refined model without the skip, and with them it is not."""
    plain = build_model(teacher_config("pi3", _TINY_PI3), seed=0)
    skip = build_model(teacher_config("pi3", [*_TINY_PI3, "model.dense_skip=true"]), seed=0)
    width = skip.encoder.patch_embed.width
    with torch.no_grad():  # a trained refinement: its last convolution no longer zero
        for head in (plain.point_head, plain.conf_head):
            head.refine.conv2.weight.normal_(std=0.1, generator=torch.Generator().manual_seed(2))
    own = skip.state_dict()
    for name, value in plain.state_dict().items():
        if name.endswith("refine.conv1.weight"):  # (hidden, 4 + 3 [+ stem], 3, 3)
            assert own[name].shape[1] == value.shape[1] + width
            own[name] = torch.cat([value, torch.zeros(value.shape[0], width, 3, 3)], dim=1)
        else:
            own[name] = value.clone()
    skip.load_state_dict(own)
    images = torch.rand(1, 3, 3, 28, 42, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        torch.testing.assert_close(skip(images)["local_points"], plain(images)["local_points"])
        skip.point_head.refine.conv1.weight[:, -width:].normal_(generator=torch.Generator().manual_seed(3))
        assert not torch.allclose(skip(images)["local_points"], plain(images)["local_points"])


@pytest.mark.parametrize("extra", [["model.dense_refine=0"], ["model.patch_embed=conv"]])
def test_skip_refinement_needs_a_refinement_and_a_stem(extra: list[str]) -> None:
    with pytest.raises(RecipeError, match="model.dense_skip: needs model.dense_refine > 0 and a convolutional"):
        teacher_config("pi3", [*_TINY_PI3, "model.dense_skip=true", *extra])
