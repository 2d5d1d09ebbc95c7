"""The end of a launched run, and `primeify convert` under torchrun: two gloo processes exit cleanly and export
the artifact of one process."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from torch.testing import assert_close

from primeify.cli.processes import finish
from primeify.model.export import CONFIG_NAME, WEIGHTS_NAME

# The smallest demo run: 4 scenes in batches of 2 (one sample per process), 2 steps per stage, default dropout.
TINY = ["data.num_scenes=4", "data.val_samples=2", "data.views=2", "data.height=28", "data.width=28",
        "data.batch_size=2", "distill.stage1.epochs=1", "distill.stage2.epochs=1"]


def convert(out: Path, *launcher: str) -> tuple[dict, dict, str]:
    """Run the README's command under ``launcher``; (weights, artifact config, stdout) once it exited cleanly."""
    result = subprocess.run([*launcher, "-m", "primeify", "convert", "--backbone", "vggt", "--out", str(out), *TINY],
                            capture_output=True, text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert result.returncode == 0 and "terminate called" not in result.stderr, result.stderr[-3000:]
    return load_file(out / WEIGHTS_NAME), json.loads((out / CONFIG_NAME).read_text()), result.stdout


@pytest.mark.slow
def test_two_processes_convert_to_the_artifact_of_one(tmp_path):
    torchrun = Path(sys.executable).parent / "torchrun"
    if not torchrun.exists():
        pytest.fail("torchrun (from torch) is missing")
    one, one_config, _ = convert(tmp_path / "one", sys.executable)
    two, two_config, stdout = convert(tmp_path / "two", str(torchrun), "--standalone", "--nproc_per_node", "2")
    assert stdout.count("DEMONSTRATION") == 2  # really one run on two processes
    assert one.keys() == two.keys() and one
    for key in one:  # equal up to the float rounding of gloo's gradient all-reduce
        assert_close(two[key], one[key], atol=1e-5, rtol=0, msg=key)
    for layer, tau in one_config["thresholds"].items():
        assert two_config["thresholds"][layer] == pytest.approx(tau, rel=1e-5)


def test_finish_destroys_the_process_group_only_after_success():
    torch.distributed.init_process_group("gloo", store=torch.distributed.HashStore(), rank=0, world_size=1)
    try:
        assert finish(1) == 1 and torch.distributed.is_initialized()  # a failed process leaves at once
        assert finish(0) == 0 and not torch.distributed.is_initialized()
    finally:
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    assert finish(0) == 0  # and without a process group there is nothing to end
