"""Writing files: atomically (a killed write never leaves half a file), with the mode of the folder's other files.

`tempfile.mkstemp` and safetensors' writer (0.8) both create files 0o600, readable by their owner only,
which made artifacts and checkpoints private in folders whose other files everyone can read.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["default_mode", "atomic_write", "write_json"]


def default_mode() -> int:
    """0o666 less the process's umask. Reading the umask means setting it; it is set back at once, and to
    0o077 meanwhile, so that a file another thread makes in that instant errs on the private side."""
    mask = os.umask(0o077)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write(target: Path, write: Callable[[str], Any]) -> None:
    """``write(tmp)`` a temporary file beside ``target``, then rename it over ``target``: readers see the old
    file or the new one, never a part. Temporary files a killed write left behind are removed first."""
    for stale in target.parent.glob(f".{target.name}.*"):
        stale.unlink(missing_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, default_mode())  # not mkstemp's (nor safetensors') 0o600: as readable as the rest of the folder
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_json(target: Path, data: dict[str, Any]) -> None:
    """``data`` as indented JSON at ``target``, atomically."""
    atomic_write(target, lambda f: Path(f).write_text(json.dumps(data, indent=2) + "\n"))
