"""Whole distillation runs in subprocesses: resume after SIGKILL, and 2 processes vs 1."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from safetensors.torch import load_file
from torch.testing import assert_close

SCRIPT = Path(__file__).with_name("train_tiny.py")


def run(out, *args, launcher=(sys.executable,)):
    result = subprocess.run([*launcher, str(SCRIPT), str(out), *args], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    return load_file(Path(out) / "final.safetensors")


def assert_same_weights(a, b, atol=1e-6):
    assert a.keys() == b.keys() and a
    for key in a:
        assert_close(a[key], b[key], atol=atol, rtol=0, msg=key)


# The runs that both loader settings are compared with, each made once for the module.
@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    return run(tmp_path_factory.mktemp("uninterrupted"), "--steps", "8")  # read on the training thread


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    return run(tmp_path_factory.mktemp("one"), "--steps", "4")  # with the default dropout, drawn per sample


@pytest.mark.slow
@pytest.mark.parametrize("workers", ["0", "2"])
def test_resume_after_sigkill_ends_with_the_same_weights(uninterrupted, tmp_path, workers):
    out, temp = tmp_path / "killed", tmp_path / "killed-temp"
    temp.mkdir()  # a killed process cannot remove the temp folder (pymp-*) its loader workers made: keep it here
    proc = subprocess.Popen([sys.executable, str(SCRIPT), str(out), "--steps", "8", "--step-delay", "0.2",
                             "--workers", workers], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "TMPDIR": str(temp)})
    deadline = time.time() + 300
    while not (out / "checkpoint-4" / "trainer_state.json").exists():
        assert proc.poll() is None and time.time() < deadline, "the run ended before its first checkpoint"
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "final.safetensors").exists()
    resumed = run(out, "--steps", "8", "--resume", "latest", "--workers", workers)
    assert_same_weights(resumed, uninterrupted)
    lines = (out / "log.jsonl").read_text().splitlines()
    assert len(lines) == 8 + 4  # each step logged once, even the replayed ones


@pytest.mark.slow
@pytest.mark.parametrize("workers", ["0", "2"])
def test_two_gloo_processes_match_one_on_the_same_global_batch(one_process, tmp_path, workers):
    if shutil.which("torchrun") is None and not (Path(sys.executable).parent / "torchrun").exists():
        pytest.fail("torchrun (from torch) is missing")
    torchrun = str(Path(sys.executable).parent / "torchrun")
    two = run(tmp_path / "two", "--steps", "4", "--workers", workers,  # each process reads its share of the batch
              launcher=(torchrun, "--standalone", "--nproc_per_node", "2"))
    assert (tmp_path / "two" / "processes.txt").read_text() == "2"  # really one run on two processes
    # Up to the float rounding of gloo's gradient all-reduce, which AdamW's normalised step turns into up to ~0.1 % of
    # a step (lr 1e-2) on weights whose gradient is near zero: 1.3e-5 measured with 2 threads a process. A wrong share
    # of the batch moves every weight by whole steps.
    assert_same_weights(two, one_process, atol=5e-5)


def test_resume_latest_without_checkpoint_is_a_clear_error(tmp_path):
    result = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path), "--resume", "latest"], capture_output=True, text=True)
    assert result.returncode != 0 and "no complete checkpoint" in result.stderr
