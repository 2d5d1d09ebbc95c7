"""`primeify convert` end to end on the tiny VGGT twin and synthetic scenes, and its bad inputs."""

import json

import pytest
import torch
from torch.testing import assert_close

import primeify
from primeify.adapters import get_adapter
from primeify.cli import main
from primeify.model.export import CONFIG_NAME, WEIGHTS_NAME
from primeify.teachers.source import resolve_teacher

FAST = ["data.num_scenes=4", "data.val_samples=2", "data.views=2", "data.height=28", "data.width=28",
        "distill.stage1.epochs=1", "distill.stage2.epochs=1", "distill.checkpoint_every=1"]


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert main(["convert", "--backbone", "vggt", "--out", str(out), *FAST]) == 0
    return out


def test_demo_writes_artifact_recipe_summary_and_checkpoints(demo_run, capsys):
    for name in (CONFIG_NAME, WEIGHTS_NAME, "recipe.yaml", "summary.json", "train/log.jsonl"):
        assert (demo_run / name).is_file(), name
    summary = json.loads((demo_run / "summary.json").read_text())
    assert summary["demo"] and [s["name"] for s in summary["stages"]] == ["stage1", "stage2"]
    assert summary["stages"][0]["steps"] == 2 and summary["thresholds"]["mode"] == "calibrate"
    assert sum(summary["held_out"]["mix"].values()) == pytest.approx(1.0)


def test_the_demo_distils_the_shipped_trained_teacher_and_says_so(demo_run):
    summary = json.loads((demo_run / "summary.json").read_text())
    assert summary["teacher"]["kind"] == "trained" and summary["teacher"]["name"] == "vggt-s"
    assert summary["teacher"]["description"].startswith("trained synthetic teacher vggt-s, held-out AUC@30 = ")


def test_the_artifact_loads_back_into_a_fresh_teacher(demo_run):
    adapter = get_adapter("vggt")
    model = primeify.wrap(resolve_teacher(adapter)[0], artifact=demo_run)
    assert all(layer.policy.name == "probe" for layer in primeify.prime_layers(model).values())  # the demo's criterion
    meta = json.loads((demo_run / CONFIG_NAME).read_text())
    written = meta["thresholds"]["aggregator.global_blocks.0.attn"]["tau_high"]
    assert model.aggregator.global_blocks[0].attn.tau_high == written
    budget = meta["probe_budget"]["aggregator.global_blocks.0.attn"]
    summary = json.loads((demo_run / "summary.json").read_text())
    assert model.aggregator.global_blocks[0].attn.probe_budget == budget == summary["probe_budget"]["budget"] > 0
    images = torch.rand(1, 2, 3, 28, 28)
    with torch.no_grad():
        out = adapter.forward(model, images)
    assert all(torch.isfinite(v).all() for v in out.values())


def test_a_second_run_into_the_same_folder_is_refused_without_losing_anything(demo_run, capsys):
    before = sorted(p.name for p in (demo_run / "train").iterdir())
    assert main(["convert", "--backbone", "vggt", "--out", str(demo_run), *FAST]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert sorted(p.name for p in (demo_run / "train").iterdir()) == before


def test_resume_of_a_finished_run_reproduces_its_weights(demo_run, tmp_path):
    from safetensors.torch import load_file

    before = load_file(demo_run / WEIGHTS_NAME)
    assert main(["convert", "--backbone", "vggt", "--out", str(demo_run), "--resume", *FAST]) == 0
    after = load_file(demo_run / WEIGHTS_NAME)
    for key in before:
        assert_close(after[key], before[key], atol=0, rtol=0)


@pytest.mark.parametrize("argv,message", [
    (["--data", "/nonexistent/folder"], "no such folder"),
    (["distill.stage1.lrr=1"], "did you mean 'distill.stage1.lr'"),
    (["--recipe", "nope"], "no shipped recipe"),
])
def test_bad_inputs_exit_2_and_write_nothing(tmp_path, capsys, argv, message):
    out = tmp_path / "run"
    assert main(["convert", "--backbone", "pi3", "--out", str(out), *argv]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_weights_of_another_backbone_are_refused(tmp_path, capsys):
    from safetensors.torch import save_file

    folder = tmp_path / "checkpoint"  # a DA3-layout folder holding Pi3 weights; depth-anything-3 is installed in CI
    folder.mkdir()
    save_file({k: v.contiguous() for k, v in get_adapter("pi3").tiny_model().state_dict().items()},
              folder / "model.safetensors")
    (folder / "config.json").write_text(json.dumps({"model_name": "da3-small"}))
    code = main(["convert", "--backbone", "da3", "--weights", str(folder), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2 and "does not fit this da3 (da3-small) model: missing keys" in err
    assert "unexpected keys" in err and "camera_decoder.blocks.0.attn.qkv.weight" in err  # what the file holds instead
    assert not (tmp_path / "run").exists()


def write_images(folder, count, size: tuple[int, int] = (28, 28), corrupt=()):
    """``count`` random ``size`` (height, width) PNG frames; those in ``corrupt`` hold no image."""
    from PIL import Image

    folder.mkdir(parents=True)
    g = torch.Generator().manual_seed(0)
    for i in range(count):
        path = folder / f"frame_{i:03d}.png"
        if i in corrupt:
            path.write_bytes(b"not an image")
        else:
            pixels = (torch.rand(*size, 3, generator=g) * 255).to(torch.uint8).numpy()
            Image.fromarray(pixels).save(path)


@pytest.mark.slow
def test_convert_on_an_image_folder_skips_and_counts_unreadable_images(tmp_path, capsys):
    data = tmp_path / "scenes"
    write_images(data / "a", 6, corrupt=(2,))
    write_images(data / "b", 6)
    out = tmp_path / "run"
    with pytest.warns(UserWarning, match="frame_002"):
        code = main(["convert", "--backbone", "pi3", "--data", str(data), "--out", str(out), "--recipe", "demo",
                     "data.views=2", "data.val_samples=1", "distill.stage1.epochs=1", "distill.stage2.epochs=1"])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert "DEMONSTRATION" not in printed.out and "teacher: trained synthetic teacher pi3-s" in printed.out  # real data
    summary = json.loads((out / "summary.json").read_text())
    assert any("frame_002" in p for p in summary["skipped_images"])
    assert summary["train_samples"] >= 2


def test_an_empty_data_folder_is_refused(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["convert", "--backbone", "pi3", "--data", str(tmp_path / "empty"), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "holds no images, neither directly nor in its sub-folders" in err and not (tmp_path / "run").exists()


def test_held_out_folder_samples_come_from_scenes_never_trained_on(tmp_path):
    from primeify.pipeline.convert import build_datasets

    data = tmp_path / "scenes"
    for name in ("a", "b", "c"):
        write_images(data / name, 4)
    recipe = {"source": "folder", "path": str(data), "views": 2, "sampling": "stride", "stride": 1, "val_samples": 3}
    train, val, _ = build_datasets(get_adapter("pi3"), recipe, seed=0)
    train_scenes = {train[i]["scene_id"] for i in range(len(train))}
    val_scenes = {val[i]["scene_id"] for i in range(len(val))}
    assert len(val) == 3 and val_scenes == {"b", "c"} and train_scenes == {"a"}


def test_one_scene_gives_frame_disjoint_held_out_samples_and_says_so(tmp_path):
    from primeify.pipeline.convert import build_datasets

    write_images(tmp_path / "only", 9)
    recipe = {"source": "folder", "path": str(tmp_path / "only"), "views": 3, "sampling": "stride", "stride": 1,
              "val_samples": 1}
    notes = []
    train, val, _ = build_datasets(get_adapter("pi3"), recipe, seed=0, log=notes.append)
    held = {p for p in val[0]["paths"]}
    assert len(val) == 1 and len(train) == 2 and all(not held & set(train[i]["paths"]) for i in range(len(train)))
    assert "not scene-disjoint" in notes[0]


def test_an_artifact_with_tuned_projections_loads_onto_the_original_weights_and_leaves_them_alone(tmp_path):
    out = tmp_path / "tuned"
    assert main(["convert", "--backbone", "pi3", "--out", str(out), *FAST, "distill.stage2.lr=1e-2",
                 "distill.stage2.train_exact_projections=true"]) == 0
    adapter = get_adapter("pi3")
    original = resolve_teacher(adapter, record=json.loads((out / "summary.json").read_text())["teacher"])[0]
    before = {k: v.clone() for k, v in original.state_dict().items()}
    model = primeify.wrap(original, artifact=out)  # the fingerprint is of the original weights
    assert json.loads((out / CONFIG_NAME).read_text())["config"]["tuned_projections"]
    layers = primeify.prime_layers(model)
    assert all(not torch.equal(layer.tuned.qkv.weight, layer.base.qkv.weight) for layer in layers.values())
    primeify.load(model, out)  # a second load passes the fingerprint check: base is still the original
    images = torch.rand(1, 2, 3, 28, 28)
    with torch.no_grad():
        primeify.set_policy(model, "exact")
        exact = adapter.forward(model, images)
        plain = adapter.forward(primeify.unwrap(model), images)
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())
    for key in plain:
        assert_close(exact[key], plain[key], rtol=0, atol=0)


def test_an_image_the_backbone_cannot_take_is_skipped_before_training_with_its_reason(tmp_path, capsys):
    from PIL import Image

    data = tmp_path / "scenes"
    wide = (28, 224)  # VGGT widens every frame to 518: wide frames keep its sequences short (70x518: 5 x 37 patches)
    write_images(data / "a", 6, wide)
    write_images(data / "b", 6, wide)
    Image.new("RGB", (2000, 20)).save(data / "a" / "frame_099.png")  # 518 x 0 after VGGT's resize
    out = tmp_path / "run"
    with pytest.warns(UserWarning, match=r"frame_099.png: 2000x20 pixels would become 518x0 for vggt"):
        code = main(["convert", "--backbone", "vggt", "--data", str(data), "--out", str(out), "--recipe", "demo",
                     "data.views=2", "data.val_samples=1", "distill.stage1.epochs=1", "distill.stage2.epochs=1"])
    assert code == 0, capsys.readouterr().err
    assert any(p.endswith("frame_099.png") for p in json.loads((out / "summary.json").read_text())["skipped_images"])


def test_frames_of_different_sizes_in_a_scene_are_named_in_a_warning(tmp_path):
    from PIL import Image

    from primeify.data.folders import ImageSequences

    write_images(tmp_path / "a", 3)
    Image.new("RGB", (40, 30)).save(tmp_path / "a" / "frame_003.png")
    with pytest.warns(UserWarning, match=r"scene 'a': its frames have 2 sizes \(28x28 and 40x30"):
        ImageSequences(tmp_path / "a", views=2)


def test_the_demo_renders_at_its_trained_teachers_own_resolution(tmp_path, demo_run):
    from primeify.pipeline.recipe import load_recipe
    from primeify.teachers import read_card, shipped_teacher_dir

    data = read_card(shipped_teacher_dir("pi3"))["config"]["data"]
    sized = [o for o in FAST if not o.startswith(("data.height", "data.width"))]
    assert main(["convert", "--backbone", "pi3", "--out", str(tmp_path / "pi3"), *sized]) == 0
    recipe = load_recipe(tmp_path / "pi3" / "recipe.yaml")["data"]
    assert (recipe["height"], recipe["width"]) == (data["height"], data["width"])
    assert load_recipe(demo_run / "recipe.yaml")["data"]["height"] == 28  # a size on the command line wins
