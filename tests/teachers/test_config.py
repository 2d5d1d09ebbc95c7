"""Teacher configurations are validated like recipes: every problem at once, with its dotted path."""

import pytest

from primeify.pipeline.recipe import RecipeError
from primeify.teachers.config import build_model, teacher_config


def test_defaults_are_the_shipped_teachers_and_build():
    cfg = teacher_config("pi3")
    assert cfg["name"] == "pi3-s" and cfg["data"]["height"] % 14 == 0 and cfg["data"]["width"] % 14 == 0
    model = build_model(teacher_config("vggt", ["model.embed_dim=32", "model.num_heads=2", "model.depth=1"]))
    assert len(model.aggregator.global_blocks) == 1 and not model.training


def test_every_problem_is_reported_at_once_with_the_closest_key():
    with pytest.raises(RecipeError) as info:
        teacher_config("vggt", ["model.embed_dmi=64", "data.height=100", "data.min_views=9", "data.max_views=4",
                                "train.mixed_precision=fp8", "data.pan_min=70", "data.pan_max=60"])
    errors = "\n".join(info.value.errors)
    assert "model.embed_dmi: unknown key; did you mean 'model.embed_dim'?" in errors
    assert "data.height: 100 is not a multiple of the patch size 14" in errors
    assert "data.min_views: 9 is above data.max_views 4" in errors
    assert "'fp8' is not allowed; allowed: 'no', 'bf16'" in errors
    assert "data.pan_min: 70.0 is above data.pan_max 60.0" in errors


def test_the_training_scenes_turn_the_aims_and_order_the_views_as_the_configuration_asks():
    import torch

    from primeify.teachers.config import scene_options
    from primeify.teachers.trainer import training_batch

    data = teacher_config("vggt", ["data.height=28", "data.width=28", "data.pan_min=20", "data.pan_max=60"])["data"]
    assert scene_options(data) == {"pan": (20.0, 60.0), "shuffle": False}
    assert scene_options({"height": 28}) == {"pan": (0.0, 0.0), "shuffle": False}  # a card from before either
    assert teacher_config("pi3")["data"]["pan_max"] == 0.0 < teacher_config("vggt")["data"]["pan_max"]  # as shipped
    panned = training_batch(data, 0, range(1))["extrinsics"]
    fixed = training_batch({**data, "pan_min": 0.0, "pan_max": 0.0}, 0, range(1))["extrinsics"]
    assert not torch.allclose(panned, fixed)
    shuffled = training_batch({**data, "shuffle_views": True}, 0, range(1))["extrinsics"]
    assert not torch.equal(shuffled, panned)
    assert sorted(map(tuple, shuffled[0].flatten(1).tolist())) == sorted(map(tuple, panned[0].flatten(1).tolist()))


def test_keys_of_the_other_architecture_are_refused():
    with pytest.raises(RecipeError, match="model.head_dim: unknown key"):
        teacher_config("vggt", ["model.head_dim=96"])


def test_a_conflicting_backbone_is_an_error_not_an_override():
    with pytest.raises(RecipeError, match="conflicts with --backbone vggt"):
        teacher_config("vggt", ["backbone=pi3"])
    with pytest.raises(RecipeError, match="has no teacher configuration; allowed: vggt, pi3"):
        teacher_config("da3")


def test_held_out_scenes_keep_the_default_cameras_whatever_the_training_drew():
    from primeify.adapters import get_adapter
    from primeify.teachers.evaluate import evaluate_teacher

    small = ["model.embed_dim=32", "model.num_heads=2", "model.depth=1", "data.height=28", "data.width=28"]
    model = build_model(teacher_config("vggt", small), seed=0)
    reports = [evaluate_teacher(get_adapter("vggt"), model, teacher_config("vggt", [*small, *pan])["data"], (3,), 1)
               for pan in (["data.pan_min=0", "data.pan_max=0"], ["data.pan_min=20", "data.pan_max=60"],
                           ["data.shuffle_views=true"])]
    assert reports[0] == reports[1] == reports[2]


def test_a_saved_configuration_keeps_what_it_trained_with_for_keys_it_predates(tmp_path):
    import yaml

    from primeify.teachers.config import dump_teacher_config, load_teacher_config

    cfg = teacher_config("vggt")
    assert cfg["camera_phase"]["steps"] > 0 and cfg["data"]["pan_max"] > 0  # today's defaults
    old = {k: v for k, v in cfg.items() if k != "camera_phase"}
    old["data"] = {k: v for k, v in cfg["data"].items() if not k.startswith("pan_")}
    (tmp_path / "old.yaml").write_text(yaml.safe_dump(old))
    loaded = load_teacher_config(tmp_path / "old.yaml", "vggt")
    assert loaded["camera_phase"]["steps"] == 0 and loaded["data"]["pan_max"] == 0.0
    dump_teacher_config(cfg, tmp_path / "new.yaml")  # a configuration with every key loads as saved
    assert load_teacher_config(tmp_path / "new.yaml", "vggt") == cfg
