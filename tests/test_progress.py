"""Progress off a terminal: plain lines, no carriage returns; the bars still open after an interruption."""

import re
import subprocess
import sys
from pathlib import Path

from primeify.progress import Progress, open_bars

TRAIN_TINY = Path(__file__).parent / "distill" / "train_tiny.py"


def test_off_a_terminal_progress_is_plain_lines_with_the_losses(capsys):
    bar = Progress(4, 0, "stage1", interval=0.0)
    for step in range(4):
        bar.update(1)
        bar.set_postfix({"router": f"{0.5 / (step + 1):.4f}"})
    bar.close()
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = err.splitlines()
    assert [line.split(",")[0] for line in lines] == [f"stage1: {n}/4 steps ({25 * n} %)" for n in (1, 2, 3, 4)]
    assert lines[0].endswith("router 0.5000") and lines[-1].endswith("router 0.1250")  # each step's own losses
    assert "eta" in lines[0] and "eta" not in lines[-1]


def test_plain_lines_come_at_most_every_interval_and_once_at_the_end(capsys):
    bar = Progress(100, 10, "teacher vggt-s")  # resumed at step 10; a line every 30 s
    for _ in range(90):
        bar.update(1)
    bar.close()
    assert re.fullmatch(r"teacher vggt-s: 100/100 steps \(100 %\), \d+ s\n", capsys.readouterr().err)


def test_a_disabled_bar_counts_silently_and_open_bars_say_where_a_loop_stopped(capsys):
    bar = Progress(10, 2, "stage2", disable=True)
    bar.update(3)
    assert bar in open_bars() and (bar.desc, bar.n, bar.total) == ("stage2", 5, 10)
    bar.close()
    assert bar not in open_bars() and capsys.readouterr().err == ""


def test_a_training_run_logs_no_carriage_returns(tmp_path):
    result = subprocess.run([sys.executable, str(TRAIN_TINY), str(tmp_path), "--steps", "2"], capture_output=True,
                            timeout=600)
    err = result.stderr.decode()  # bytes: text mode would turn each carriage return into a newline
    assert result.returncode == 0, err[-3000:]
    assert "\r" not in err
    assert "stage1: 2/2 steps (100 %)" in err and "stage2: 1/1 steps (100 %)" in err
