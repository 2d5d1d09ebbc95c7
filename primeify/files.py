"""The mode a new file gets: 0o666 less the umask, as for every other file of a folder.

`tempfile.mkstemp` and safetensors' writer (0.8) both create files 0o600, readable by their owner only,
which made artifacts and checkpoints private in folders whose other files everyone can read.
"""

from __future__ import annotations

import os

__all__ = ["default_mode"]


def default_mode() -> int:
    """0o666 less the process's umask. Reading the umask means setting it; it is set back at once, and to
    0o077 meanwhile, so that a file another thread makes in that instant errs on the private side."""
    mask = os.umask(0o077)
    os.umask(mask)
    return 0o666 & ~mask
