"""Training checkpoints without pickles: tensors in safetensors, everything else in JSON.

``checkpoint-<step>/`` holds the trainable weights (``weights.safetensors``), the optimizer's
tensors and hyperparameters (``optimizer.safetensors`` + ``optimizer.json``), the scheduler's
and trainer's state (``trainer_state.json``) and each process's RNG state
(``rng-<rank>.safetensors``). A checkpoint is written into a temporary folder and renamed into
place, so a crash leaves either the whole checkpoint or none; older ones are removed only after
the new one is complete. A checkpoint damaged later (a truncated copy, a full disk) is skipped by
`latest_checkpoint` with a warning naming it, so that ``--resume`` continues from the previous one.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import Tensor

from ..errors import CheckpointError
from ..files import default_mode

__all__ = ["save_checkpoint", "checkpoint_all_processes", "load_checkpoint", "list_checkpoints", "latest_checkpoint",
           "checkpoint_problem", "rng_state", "set_rng_state", "append_jsonl", "truncate_jsonl"]

_PATTERN = re.compile(r"checkpoint-(\d+)$")
_FILES = ("weights.safetensors", "optimizer.safetensors", "optimizer.json", "trainer_state.json")
_log = logging.getLogger(__name__)


def list_checkpoints(folder: str | Path) -> list[Path]:
    """Complete checkpoints in ``folder``, oldest first."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in folder.iterdir() if p.is_dir() and (m := _PATTERN.match(p.name))
             and (p / "trainer_state.json").is_file()]
    return [p for _, p in sorted(found)]


def latest_checkpoint(folder: str | Path) -> Path | None:
    """The newest checkpoint in ``folder`` whose files are all readable. Newer damaged ones are skipped
    with a warning that names them, so that a resumed run continues from the previous complete one."""
    damaged = []
    for path in reversed(list_checkpoints(folder)):
        problem = checkpoint_problem(path)
        if problem is None:
            break
        damaged.append(f"{path} ({problem})")
    else:
        path = None
    if damaged:
        _log.warning("skipping damaged checkpoint(s) %s; %s", "; ".join(damaged),
                     f"resuming from {path.name}" if path else "no complete checkpoint is left")
    return path


def checkpoint_problem(path: str | Path) -> str | None:
    """What is wrong with the checkpoint folder ``path`` (a missing, truncated or unparsable file), or None.

    Reads only the JSON files and the safetensors headers, which cover the files' exact lengths.
    """
    path = Path(path)
    for name in (*_FILES, *sorted(p.name for p in path.glob("rng-*.safetensors"))):
        file = path / name
        try:
            if name.endswith(".json"):
                json.loads(file.read_text())
            else:
                with safe_open(file, "pt"):
                    pass
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, SafetensorError) as exc:
            return f"{name}: {exc}"
    return None


def rng_state() -> dict[str, Tensor]:
    state = {"cpu": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.stack(torch.cuda.get_rng_state_all())
    return state


def set_rng_state(state: dict[str, Tensor]) -> None:
    torch.set_rng_state(state["cpu"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(list(state["cuda"]))


def _optimizer_to_files(optimizer: torch.optim.Optimizer) -> tuple[dict[str, Tensor], dict[str, Any]]:
    sd = optimizer.state_dict()
    tensors = {}
    scalars: dict[str, dict[str, Any]] = {}
    for index, state in sd["state"].items():
        for key, value in state.items():
            if isinstance(value, Tensor):
                tensors[f"{index}.{key}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(index), {})[key] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _optimizer_from_files(tensors: dict[str, Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        index, key = name.split(".", 1)
        state.setdefault(int(index), {})[key] = value
    for index, values in meta["scalars"].items():
        state.setdefault(int(index), {}).update(values)
    return {"state": state, "param_groups": meta["param_groups"]}


def save_checkpoint(folder: str | Path, step: int, *, weights: dict[str, Tensor], optimizer: torch.optim.Optimizer,
                    trainer_state: dict[str, Any], rng: dict[int, dict[str, Tensor]], keep: int) -> Path:
    """Write ``checkpoint-<step>`` atomically and keep the newest ``keep`` checkpoints."""
    folder = Path(folder)
    final = folder / f"checkpoint-{step}"
    tmp = folder / f".checkpoint-{step}.tmp"
    for stale in folder.glob(".checkpoint-*.tmp"):  # left behind by a write that was killed
        shutil.rmtree(stale, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        save_file({k: v.detach().cpu().contiguous() for k, v in weights.items()}, tmp / "weights.safetensors")
        opt_tensors, opt_meta = _optimizer_to_files(optimizer)
        save_file(opt_tensors, tmp / "optimizer.safetensors")
        (tmp / "optimizer.json").write_text(json.dumps(opt_meta))
        for rank, state in rng.items():
            save_file({k: v.contiguous() for k, v in state.items()}, tmp / f"rng-{rank}.safetensors")
        (tmp / "trainer_state.json").write_text(json.dumps(trainer_state, indent=2))
        mode = default_mode()
        for f in tmp.iterdir():  # on disk before the rename makes the checkpoint visible; not safetensors' 0o600
            os.chmod(f, mode)
            with open(f, "rb") as handle:
                os.fsync(handle.fileno())
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:  # Ctrl-C or a full disk half way: no partial checkpoint is left behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for old in list_checkpoints(folder)[:-keep]:
        shutil.rmtree(old)
    return final


def checkpoint_all_processes(accelerator: Any, folder: str | Path, step: int, *, weights: dict[str, Tensor],
                             optimizer: torch.optim.Optimizer, trainer_state: dict[str, Any], keep: int) -> None:
    """`save_checkpoint` from the main process with every process's RNG state; all processes wait for it."""
    from accelerate.utils import gather_object

    rngs = gather_object([rng_state()]) if accelerator.num_processes > 1 else [rng_state()]
    if accelerator.is_main_process:
        save_checkpoint(folder, step, weights=weights, optimizer=optimizer, trainer_state=trainer_state,
                        rng=dict(enumerate(rngs)), keep=keep)
    accelerator.wait_for_everyone()


def load_checkpoint(path: str | Path, rank: int = 0) -> dict[str, Any]:
    """Everything `save_checkpoint` wrote: weights, optimizer state dict, trainer state, this rank's RNG."""
    path = Path(path)
    try:
        rng_file = path / f"rng-{rank}.safetensors"
        return {
            "weights": load_file(path / "weights.safetensors"),
            "optimizer": _optimizer_from_files(load_file(path / "optimizer.safetensors"),
                                               json.loads((path / "optimizer.json").read_text())),
            "trainer_state": json.loads((path / "trainer_state.json").read_text()),
            "rng": load_file(rng_file) if rng_file.is_file() else None,
        }
    except (OSError, ValueError, KeyError, SafetensorError) as exc:
        raise CheckpointError(f"checkpoint {path} is incomplete or corrupt ({type(exc).__name__}: {exc}); resume from "
                              "an older one (delete this one) or start over") from exc


def append_jsonl(path: str | Path, record: dict[str, Any]) -> None:
    """One JSON line appended to a run's log."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def truncate_jsonl(path: str | Path, key: str, last: int) -> None:
    """Drop the log lines whose ``key`` is past ``last`` (the resumed checkpoint): every step is logged once."""
    path = Path(path)
    if path.is_file():
        lines = [line for line in path.read_text().splitlines() if line and json.loads(line)[key] <= last]
        path.write_text("".join(line + "\n" for line in lines))
