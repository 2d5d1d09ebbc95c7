"""Run ``primeify <argv>`` with one fault injected (used by test_faults.py in a child process).

    python fault_driver.py FAULT -- convert --backbone ... --out DIR ...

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
    from primeify import convert, export
    from primeify.distill import checkpoint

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


if __name__ == "__main__":
    fault, sep, *argv = sys.argv[1:]
    assert sep == "--", "usage: fault_driver.py FAULT -- primeify arguments"
    import torch

    torch.set_num_threads(1)  # every run of a comparison computes alike, bit for bit
    # Ctrl-C as in a terminal, also where the test runner was started in the background (a shell without job control
    # starts background commands with SIGINT ignored, and the children inherit that)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    install(fault)
    from primeify.cli import main

    sys.exit(main(argv))
