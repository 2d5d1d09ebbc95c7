"""`primeify.teachers.transfer`: a Pi3 teacher's trunk starts a VGGT one, and only where the two really agree."""

import pytest
import torch
from torch.testing import assert_close

from primeify.errors import TeacherError
from primeify.pipeline.recipe import RecipeError
from primeify.teachers.card import save_teacher
from primeify.teachers.config import build_model, teacher_config
from primeify.teachers.transfer import initial_weights, pi3_to_vggt

TRUNK = ["model.embed_dim=32", "model.num_heads=2", "model.depth=2", "model.encoder_depth=1", "model.stem_convs=2",
         "model.patch_embed=conv_stem", "data.height=28", "data.width=42"]


def models(seed=0):
    pi3_cfg = teacher_config("pi3", [*TRUNK, "model.head_dim=16", "model.head_heads=2"])
    vggt_cfg = teacher_config("vggt", TRUNK)
    pi3, vggt = build_model(pi3_cfg, seed=seed), build_model(vggt_cfg, seed=seed + 1)
    with torch.no_grad():  # away from the initialisation (layer scales of 0.01, tokens of 1e-6): every tensor counts
        for p in pi3.parameters():
            p.add_(torch.randn_like(p) * 0.2)
    return pi3_cfg, pi3, vggt_cfg, vggt


def test_the_vggt_aggregator_with_a_pi3_trunk_computes_what_the_pi3_trunk_does():
    _, pi3, _, vggt = models()
    missing, unexpected = vggt.load_state_dict(pi3_to_vggt(pi3.state_dict()), strict=False)
    assert not unexpected
    assert missing and all(k.startswith(("camera_head.", "depth_head.", "point_head.")) for k in missing)
    for module in vggt.aggregator.modules():  # VGGT's aggregator blocks take eps 1e-5, Pi3's decoder 1e-6
        if isinstance(module, torch.nn.LayerNorm):
            module.eps = 1e-6
    images = torch.rand(2, 3, 3, 28, 42, generator=torch.Generator().manual_seed(0))  # (B, S, 3, H, W)
    with torch.no_grad():
        normed = (images - pi3.image_mean) / pi3.image_std
        patches = pi3.encoder(normed.reshape(6, 3, 28, 42))["x_norm_patchtokens"]  # (B*S, P, C)
        expected, _ = pi3.decode(patches, 3, 28, 42)  # (B*S, 5 + P, 2C): the last frame and global blocks
        tokens, start = vggt.aggregator(images)
    assert start == pi3.patch_start_idx == 5
    assert_close(tokens[-1].reshape(6, -1, 64), expected, atol=5e-5, rtol=1e-4)  # float32 rounding


def test_initial_weights_from_a_pi3_teacher_fill_the_trunk_and_refuse_another_shape(tmp_path):
    pi3_cfg, pi3, vggt_cfg, vggt = models()
    folder = save_teacher(pi3, pi3_cfg, tmp_path / "pi3", {"training": {"steps": 0}})
    vggt_cfg["train"]["init"] = str(folder)
    weights = initial_weights(vggt_cfg, vggt.state_dict())
    stored = {k: v.half().float() for k, v in pi3.state_dict().items()}  # the card's float16 weights
    assert weights.keys() == pi3_to_vggt(stored).keys()
    assert_close(weights["aggregator.global_blocks.1.attn.qkv.weight"], stored["decoder.3.attn.qkv.weight"])
    assert_close(weights["aggregator.patch_embed.blocks.0.mlp.fc1.weight"], stored["encoder.blocks.0.mlp.fc1.weight"])
    assert_close(weights["aggregator.camera_token"][0, 1, 0], stored["register_token"][0, 0, 0])
    assert_close(weights["aggregator.register_token"][0, 0], stored["register_token"][0, 0, 1:])

    other = teacher_config("vggt", [*TRUNK, "model.encoder_depth=0", "model.patch_embed=conv_stem_pos"])
    other["train"]["init"] = str(folder)
    with pytest.raises(TeacherError) as err:
        initial_weights(other, build_model(other).state_dict())
    assert "model.encoder_depth: 1 there, 0 here" in str(err.value)
    assert "model.patch_embed: 'conv_stem' there, 'conv_stem_pos' here" in str(err.value)


def test_a_vggt_teacher_cannot_start_a_pi3_one(tmp_path):
    pi3_cfg, _, vggt_cfg, vggt = models()
    folder = save_teacher(vggt, vggt_cfg, tmp_path / "vggt", {"training": {"steps": 0}})
    pi3_cfg["train"]["init"] = str(folder)
    with pytest.raises(TeacherError, match="holds a vggt teacher .* cannot start a pi3 one"):
        initial_weights(pi3_cfg, build_model(pi3_cfg).state_dict())


def test_an_encoder_without_a_convolutional_stem_is_refused():
    with pytest.raises(RecipeError, match="model.encoder_depth: 2 blocks go over a convolutional stem; give "
                                          "model.patch_embed=conv_stem or conv_stem_pos"):
        teacher_config("vggt", ["model.encoder_depth=2", "model.patch_embed=conv"])
