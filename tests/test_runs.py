"""Run folders through `primeify convert`: --resume keeps the saved recipe, --overwrite loses nothing,
a failed run can be retried, and a recipe cannot contradict --backbone."""

import shutil

import pytest
from safetensors.torch import load_file
from torch.testing import assert_close

from primeify.cli import main
from primeify.model.export import CONFIG_NAME, WEIGHTS_NAME
from primeify.pipeline.runs import REPLACED, changed_keys

FAST = ["data.num_scenes=4", "data.val_samples=2", "data.views=2", "data.height=28", "data.width=28",
        "distill.stage1.epochs=1", "distill.stage2.epochs=1", "distill.checkpoint_every=1"]
LONGER = [*FAST, "distill.stage1.epochs=2", "distill.stage2.epochs=2", "distill.keep_checkpoints=100"]


def convert(out, *argv):
    return main(["convert", "--backbone", "vggt", "--out", str(out), *argv])


def steps(out):
    return sorted(int(p.name.split("-")[1]) for p in (out / "train").glob("checkpoint-*"))


def same_weights(a, b):
    wa, wb = load_file(a / WEIGHTS_NAME), load_file(b / WEIGHTS_NAME)
    assert wa.keys() == wb.keys()
    for key in wa:
        assert_close(wa[key], wb[key], atol=0, rtol=0)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A complete run of 8 steps (non-default epochs), every checkpoint kept."""
    out = tmp_path_factory.mktemp("runs") / "finished"
    assert convert(out, *LONGER) == 0
    return out


def interrupted_copy(finished, tmp_path, at_step):
    """The run as a kill after ``at_step`` would have left it: no results, no later checkpoint."""
    out = tmp_path / "killed"
    shutil.copytree(finished, out)
    for name in ("summary.json", CONFIG_NAME, WEIGHTS_NAME):
        (out / name).unlink()
    for step in steps(out):
        if step > at_step:
            shutil.rmtree(out / "train" / f"checkpoint-{step}")
    return out


def test_resume_uses_the_saved_recipe_not_the_defaults(finished, tmp_path):
    assert steps(finished)[-1] == 8
    out = interrupted_copy(finished, tmp_path, at_step=3)
    saved = (out / "recipe.yaml").read_text()
    assert convert(out, "--resume") == 0  # no overrides: the run's own epochs, not the defaults'
    assert (out / "recipe.yaml").read_text() == saved
    assert steps(out)[-1] == 8
    same_weights(out, finished)


def test_resume_refuses_an_override_that_changes_the_run_and_names_it(finished, tmp_path, capsys):
    out = interrupted_copy(finished, tmp_path, at_step=3)
    before = sorted(p.name for p in (out / "train").iterdir())
    assert convert(out, "--resume", "distill.stage1.lr=5e-4", "data.views=3") == 2
    err = capsys.readouterr().err
    assert "distill.stage1.lr (run: 0.003, given: 0.0005)" in err and "data.views (run: 2, given: 3)" in err
    assert sorted(p.name for p in (out / "train").iterdir()) == before and not (out / CONFIG_NAME).exists()


def test_resume_accepts_the_same_values_and_the_logging_keys(finished, tmp_path):
    out = interrupted_copy(finished, tmp_path, at_step=5)
    assert convert(out, "--resume", *LONGER, "distill.log_every=3") == 0
    same_weights(out, finished)


def test_resume_refuses_another_backbone_or_other_weights(finished, tmp_path, capsys):
    out = interrupted_copy(finished, tmp_path, at_step=3)
    assert main(["convert", "--backbone", "pi3", "--out", str(out), "--resume"]) == 2
    assert "distils 'vggt', not 'pi3'" in capsys.readouterr().err
    tiny = tmp_path / "tiny.safetensors"
    from safetensors.torch import save_file

    from primeify.adapters import get_adapter

    save_file({k: v.contiguous() for k, v in get_adapter("vggt").tiny_model().state_dict().items()}, tiny)
    code = convert(out, "--resume", "--weights", str(tiny))
    assert code == 2 and "resume without --weights" in capsys.readouterr().err


def test_a_failed_overwrite_check_deletes_nothing(finished, tmp_path, capsys):
    out = tmp_path / "kept"
    shutil.copytree(finished, out)
    assert convert(out, "--overwrite", *FAST, "data.batch_size=100") == 2
    assert "fewer than one batch" in capsys.readouterr().err
    same_weights(out, finished)
    assert steps(out) == steps(finished) and not (out / REPLACED).exists()


def test_an_overwrite_that_fails_before_its_first_checkpoint_puts_the_old_run_back(finished, tmp_path, monkeypatch):
    from primeify.distill import trainer

    out = tmp_path / "kept"
    shutil.copytree(finished, out)

    def crash(self, *args, **kwargs):
        raise RuntimeError("simulated crash before the first checkpoint")

    monkeypatch.setattr(trainer.Distiller, "fit", crash)
    with pytest.raises(RuntimeError, match="simulated crash"):  # a crash, not a named error: it propagates
        convert(out, "--overwrite", *FAST, "data.views=3")
    same_weights(out, finished)
    assert (out / "recipe.yaml").read_text() == (finished / "recipe.yaml").read_text() and not (out / REPLACED).exists()


def test_a_completed_overwrite_replaces_the_run(finished, tmp_path):
    out = tmp_path / "replaced"
    shutil.copytree(finished, out)
    assert convert(out, "--overwrite", *FAST) == 0
    assert steps(out)[-1] == 4 and not (out / REPLACED).exists()


def test_a_run_that_failed_before_any_checkpoint_can_simply_be_run_again(tmp_path, monkeypatch, capsys):
    from primeify.distill import trainer

    out = tmp_path / "retry"
    real = trainer.Distiller.fit
    monkeypatch.setattr(trainer.Distiller, "fit", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("crash")))
    with pytest.raises(RuntimeError, match="crash"):
        convert(out, *FAST)
    assert (out / "recipe.yaml").is_file() and not list(out.glob("train/checkpoint-*"))
    monkeypatch.setattr(trainer.Distiller, "fit", real)
    assert convert(out, *FAST) == 0
    assert "never reached a checkpoint" in capsys.readouterr().out
    assert (out / CONFIG_NAME).is_file()


def test_a_folder_holding_a_run_names_both_ways_forward(finished, capsys):
    assert convert(finished, *FAST) == 2
    err = capsys.readouterr().err
    assert "--resume" in err and "--overwrite" in err


def test_resume_and_overwrite_together_are_refused(finished):
    from primeify.pipeline.convert import convert as run

    with pytest.raises(ValueError, match="pass one of them"):
        run("vggt", finished, resume=True, overwrite=True)


@pytest.mark.parametrize("said", ["vggtt", "pi3"])
def test_a_recipe_backbone_that_contradicts_the_flag_is_an_error(tmp_path, capsys, said):
    recipe = tmp_path / "r.yaml"
    recipe.write_text(f"backbone: {said}\n")
    assert convert(tmp_path / "run", "--recipe", str(recipe)) == 2
    err = capsys.readouterr().err
    assert f"says {said!r} but --backbone is 'vggt'" in err and not (tmp_path / "run").exists()


def test_changed_keys_names_every_difference_but_the_allowed_ones():
    saved = {"distill": {"log_every": 1, "stage1": {"lr": 1e-3}}, "data": {"views": 2}}
    wanted = {"distill": {"log_every": 5, "stage1": {"lr": 2e-3}}, "data": {"views": 2}}
    assert changed_keys(saved, wanted) == ["distill.stage1.lr (run: 0.001, given: 0.002)"]
