"""Fault injection: a `primeify convert` killed (SIGKILL, SIGINT) at random steps of stage 1 and stage 2,
during calibration, a checkpoint write and the artifact write, or stopped by a full disk, with its newest
checkpoint or artifact damaged afterwards, always finishes on `--resume` with the artifact an
uninterrupted run writes, bit for bit, and never loses an earlier artifact.

Each run is a child process (`fault_driver.py`) with one thread, so that every run computes alike. The
uninterrupted reference is a fresh process; the faulted runs and their resumes are forked from one
`fault_driver.py --serve`, which imports torch and primeify once (a fresh process spends most of its 2.5 s
there): each still is a process of its own, killed or exiting as a fresh one would, and must write the fresh
process's artifact.
"""

import json
import os
import random
import select
import shutil
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from safetensors.torch import load_file
from torch.testing import assert_close

from primeify.model.export import CONFIG_NAME, WEIGHTS_NAME
from primeify.pipeline.runs import REPLACED

pytestmark = pytest.mark.slow  # two whole runs a test

DRIVER = Path(__file__).with_name("fault_driver.py")
# 4 scenes, batch 2: stage 1 runs checkpoints 1-4, stage 2 checkpoints 5-8.
RECIPE = ["data.num_scenes=4", "data.val_samples=2", "data.views=2", "data.height=28", "data.width=28",
          "distill.stage1.epochs=2", "distill.stage2.epochs=2", "distill.checkpoint_every=1"]
STEPS = 8
_draw = random.Random(2026)
STAGE1, STAGE2 = sorted(_draw.sample(range(1, 5), 2)), sorted(_draw.sample(range(5, STEPS), 2))


Run = Callable[..., subprocess.CompletedProcess]  # (out, fault="none", *extra options)


def convert_argv(out: Path, *extra: str) -> list[str]:
    return ["convert", "--backbone", "vggt-omega", "--out", str(out), *RECIPE, *extra]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Iterator[Run]:
    """Runs forked from one `fault_driver.py --serve`: ``run(out, fault, *extra)`` as `subprocess.run` reports it."""
    logs = tmp_path_factory.mktemp("fault-logs")
    with (logs / "serve.err").open("w") as serve_err:
        server = subprocess.Popen([sys.executable, str(DRIVER), "--serve"], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, stderr=serve_err, text=True, start_new_session=True)
    jobs, requests, answers = 0, server.stdin, server.stdout
    assert requests is not None and answers is not None

    def forked(out: Path, fault: str = "none", *extra: str) -> subprocess.CompletedProcess:
        nonlocal jobs
        jobs += 1
        argv, stdout, stderr = convert_argv(out, *extra), logs / f"{jobs}.out", logs / f"{jobs}.err"
        requests.write(json.dumps({"fault": fault, "argv": argv, "stdout": str(stdout), "stderr": str(stderr)}) + "\n")
        requests.flush()
        if not select.select([answers], [], [], 300)[0]:
            os.killpg(server.pid, signal.SIGKILL)  # the hung run too: it is in the server's session
            pytest.fail(f"{fault} ran for over 300 s")
        status = answers.readline()
        assert status, f"the fault driver ended: {(logs / 'serve.err').read_text()[-3000:]}"
        return subprocess.CompletedProcess(argv, int(status), stdout.read_text(), stderr.read_text())

    yield forked
    requests.close()  # no more jobs: the server exits
    server.wait(timeout=60)


def artifact(out: Path) -> dict:
    return load_file(out / WEIGHTS_NAME)


def assert_same_artifact(out: Path, reference: Path) -> None:
    got, want = artifact(out), artifact(reference)
    assert got.keys() == want.keys()
    for key in want:
        assert_close(got[key], want[key], atol=0, rtol=0, msg=key)
    assert (out / CONFIG_NAME).read_text() != ""
    assert not list(out.glob(".*.tmp")) and not list(out.glob("." + WEIGHTS_NAME + ".*"))  # no leftovers


def finish(run: Run, out: Path) -> None:
    """--resume until the run completes (a fault never needs more than one)."""
    result = run(out, "none", "--resume")
    assert result.returncode == 0, result.stderr[-3000:]


def assert_killed(result: subprocess.CompletedProcess, sig: str) -> None:
    if sig == "KILL":
        assert result.returncode == -9, result.stderr[-3000:]
    else:  # Ctrl-C: a one-line message that says how to continue, and exit status 130
        assert result.returncode == 130, result.stderr[-3000:]
        assert "--resume" in result.stderr and "Traceback" not in result.stderr


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("faults") / "reference"
    result = subprocess.run([sys.executable, str(DRIVER), "none", "--", *convert_argv(out)], capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    return out


FAULTS = ([(f"kill-after-checkpoint:{n}:KILL", "KILL") for n in STAGE1 + STAGE2]
          + [(f"kill-after-checkpoint:{STAGE2[0]}:INT", "INT"), (f"kill-in-checkpoint:{STAGE1[1]}", "KILL"),
             ("kill-in-calibration:KILL", "KILL"), ("kill-in-calibration:INT", "INT"),
             ("kill-in-export:KILL", "KILL"), ("kill-in-export:INT", "INT")])


@pytest.mark.parametrize("fault,sig", FAULTS, ids=[f for f, _ in FAULTS])
def test_a_killed_run_resumes_to_the_uninterrupted_artifact(reference, run, tmp_path, fault, sig):
    out = tmp_path / "run"
    assert_killed(run(out, fault), sig)
    assert not (out / WEIGHTS_NAME).exists() or (out / CONFIG_NAME).exists()  # never half an artifact
    finish(run, out)
    assert_same_artifact(out, reference)


@pytest.mark.parametrize("fault", ["enospc-checkpoint:3", "enospc-export"])
def test_a_full_disk_fails_cleanly_and_the_run_resumes(reference, run, tmp_path, fault):
    out = tmp_path / "run"
    result = run(out, fault)
    assert result.returncode == 1 and "No space left on device" in result.stderr, result.stderr[-3000:]
    assert "Traceback" not in result.stderr
    finish(run, out)
    assert_same_artifact(out, reference)


def test_a_damaged_newest_checkpoint_is_skipped_on_resume(reference, run, tmp_path):
    out = tmp_path / "run"
    assert_killed(run(out, f"kill-after-checkpoint:{STAGE2[1]}:KILL"), "KILL")
    newest = out / "train" / f"checkpoint-{STAGE2[1]}" / "weights.safetensors"
    newest.write_bytes(newest.read_bytes()[:100])  # truncated, as by a crash of the machine
    finish(run, out)
    assert_same_artifact(out, reference)


def test_a_damaged_artifact_is_refused_and_rewritten_by_resume(reference, run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    weights = out / WEIGHTS_NAME
    weights.write_bytes(weights.read_bytes()[:-64])
    check = subprocess.run([sys.executable, "-m", "primeify", "eval", "--backbone", "vggt-omega", "--artifact", str(out)],
                           capture_output=True, text=True, timeout=300)
    assert check.returncode == 2 and WEIGHTS_NAME in check.stderr and "Traceback" not in check.stderr
    finish(run, out)
    assert_same_artifact(out, reference)


@pytest.mark.parametrize("fault,sig", [(f"kill-after-checkpoint:{STAGE1[0]}:KILL", "KILL"),
                                       ("kill-in-export:KILL", "KILL")])
def test_an_interrupted_overwrite_never_loses_the_earlier_artifact(reference, run, tmp_path, fault, sig):
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    assert_killed(run(out, fault, "--overwrite"), sig)
    assert_same_artifact(out / REPLACED, reference)  # the earlier run, whole, until the new one completes
    finish(run, out)
    assert_same_artifact(out, reference)
    assert not (out / REPLACED).exists()


def test_a_run_whose_loader_workers_read_the_scenes_resumes_from_ctrl_c_to_the_uninterrupted_artifact(reference, run, tmp_path):
    out = tmp_path / "run"  # the reference's scenes were rendered on the training thread (workers: auto, none on a CPU)
    assert_killed(run(out, f"kill-after-checkpoint:{STAGE1[0]}:INT", "data.workers=2"), "INT")
    finish(run, out)  # with the saved data.workers=2
    assert_same_artifact(out, reference)
