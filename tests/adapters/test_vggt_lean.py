"""VGGT's lean forward: the same outputs as the model's own, with only the layers the heads read kept."""

import pytest
import torch
from torch.testing import assert_close

import primeify
from primeify.adapters import get_adapter
from primeify.adapters.vggt_lean import layers_read, lean_outputs
from primeify.twins.vggt import VGGT, tiny


def _images(frames: int = 3, size: int = 28) -> torch.Tensor:
    return torch.rand(1, frames, 3, size, size, generator=torch.Generator().manual_seed(0))


def test_the_heads_read_the_last_layer_and_their_dense_layers():
    model = VGGT(img_size=28, embed_dim=32, depth=8, num_heads=2, patch_embed="conv", camera_heads=2,
                 intermediate_layer_idx=(1, 3, 5, 7))
    assert layers_read(model) == {1, 3, 5, 7}
    model.depth_head = model.point_head = None  # camera only
    assert layers_read(model) == {7}


@pytest.mark.parametrize("policy", ["exact", "fixed"])
def test_lean_outputs_equal_the_models_own_wrapped_or_not(policy):
    adapter = get_adapter("vggt")
    model = VGGT(img_size=28, embed_dim=32, depth=8, num_heads=2, patch_embed="conv", camera_heads=2,
                 intermediate_layer_idx=(1, 3, 5, 7)).eval()
    primeify.wrap(model, "vggt")
    primeify.set_policy(model, policy, **({"fractions": (0.5, 0.0, 0.5)} if policy == "fixed" else {}))
    images = _images()
    with torch.no_grad():
        full = adapter.forward(model, images)
        kept = []
        original = model.aggregator.forward
        lean = adapter.lean_forward(model, images)
        with lean_outputs(model):  # what the heads get: the layers they read, None for the others
            model.depth_head.register_forward_pre_hook(lambda m, args: kept.append([t is not None for t in args[0]]))
            model(images)
    assert full.keys() == lean.keys()
    for key in full:
        assert_close(lean[key], full[key], rtol=0, atol=0, msg=key)
    assert kept[0] == [i in (1, 3, 5, 7) for i in range(8)]
    assert model.aggregator.forward == original  # the class's forward again


def test_lean_forward_refuses_training_and_other_layouts():
    model = tiny().train()
    with pytest.raises(RuntimeError, match="model.eval"):
        with lean_outputs(model):
            pass
    with pytest.raises(ValueError, match="top-level `aggregator`"):
        with lean_outputs(torch.nn.Sequential(tiny()).eval()):
            pass


def test_camera_and_depth_only_rebuilds_points_from_depth_and_cameras():
    from primeify.teachers import pretrained

    adapter = get_adapter("vggt")
    model = pretrained("vggt")
    images = torch.rand(1, 4, 3, 84, 112, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        full = adapter.geometry(adapter.forward(model, images), 84, 112)
        model.point_head = None
        lean = adapter.geometry(adapter.lean_forward(model, images), 84, 112)
    assert_close(lean["depth"], full["depth"]) and assert_close(lean["extrinsics"], full["extrinsics"])
    assert lean["points"].shape == full["points"].shape and torch.isfinite(lean["points"]).all()
    # the points lie on the rays of the predicted cameras at the predicted depth: back in camera 0, z is the depth
    ext = lean["extrinsics"][0, 0]
    cam0 = lean["points"][0, 0] @ ext[:, :3].T + ext[:, 3]
    assert_close(cam0[..., 2], lean["depth"][0, 0], rtol=1e-4, atol=1e-4)


def test_the_twins_dense_heads_over_frame_chunks_equal_all_frames_at_once():
    model = tiny(seed=0)
    images = _images(frames=5)
    with torch.no_grad():
        tokens, start = model.aggregator(images)
        for head in (model.depth_head, model.point_head):
            whole = head(tokens, images, start, frames_chunk_size=None)
            chunked = head(tokens, images, start, frames_chunk_size=2)  # chunks of 2, 2 and 1 frames
            for a, b in zip(chunked, whole):
                assert a.shape == b.shape
                assert_close(a, b)  # the same arithmetic, batched differently: float32 rounding
