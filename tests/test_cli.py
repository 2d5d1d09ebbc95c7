import json
import re
import shlex
import signal
import subprocess
import sys
import time

import pytest
from helpers import slow_routing_on_a_fake_clock

from primeify.cli import main


def test_console_script_help_runs_in_a_fresh_process():
    out = subprocess.run([sys.executable, "-m", "primeify", "--help"], capture_output=True, text=True, check=True)
    assert "bench" in out.stdout


def test_bench_layer_json_reports_the_three_timings(capsys):
    assert main(["bench", "layer", "--tokens", "64", "--dim", "32", "--heads", "4", "--repeats", "1",
                 "--fractions", "0.5,0.25,0.25", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    row = report["results"][0]
    assert row["tokens"] == 64 and row["counts"] == [2, 1, 1]
    assert row["original_s"] > 0 and row["prime_s"] > 0 and row["floor_s"] > 0
    assert row["speedup"] == pytest.approx(row["original_s"] / row["prime_s"])


@pytest.mark.parametrize("argv,message", [
    (["bench", "layer", "--dim", "30", "--heads", "4"], "not divisible"),
    (["bench", "layer", "--fractions", "0.5,0.5,0.5", "--tokens", "8", "--dim", "8", "--heads", "2"], "sum to 1"),
])
def test_bad_usage_exits_2_with_a_message(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        code = main(argv)
        raise SystemExit(code)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_bench_model_reports_rows_and_gates_short_inputs(capsys):
    argv = ["bench", "--backbone", "vggt", "--fractions", "0.5,0.25,0.25", "--frames", "1,2", "--repeats", "1",
            "--warmup", "0", "--height", "28", "--width", "28", "--json", "--no-memory"]
    assert main([*argv, "--min-tokens", "20"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert "forced" in report["mode"]
    one, two = report["rows"]
    assert (one["frames"], one["tokens"], two["tokens"]) == (1, 9, 18)  # 5 special tokens + 2x2 patches per frame
    assert not one["routed"] and not two["routed"]  # 9 and 18 < 20: exact
    assert one["original_s"] > 0 and one["prime_flops"] == one["original_flops"]
    assert main([*argv, "--min-tokens", "0"]) == 0
    routed = json.loads(capsys.readouterr().out)["rows"][1]
    assert routed["routed"] and routed["prime_flops"] != routed["original_flops"]  # router + modes, not 4 exact heads


def test_bench_model_needs_one_routing_source(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["bench", "--backbone", "vggt", "--frames", "1"])
    assert exit_info.value.code == 2 and "exactly one of --artifact" in capsys.readouterr().err


def test_bench_calibrates_min_tokens_so_prime_is_never_routed_where_it_is_slower(capsys, monkeypatch):
    slow_routing_on_a_fake_clock(monkeypatch)  # routing 50 fake ms slower per layer call
    argv = ["bench", "--backbone", "vggt", "--fractions", "0.5,0.25,0.25", "--frames", "1,2", "--repeats", "2",
            "--warmup", "0", "--height", "28", "--width", "28", "--no-flops", "--json", "--no-memory"]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["min_tokens_calibrated"] and not any(row["routed"] for row in report["rows"])
    assert main([*argv, "--min-tokens", "0"]) == 0  # without calibration the slow routing shows
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert all(row["routed"] and row["prime_s"] > row["original_s"] for row in rows)


def test_bench_can_skip_heads_in_both_models(capsys):
    argv = ["bench", "--backbone", "vggt", "--fractions", "0.5,0.25,0.25", "--frames", "1", "--repeats", "1",
            "--warmup", "0", "--height", "28", "--width", "28", "--no-flops", "--json", "--min-tokens", "0", "--no-memory"]
    assert main([*argv, "--without", "point_head"]) == 0
    assert json.loads(capsys.readouterr().out)["rows"][0]["prime_s"] > 0
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, "--without", "pointhead"])
    assert exit_info.value.code == 2 and "it has aggregator, camera_head" in capsys.readouterr().err


def _default_sigint():
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # a shell's background job ignores SIGINT, and so would its children


def interrupt(command, out, checkpoint, file="trainer_state.json"):
    """``primeify COMMAND`` in a subprocess, sent SIGINT once ``file`` of its run's ``checkpoint`` (a folder of
    train/, or "" for train/ itself) exists: (exit code, stderr)."""
    proc = subprocess.Popen([sys.executable, "-m", "primeify", *command], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint)
    deadline = time.time() + 300
    while not (out / "train" / checkpoint / file).exists():
        assert proc.poll() is None and time.time() < deadline, proc.communicate()[1][-3000:]
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    return proc.wait(timeout=120), proc.stderr.read()


def assert_one_line_with_the_resume_command(code, err, out, command, where):
    from primeify.distill.checkpoint import latest_checkpoint

    assert code == 130 and "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
    line = err.strip().splitlines()[-1]
    resume = shlex.join(["primeify", *command, "--resume"])
    match = re.fullmatch(rf"primeify: interrupted at {where} step \d+/\d+; `{re.escape(resume)}` continues the run "
                         r"from (checkpoint-\d+)", line)
    assert match, line
    assert match.group(1) == latest_checkpoint(out / "train").name
    assert not list((out / "train").glob(".*"))  # no half-written checkpoint left


def test_sigint_during_convert_prints_where_it_stopped_and_how_to_resume(tmp_path):
    out = tmp_path / "run"
    command = ["convert", "--backbone", "vggt-omega", "--out", str(out), "data.views=2", "data.num_scenes=8",
               "data.val_samples=2", "distill.checkpoint_every=2", "distill.stage1.epochs=100"]
    code, err = interrupt(command, out, "checkpoint-4")
    assert_one_line_with_the_resume_command(code, err, out, command, "stage1")


def test_sigint_before_the_first_checkpoint_says_the_same_command_starts_the_run_again(tmp_path):
    out = tmp_path / "run"
    command = ["convert", "--backbone", "vggt-omega", "--out", str(out), "data.views=2", "data.num_scenes=8",
               "data.val_samples=2", "distill.log_every=1", "distill.checkpoint_every=100000", "distill.stage1.epochs=100"]
    code, err = interrupt(command, out, "", file="log.jsonl")  # logged its first step
    assert code == 130 and "Traceback" not in err, err[-3000:]
    line = err.strip().splitlines()[-1]
    assert re.fullmatch(rf"primeify: interrupted at stage1 step \d+/400, before the first checkpoint; "
                        rf"`{re.escape(shlex.join(['primeify', *command]))}` starts the run again", line), line


def test_sigint_during_teacher_train_prints_where_it_stopped_and_how_to_resume(tmp_path):
    out = tmp_path / "teacher"
    command = ["teacher", "train", "--backbone", "vggt", "--out", str(out), "model.embed_dim=32", "model.num_heads=2",
               "model.depth=1", "data.height=28", "data.width=28", "data.min_views=2", "data.max_views=3",
               "train.checkpoint_every=2", "train.steps=100000", "camera_phase.steps=0"]
    code, err = interrupt(command, out, "checkpoint-4")
    assert_one_line_with_the_resume_command(code, err, out, command, "teacher vggt-s")


@pytest.mark.parametrize("command", [["eval", "--backbone", "vggt"],
                                     ["bench", "--backbone", "vggt", "--fractions", "0.5,0.25,0.25", "--frames", "1"]])
def test_plot_without_matplotlib_exits_2_before_any_work(command, monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if it were not installed
    with pytest.raises(SystemExit) as exit_info:
        main([*command, "--plot", str(tmp_path / "figure.png")])
    out, err = capsys.readouterr()
    assert exit_info.value.code == 2 and out == ""  # nothing ran
    assert "--plot needs matplotlib" in err and "pip install 'primeify[plots]'" in err


@pytest.mark.parametrize("command", [["convert", "--out", "OUT"], ["inspect"], ["bench", "--fractions", "0.5,0.25,0.25"]])
def test_generic_backbone_on_the_command_line_points_to_the_python_api(command, tmp_path, capsys):
    command = [str(tmp_path / "run") if word == "OUT" else word for word in command]
    with pytest.raises(SystemExit) as exit_info:
        main([command[0], "--backbone", "generic", *command[1:]])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "no built-in architecture" in err and "primeify.wrap(model, 'generic'" in err
    assert not (tmp_path / "run").exists()


def test_verbose_is_taken_before_and_after_the_command():
    from primeify.cli import _build_parser

    parser = _build_parser()
    assert parser.parse_args(["--verbose", "recipes", "list"]).verbose
    assert parser.parse_args(["recipes", "list", "-v"]).verbose
    assert parser.parse_args(["bench", "layer", "--verbose"]).verbose
    assert not hasattr(parser.parse_args(["recipes", "list"]), "verbose")
