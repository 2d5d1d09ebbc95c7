"""The end of a command run under a launcher (``torchrun``, ``accelerate launch``): every process leaves
together, its process group destroyed."""

from __future__ import annotations

import torch

__all__ = ["finish"]


def finish(code: int) -> int:
    """End this process's part of a command that exits with ``code``; returns ``code``.

    Under a launcher, a process that succeeded waits here for the others (the main one exports after training),
    then destroys the process group while the interpreter is whole. A process that exits right after its last
    collective can abort ("terminate called without an active exception": a gloo worker thread still releasing
    that collective's tensors as the interpreter is torn down), and the launcher then stops the others, the
    artifact unwritten. A process that failed leaves at once, so that the launcher stops the others: a barrier
    would hang against peers blocked in another collective. The wait is bounded by the group's timeout.
    """
    if code == 0 and torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
    return code
