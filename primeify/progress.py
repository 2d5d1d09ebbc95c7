"""Progress of the training loops: a tqdm bar on a terminal, plain periodic lines anywhere else.

A bar redraws itself with carriage returns, which turn a log file or a CI log into one huge line, so when
stderr is not a terminal a line such as ``stage1: 40/100 steps (40 %), 12 s, eta 18 s, router 0.1234`` is
printed at most every ``interval`` seconds, and once at the end. Bars that are still open say where an
interrupted command stopped (`open_bars`).
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

__all__ = ["Progress", "open_bars"]

_OPEN: list[Progress] = []  # created and not closed yet, oldest first


class Progress:
    """Counts a loop's steps; shows them as a tqdm bar (``stream`` a terminal) or as plain lines.

    Args:
        total: the loop's steps.
        initial: steps already done (a resumed run).
        desc: what the loop is, first on every line ("stage1").
        disable: count, but show nothing (processes other than the main one).
        interval: seconds between two plain lines.
        stream: where to write (default stderr).
    """

    def __init__(self, total: int, initial: int = 0, desc: str = "", *, disable: bool = False,
                 interval: float = 30.0, stream: TextIO | None = None) -> None:
        self.total, self.n, self.desc = total, initial, desc
        self.stream = stream or sys.stderr
        self.interval, self.initial = interval, initial
        self.postfix: dict[str, Any] = {}
        self._began = self._last = time.monotonic()
        self._shown = initial  # the step of the last plain line
        terminal = not disable and getattr(self.stream, "isatty", lambda: False)()
        self._lines = not disable and not terminal
        self._bar = None
        if terminal:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True, file=self.stream)
        _OPEN.append(self)

    def update(self, steps: int = 1) -> None:
        """``steps`` more steps done. A plain line, when one is due, shows the state before them: the
        postfix set after the previous update belongs to that step."""
        if self._lines and self.n > self._shown and time.monotonic() - self._last >= self.interval:
            self._line()
        self.n += steps
        if self._bar is not None:
            self._bar.update(steps)

    def set_postfix(self, values: dict[str, Any]) -> None:
        """Figures shown after the count (the step's losses)."""
        self.postfix = dict(values)
        if self._bar is not None:
            self._bar.set_postfix(values)

    def close(self, summary: bool = True) -> None:
        """End the bar. A terminal's bar stays drawn; in plain mode a last line comes, unless ``summary`` is
        False (an interrupted command, which says where it stopped in its own words)."""
        if self in _OPEN:
            _OPEN.remove(self)
        if self._bar is not None:
            self._bar.close()
        elif self._lines and summary and self.n > self._shown:
            self._line()

    def _line(self) -> None:
        now = time.monotonic()
        elapsed, done = now - self._began, self.n - self.initial
        parts = [f"{self.n}/{self.total} steps ({100 * self.n / max(1, self.total):.0f} %)", f"{elapsed:.0f} s"]
        if 0 < done and self.n < self.total:
            parts.append(f"eta {elapsed / done * (self.total - self.n):.0f} s")
        parts += [f"{key} {value}" for key, value in self.postfix.items()]
        print(f"{self.desc}: " + ", ".join(parts), file=self.stream, flush=True)
        self._last, self._shown = now, self.n


def open_bars() -> list[Progress]:
    """Bars created and not closed yet, oldest first: where a loop that was interrupted stopped."""
    return list(_OPEN)
