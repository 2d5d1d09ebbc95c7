"""Run folders: what ``primeify convert`` and ``primeify teacher train`` promise about ``--out``.

A folder holds one run: its resolved configuration (``recipe.yaml`` or ``teacher.yaml``), what it was
started from (``run.json``), ``train/`` (checkpoints and the log) and, once done, the results.

- Nothing in the folder changes before every check has passed.
- ``--resume`` continues with the *saved* configuration and teacher; an override, recipe or
  ``--weights`` that would change them is refused, naming each key (only `MAY_CHANGE_ON_RESUME`, which
  does not change what is trained, may change). A run that never reached a checkpoint restarts from step 0.
- ``--overwrite`` moves the old run aside into ``.replaced/`` and deletes it only once the new run has
  completed; a new run that fails before its first checkpoint puts it back.
- A run that never reached a checkpoint holds nothing to lose: a plain rerun starts it again.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ..distill.checkpoint import latest_checkpoint
from ..errors import InputError, InputNotFoundError, RunExistsError
from .recipe import RecipeError

__all__ = ["RunFolder", "flatten", "changed_keys", "refuse_changes", "MAY_CHANGE_ON_RESUME", "REPLACED", "RUN_RECORD"]

REPLACED = ".replaced"
RUN_RECORD = "run.json"
# Keys that only say how often to log, checkpoint and score, or how many processes read the data: a resumed run
# trains the same with any value.
MAY_CHANGE_ON_RESUME = ("data.workers", "distill.log_every", "distill.checkpoint_every", "distill.keep_checkpoints",
                        "train.log_every", "train.checkpoint_every", "train.keep_checkpoints",
                        "train.eval_every", "train.eval_views", "train.eval_scenes")


def flatten(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        out.update(flatten(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
    return out


def changed_keys(saved: dict[str, Any], wanted: dict[str, Any], may_change: Sequence[str] = MAY_CHANGE_ON_RESUME
                 ) -> list[str]:
    """Each dotted key whose value differs between two resolved configurations, outside ``may_change``."""
    have, want = flatten(saved), flatten(wanted)
    keys = [k for k in {**have, **want} if have.get(k) != want.get(k) and k not in may_change]
    return [f"{k} (run: {have.get(k)!r}, given: {want.get(k)!r})" for k in sorted(keys)]


def refuse_changes(saved: dict[str, Any], wanted: dict[str, Any], source: str = "command line") -> None:
    """Raise `RecipeError` naming every key ``wanted`` changes in a resumed run's ``saved`` configuration."""
    changes = changed_keys(saved, wanted)
    if changes:
        raise RecipeError([f"{c}: a resumed run keeps what it was started with; start a new run (another --out, or "
                           "--overwrite) to change it" for c in changes], source)


class RunFolder:
    """The run files of one command in ``out``.

    Args:
        out: the ``--out`` folder.
        files: names of everything a run writes there (configuration first).
        results: the names, among ``files``, that only a completed run has.
        command: how the user reruns it, for hints (``primeify convert --backbone vggt``).
    """

    def __init__(self, out: str | Path, files: Sequence[str], results: Sequence[str], command: str) -> None:
        self.out, self.files, self.results, self.command = Path(out), tuple(files), tuple(results), command

    @property
    def config_path(self) -> Path:
        return self.out / self.files[0]

    def existing(self) -> list[str]:
        return [name for name in self.files if (self.out / name).exists()]

    def checkpoint(self) -> Path | None:
        return latest_checkpoint(self.out / "train") if (self.out / "train").is_dir() else None

    def read_record(self) -> dict[str, Any]:
        path = self.out / RUN_RECORD
        return json.loads(path.read_text()) if path.is_file() else {}

    def check(self, resume: bool, overwrite: bool) -> str:
        """What the command will do: "new", "resume", "restart" (a run without checkpoint) or "replace".

        Reads only; raises with the way forward when the folder holds a run the flags do not cover.
        """
        if resume and overwrite:
            raise InputError("--resume continues the run in --out and --overwrite replaces it: pass one of them")
        existing, hint = self.existing(), f"`{self.command} --out {self.out}"
        if resume:
            if not self.config_path.is_file():
                raise InputNotFoundError(f"--resume: {self.out} holds no run ({self.files[0]} is missing); start one "
                                          "without --resume")
            return "resume"
        if not existing:
            return "new"
        if overwrite:
            return "replace"
        if self.checkpoint() is None and not any(name in existing for name in self.results):
            return "restart"  # it failed before its first checkpoint: nothing to lose
        pending = (f"; the run an --overwrite is replacing is kept in {self.out / REPLACED} until the new one "
                   "completes") if (self.out / REPLACED).exists() else ""
        raise RunExistsError(f"{self.out} already holds a run ({', '.join(existing)}){pending}; continue it with "
                             f"{hint} --resume`, replace it with {hint} --overwrite` (the old run is kept until the "
                             "new one completes), or choose another --out")

    def prepare(self, mode: str, log: Callable[[str], None] = print) -> None:
        """Make the folder ready for ``mode`` (after every check has passed; on the main process only)."""
        if mode == "replace":
            aside = self.out / REPLACED
            if aside.exists():  # an earlier --overwrite never completed: the run it replaced stays the backup
                self._remove(self.existing())
            else:
                aside.mkdir()
                for name in self.existing():
                    (self.out / name).rename(aside / name)
            log(f"the previous run in {self.out} is kept in {aside} until this one completes")
        elif mode == "restart":
            log(f"{self.out} holds a run that never reached a checkpoint; starting it again")
            self._remove(self.existing())
        self.out.mkdir(parents=True, exist_ok=True)

    def finished(self) -> None:
        """The new run completed: the run it replaced can go."""
        shutil.rmtree(self.out / REPLACED, ignore_errors=True)

    def failed(self, log: Callable[[str], None] = print) -> None:
        """The run stopped with an error: bring a replaced run back if the new one saved nothing."""
        aside = self.out / REPLACED
        if self.checkpoint() is not None:
            if aside.exists():
                log(f"{self.out} keeps the new run's checkpoints (`{self.command} --out {self.out} --resume` continues "
                    f"it); the run it replaces stays in {aside} until it completes")
            return
        if aside.exists():
            self._remove(self.existing())
            for path in aside.iterdir():
                path.rename(self.out / path.name)
            aside.rmdir()
            log(f"the new run saved nothing; the previous run in {self.out} is back in place")

    def _remove(self, names: Sequence[str]) -> None:
        for name in names:
            path = self.out / name
            shutil.rmtree(path) if path.is_dir() else path.unlink()
