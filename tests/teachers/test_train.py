"""`primeify teacher train` end to end in subprocesses: a run, SIGKILL and resume, two processes, refusals."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import kill_at_checkpoint
from safetensors.torch import load_file
from torch.testing import assert_close

from primeify.adapters import get_adapter
from primeify.cli import main
from primeify.teachers import evaluate_teacher
from primeify.teachers.config import build_model, load_teacher_config
from primeify.teachers.run import describe_machine

TINY = ["model.embed_dim=32", "model.num_heads=2", "model.depth=1", "data.height=28", "data.width=28",
        "data.min_views=2", "data.max_views=3", "data.held_out_scenes=1", "train.warmup_steps=2",
        "train.checkpoint_every=2", "train.log_every=1", "camera_phase.steps=0"]
COMMAND = [sys.executable, "-m", "primeify", "teacher", "train", "--backbone", "vggt"]


def train(out, *extra, launcher=COMMAND):
    result = subprocess.run([*launcher, "--out", str(out), *TINY, *extra], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    return result


def final_weights(out, steps):
    return load_file(Path(out) / "train" / f"checkpoint-{steps}" / "weights.safetensors")


def assert_same(a, b, atol=0.0):
    assert a.keys() == b.keys() and a
    for key in a:
        assert_close(a[key], b[key], atol=atol, rtol=0, msg=key)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("teacher")
    result = train(out, "train.steps=24")
    return out, result


def test_a_run_writes_weights_card_config_and_log(reference):
    out, result = reference
    for name in ("model.safetensors", "card.json", "teacher.yaml", "train/log.jsonl"):
        assert (out / name).is_file(), name
    assert "teacher written to" in result.stdout and "held-out synthetic scenes" in result.stdout
    lines = (out / "train" / "log.jsonl").read_text().splitlines()
    assert len(lines) == 24
    machine = json.loads((out / "card.json").read_text())["training"]["machine"]
    assert machine == describe_machine("cpu") and machine["cpu"] and machine["threads"] >= 1  # what its wall time means
    assert f"({machine['cpu']}, {machine['threads']} threads)" in result.stdout


@pytest.mark.slow
def test_resume_after_sigkill_gives_the_same_weights_and_logs_each_step_once(reference, tmp_path):
    out = tmp_path / "killed"
    kill_at_checkpoint([*COMMAND, "--out", str(out), *TINY, "train.steps=24"], out, 4)
    assert not (out / "model.safetensors").exists()
    train(out, "--resume")  # the saved configuration, no overrides needed
    assert_same(final_weights(out, 24), final_weights(reference[0], 24))
    assert (out / "model.safetensors").read_bytes() == (reference[0] / "model.safetensors").read_bytes()
    assert len((out / "train" / "log.jsonl").read_text().splitlines()) == 24


@pytest.mark.slow
def test_two_gloo_processes_give_the_weights_of_one(reference, tmp_path):
    torchrun = str(Path(sys.executable).parent / "torchrun")
    launcher = [torchrun, "--standalone", "--nproc_per_node", "2", "-m", "primeify", "teacher", "train",
                "--backbone", "vggt"]
    train(tmp_path / "two", "train.steps=24", launcher=launcher)
    card = (tmp_path / "two" / "card.json").read_text()
    assert '"processes": 2' in card  # really one run on two processes
    # the same up to the order of float sums: the gloo mean and the one process's sum round differently, and Adam
    # carries that on (2.3e-5 at most after 24 steps on an AMD EPYC, on weights of 0.13); a process that trained on
    # other samples would move its weights by about lr = 1e-3 a step
    assert_same(final_weights(tmp_path / "two", 24), final_weights(reference[0], 24), atol=1e-4)


@pytest.mark.slow
def test_held_out_scores_during_training_are_the_checkpoints_and_change_no_weight(reference, tmp_path):
    out = tmp_path / "scored"
    train(out, "train.steps=24", "train.eval_every=12", "train.eval_views=2", "train.eval_scenes=1")
    assert_same(final_weights(out, 24), final_weights(reference[0], 24))  # the RNG is restored after each
    rows = [json.loads(line) for line in (out / "train" / "held_out.jsonl").read_text().splitlines()]
    assert [(r["step"], r["views"], r["scenes"]) for r in rows] == [(12, 2, 1), (24, 2, 1)]
    cfg = load_teacher_config(out / "teacher.yaml")
    model = build_model(cfg)
    model.load_state_dict(final_weights(out, 24))
    scores = evaluate_teacher(get_adapter("vggt"), model, cfg["data"], (2,), 1)["views"]["2"]["teacher"]
    assert rows[1] == pytest.approx({"step": 24, "views": 2, "scenes": 1, **scores}, rel=1e-6)


def test_resume_refuses_an_override_that_changes_the_run(reference, capsys):
    out = reference[0]
    assert main(["teacher", "train", "--backbone", "vggt", "--out", str(out), "--resume", "train.lr=0.1"]) == 2
    err = capsys.readouterr().err
    assert "train.lr (run: 0.001, given: 0.1)" in err and "keeps what it was started with" in err
    same = ["train.lr=1e-3", "train.steps=24", "train.eval_every=5"]  # the saved values, however written, and scoring
    assert main(["teacher", "train", "--backbone", "vggt", "--out", str(out), "--resume", *same]) == 0


def test_a_second_run_into_the_same_folder_is_refused(reference, capsys):
    assert main(["teacher", "train", "--backbone", "vggt", "--out", str(reference[0]), *TINY]) == 2
    assert "already holds a run" in capsys.readouterr().err and (reference[0] / "card.json").is_file()


@pytest.mark.slow
def test_correspondence_supervision_adds_its_term_and_trains_the_global_heads(tmp_path):
    short = ["train.steps=2", "train.checkpoint_every=2"]
    train(tmp_path / "plain", *short)
    train(tmp_path / "match", *short, "loss.match=0.5")
    rows = [json.loads(line) for line in (tmp_path / "match" / "train" / "log.jsonl").read_text().splitlines()]
    assert all(math.isfinite(r["match"]) and r["match"] > 0 for r in rows)
    assert "match" not in (tmp_path / "plain" / "train" / "log.jsonl").read_text()
    key = "aggregator.global_blocks.0.attn.qkv.weight"
    plain, match = final_weights(tmp_path / "plain", 2)[key], final_weights(tmp_path / "match", 2)[key]
    assert (plain - match).abs().max() > 1e-6
