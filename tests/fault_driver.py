"""Run ``primeify <argv>`` with one fault injected (used by test_faults.py in a child process).

    python fault_driver.py FAULT -- convert --backbone ... --out DIR ...
    python fault_driver.py --serve

``--serve`` runs many: it reads jobs, one JSON line each, ``{"fault": FAULT, "argv": [...], "stdout": FILE,
"stderr": FILE}``, forks a child for each that goes on as ``fault_driver.py FAULT -- argv`` would, its output in
the two files, and answers each job with a line holding the child's exit status as `subprocess` gives it (-N:
killed by signal N). torch and primeify are imported once, before the forks: most of what a fresh process takes.

FAULT is one of
    none                          no fault (the reference run, and the resumes)
    kill-after-checkpoint:N:SIG   the process gets SIG (KILL or INT) right after its N-th checkpoint
    kill-in-checkpoint:N          SIGKILL half way through writing the N-th checkpoint's optimizer file
    kill-in-calibration:SIG       SIG while the thresholds are being calibrated
    kill-in-export:SIG            SIG half way through writing the artifact's weights
    enospc-checkpoint:N           the N-th checkpoint finds the disk full
    enospc-export                 the artifact's weights find the disk full
"""

import errno
import json
import os
import signal
import sys
from pathlib import Path


def _die(sig: str) -> None:
    os.kill(os.getpid(), getattr(signal, f"SIG{sig}"))
    if sig == "KILL":  # never returns
        raise AssertionError("still alive after SIGKILL")


def _half_written(path: str | Path, data: bytes, sig: str) -> None:
    Path(path).write_bytes(data[: len(data) // 2])
    _die(sig)


def install(fault: str) -> None:
    from primeify.distill import checkpoint
    from primeify.model import export
    from primeify.pipeline import convert

    kind, *args = fault.split(":")
    if kind == "none":
        return
    saves = {"count": 0}
    original_save = checkpoint.save_checkpoint

    def counted(*a, **k):
        saves["count"] += 1
        return saves["count"]

    if kind == "kill-after-checkpoint":
        n, sig = int(args[0]), args[1]

        def save(*a, **k):
            path = original_save(*a, **k)
            if counted() == n:
                _die(sig)
            return path

        checkpoint.save_checkpoint = save
    elif kind == "kill-in-checkpoint":
        n, original_file = int(args[0]), checkpoint.save_file

        def save(*a, **k):
            if counted() == n:
                def torn(tensors, path, metadata=None):
                    if Path(path).name == "optimizer.safetensors":
                        from safetensors.torch import save as to_bytes

                        _half_written(path, to_bytes(tensors), "KILL")
                    original_file(tensors, path, metadata=metadata)

                checkpoint.save_file = torn
            return original_save(*a, **k)

        checkpoint.save_checkpoint = save
    elif kind == "enospc-checkpoint":
        n = int(args[0])

        def save(*a, **k):
            if counted() == n:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(a[0]))
            return original_save(*a, **k)

        checkpoint.save_checkpoint = save
    elif kind == "kill-in-calibration":
        sig, original_calibrate = args[0], convert.calibrate_thresholds

        def calibrate(*a, **k):
            _die(sig)
            return original_calibrate(*a, **k)

        convert.calibrate_thresholds = calibrate
    elif kind in ("kill-in-export", "enospc-export"):
        original_file = export.save_file

        def save_file(tensors, path, metadata=None):
            if kind == "enospc-export":
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
            from safetensors.torch import save as to_bytes

            _half_written(path, to_bytes(tensors, metadata=metadata), args[0])
            original_file(tensors, path, metadata=metadata)

        export.save_file = save_file
    else:
        raise SystemExit(f"unknown fault {fault!r}")


def serve() -> dict:
    """Fork each job of stdin and answer it with the child's exit status once it ends; returns in each child,
    with its job, its stdin /dev/null and its stdout and stderr the job's files."""
    for line in sys.stdin:
        job = json.loads(line)
        pid = os.fork()
        if pid == 0:
            for fd, path, flags in ((0, os.devnull, os.O_RDONLY), (1, job["stdout"], os.O_WRONLY | os.O_CREAT),
                                    (2, job["stderr"], os.O_WRONLY | os.O_CREAT)):
                opened = os.open(path, flags)
                os.dup2(opened, fd)
                os.close(opened)
            return job
        print(os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]), flush=True)
    sys.exit(0)


if __name__ == "__main__":
    import torch

    torch.set_num_threads(1)  # every run of a comparison computes alike, bit for bit
    if sys.argv[1:] == ["--serve"]:
        # what every run imports, once for all the forks: most of a fresh process's start
        import torch._dynamo  # noqa: F401  (by the first optimizer)

        import primeify.cli  # noqa: F401

        job = serve()
        fault, argv = job["fault"], job["argv"]
    else:
        fault, sep, *argv = sys.argv[1:]
        assert sep == "--", "usage: fault_driver.py FAULT -- primeify arguments"
    # Ctrl-C as in a terminal, also where the test runner was started in the background (a shell without job control
    # starts background commands with SIGINT ignored, and the children inherit that)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    install(fault)
    from primeify.cli import main

    sys.exit(main(argv))
