import pytest
import yaml

from primeify.pipeline.recipe import RecipeError, dump_recipe, list_recipes, load_recipe, parse_overrides, validate_recipe

BACKBONES = ["vggt", "vggt-omega", "pi3", "da3", "generic"]


def test_every_shipped_recipe_validates():
    assert {"demo", "paper", "vggt", "vggt-omega", "pi3", "da3"} <= set(list_recipes())
    for name in list_recipes():
        recipe = load_recipe(name, backbone="vggt" if name in ("demo", "paper") else None, backbones=BACKBONES)
        assert recipe["version"] == 1 and recipe["distill"]["stage1"]["lr"] > 0


def test_all_errors_reported_at_once_with_dotted_paths_and_suggestions():
    with pytest.raises(RecipeError) as info:
        load_recipe("demo", ["distill.stage1.lrr=1", "data.views=two", "export.thresholds=auto", "surgery.dropot=0.2"],
                    backbone="vggt")
    errors = info.value.errors
    assert len(errors) == 4
    text = "\n".join(errors)
    assert "did you mean 'distill.stage1.lr'?" in text and "did you mean 'surgery.dropout'?" in text
    assert "data.views: expected int, got str 'two'" in text
    assert "allowed: 'fixed', 'calibrate'" in text


def test_numbers_are_coerced_and_overrides_go_through_the_validator(tmp_path):
    path = tmp_path / "r.yaml"
    path.write_text("backbone: pi3\ndistill:\n  stage1:\n    lr: 1e-4\n    epochs: 2.0\n")
    assert yaml.safe_load(path.read_text())["distill"]["stage1"]["lr"] == "1e-4"  # why coercion is needed
    recipe = load_recipe(path, ["distill.stage2.lr=5e-5", "data.views=6"])
    assert recipe["distill"]["stage1"]["lr"] == 1e-4 and recipe["distill"]["stage1"]["epochs"] == 2
    assert recipe["distill"]["stage2"]["lr"] == 5e-5 and recipe["data"]["views"] == 6
    assert recipe["data"]["batch_size"] == 1  # defaults filled in
    dump_recipe(recipe, tmp_path / "resolved.yaml")
    assert validate_recipe(yaml.safe_load((tmp_path / "resolved.yaml").read_text())) == recipe


def test_cross_field_and_required_errors():
    with pytest.raises(RecipeError, match="backbone: required"):
        validate_recipe({})
    with pytest.raises(RecipeError, match="'vgg' is not known; allowed: vggt"):
        validate_recipe({"backbone": "vgg"}, backbones=BACKBONES)
    with pytest.raises(RecipeError, match="must be below export.tau_high"):
        validate_recipe({"backbone": "pi3", "export": {"tau_low": 0.3, "tau_high": 0.2}})
    with pytest.raises(RecipeError, match="data.path: required"):
        validate_recipe({"backbone": "pi3", "data": {"source": "folder"}})
    with pytest.raises(RecipeError, match="version: 2 is not allowed"):
        validate_recipe({"backbone": "pi3", "version": 2})
    with pytest.raises(RecipeError, match="expected a mapping"):
        validate_recipe({"backbone": "pi3", "data": 3})


def test_unknown_recipe_names_and_bad_overrides():
    with pytest.raises(RecipeError, match="did you mean 'demo'"):
        load_recipe("dmo")
    with pytest.raises(RecipeError, match="dotted.key=value"):
        parse_overrides(["lr"])
    assert parse_overrides(["a.b=1", "a.c=x", "d="]) == {"a": {"b": 1, "c": "x"}, "d": None}


def test_a_folder_named_like_a_recipe_does_not_shadow_it(tmp_path, monkeypatch):
    (tmp_path / "demo").mkdir()  # e.g. the output of a previous demo run
    monkeypatch.chdir(tmp_path)
    assert load_recipe("demo", backbone="vggt")["data"]["source"] == "synthetic"


def test_fp16_is_refused_since_its_loss_scaling_would_have_to_step_the_optimizer():
    with pytest.raises(RecipeError, match="distill.mixed_precision: 'fp16' is not allowed; allowed: 'auto', 'no', 'bf16'"):
        load_recipe("vggt", ["distill.mixed_precision=fp16"])


def test_fixed_relative_thresholds_must_be_above_uniform_and_absolute_ones_at_most_one():
    with pytest.raises(RecipeError, match="export.tau_high: 0.2 is at most uniform attention in relative units"):
        load_recipe("vggt", ["export.thresholds=fixed"])  # the paper's 0.01 / 0.2 are absolute
    assert load_recipe("vggt", ["export.thresholds=fixed", "surgery.saliency=absolute"])["export"]["tau_high"] == 0.2
    with pytest.raises(RecipeError, match="above 1, the largest absolute saliency"):
        load_recipe("vggt", ["surgery.saliency=absolute", "export.tau_high=3"])


def test_the_surgery_section_is_primeconfig_with_the_recipe_defaults_stated_once():
    from dataclasses import fields

    from primeify.layers.config import CHOICES, PrimeConfig
    from primeify.pipeline.recipe import RECIPE_SURGERY_DEFAULTS, SCHEMA

    base = PrimeConfig()
    names = {f.name for f in fields(PrimeConfig)}
    for key, field in SCHEMA["surgery"].items():
        assert key in names, key
        assert field.default == RECIPE_SURGERY_DEFAULTS.get(key, getattr(base, key)), key
        if key in CHOICES and not isinstance(field.default, bool):
            assert field.choices == CHOICES[key], key
    recipe = load_recipe("vggt", ["surgery.query=mean", "surgery.min_tokens=0"], backbone="vggt")
    assert PrimeConfig.from_any(recipe["surgery"]).query == "mean"  # a recipe's surgery section is a PrimeConfig


def test_data_workers_is_auto_or_a_bounded_count_and_may_change_on_resume():
    from primeify.pipeline.runs import changed_keys

    assert load_recipe("vggt")["data"]["workers"] == "auto"
    assert load_recipe("vggt", ["data.workers=3"])["data"]["workers"] == 3
    with pytest.raises(RecipeError) as info:
        load_recipe("vggt", ["data.workers=some", "distill.seed=-1"])
    assert info.value.errors == ["data.workers: 'some' is not allowed; allowed: 'auto' or a number",
                                 "distill.seed: -1 is below the minimum 0"]  # derived seeds take no negative part
    for bad, error in (("-1", "below the minimum 0"), ("65", "above the maximum 64"), ("true", "got bool True")):
        with pytest.raises(RecipeError, match=f"data.workers: .*{error}"):
            load_recipe("vggt", [f"data.workers={bad}"])
    assert changed_keys(load_recipe("vggt"), load_recipe("vggt", ["data.workers=2"])) == []  # trains the same


def test_min_tokens_is_measured_by_default_and_takes_a_count_or_auto():
    assert all(load_recipe(name, backbone=name)["surgery"]["min_tokens"] == "auto" for name in ("vggt", "pi3", "da3"))
    assert load_recipe("vggt", ["surgery.min_tokens=512"], backbone="vggt")["surgery"]["min_tokens"] == 512
    for bad, message in (("autp", "'autp' is not allowed; allowed: 'auto' or a number"), ("-1", "below the minimum 0")):
        with pytest.raises(RecipeError, match=message):
            load_recipe("vggt", [f"surgery.min_tokens={bad}"], backbone="vggt")


def test_the_paper_recipe_is_the_paper_s_method_for_any_backbone():
    from primeify.layers.config import PrimeConfig

    for backbone in ("vggt", "pi3"):
        recipe = load_recipe("paper", backbone=backbone)
        surgery, export = recipe["surgery"], recipe["export"]
        assert recipe["backbone"] == backbone and surgery["saliency"] == "absolute" and surgery["min_tokens"] == 0
        assert (export["thresholds"], export["tau_low"], export["tau_high"]) == ("fixed", PrimeConfig.tau_low,
                                                                               PrimeConfig.tau_high) == ("fixed", 0.01, 0.2)
        assert recipe["distill"]["stage2"]["mix"] == "surrogate_exact" and not recipe["distill"]["stage2"]["train_routers"]
        assert recipe["distill"]["stage1"]["epochs"] == 10 and recipe["distill"]["seed"] == 67
