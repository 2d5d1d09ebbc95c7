"""The example scripts run as a user would run them."""

import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).resolve().parents[1] / "examples").glob("*.py"))


@pytest.mark.parametrize("script", EXAMPLES, ids=lambda p: p.name)
def test_example_runs(script):
    result = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    total = [line.split() for line in result.stdout.splitlines() if line.startswith("total")]
    assert total, "every example ends with a routing report"
    mean, surrogate, exact = map(int, total[-1][1:4])
    if script.name == "distill_your_model.py":  # its calibrated thresholds route: no mode takes every head
        assert exact > 0 and mean > 0 and exact + surrogate + mean > max(mean, surrogate, exact)


def test_the_gpu_script_names_only_options_the_command_line_has():
    import shlex

    from primeify.cli import _build_parser

    text = (Path(__file__).resolve().parents[1] / "examples" / "bench_gpu.sh").read_text().replace("\\\n", " ")
    commands = [shlex.split(line)[1:] for line in text.splitlines() if line.startswith("primeify ")]
    assert len(commands) == 2
    parser = _build_parser()
    for argv in commands:
        parser.parse_args(argv)  # an unknown or misspelt option exits with status 2
