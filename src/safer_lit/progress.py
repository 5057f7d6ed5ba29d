"""Progress bars that are informative at a terminal and quiet under CI.

Long loops (episodes, instances, training epochs, sweep jobs) go through
:func:`progress`. Set ``CI=true`` or ``SAFER_LIT_QUIET=1`` to silence them;
CI sets the former. Text bars are used in notebooks too, so executed copies
under ``build/`` stay readable without widget state.

:class:`StatusLines` is the terminal side of the notebook runner: a few live
lines (which cell runs, the kernel's own progress bar) redrawn in place, with
finished lines kept above them.
"""

from __future__ import annotations

import os
import re
import shutil
import sys
import time
from typing import Callable, Iterable, TextIO, TypeVar

from tqdm import tqdm

__all__ = ["quiet", "progress", "StatusLines"]

T = TypeVar("T")
_TRUE = {"1", "true", "yes", "on"}
#: ANSI control sequences (cursor moves, colours): a relayed line must not move our cursor
_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


def quiet() -> bool:
    """True when progress output should be suppressed (``CI`` or ``SAFER_LIT_QUIET``)."""
    return any(os.environ.get(k, "").strip().lower() in _TRUE for k in ("CI", "SAFER_LIT_QUIET"))


def progress(iterable: Iterable[T], desc: str = "", total: int | None = None, **kwargs) -> Iterable[T]:
    """``tqdm`` over ``iterable`` unless :func:`quiet`; extra keywords go to ``tqdm``."""
    return tqdm(iterable, desc=desc, total=total, disable=quiet(), dynamic_ncols=True, **kwargs)


class StatusLines:
    """Live status lines at the bottom of ``stream``, with finished lines printed above them.

    At a terminal (``live``, by default ``stream.isatty()``) :meth:`set` redraws the lines in
    place, each cut to the terminal's width so that none wraps and the redraw stays aligned.
    Elsewhere (a log file, a pipe) nothing can be redrawn: :meth:`set` prints the lines that
    changed, as ordinary lines, and a change of the later lines alone (a fast inner bar) at
    most once per ``min_interval`` seconds, so a log does not fill with every tick.
    """

    def __init__(self, stream: TextIO | None = None, live: bool | None = None,
                 min_interval: float = 5.0, clock: Callable[[], float] = time.monotonic):
        if min_interval < 0:
            raise ValueError(f"min_interval must be >= 0 seconds; got {min_interval!r}")
        self.stream = stream if stream is not None else sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.live = bool(isatty and isatty()) if live is None else bool(live)
        self.min_interval = min_interval
        self.clock = clock
        self._lines: list[str] = []     # what set() was last given
        self._drawn = 0                 # live mode: how many lines are on the screen
        self._printed: list[str] = []   # line mode: what was last printed
        self._printed_at = float("-inf")

    @staticmethod
    def clean(text: str) -> str:
        """``text`` without ANSI control sequences, tabs as spaces, and no trailing blanks."""
        return _ANSI.sub("", text).replace("\t", "    ").rstrip()

    def _width(self) -> int:
        return max(20, shutil.get_terminal_size().columns - 1)

    def _erase(self) -> str:
        if not self._drawn:
            return ""
        # cursor is at the end of the last drawn line: clear it and each line above it
        return "\r\x1b[K" + "\x1b[A\x1b[K" * (self._drawn - 1)

    def _draw(self) -> str:
        width = self._width()
        shown = [line[:width] for line in self._lines]
        self._drawn = len(shown)
        return "\n".join(shown)

    def set(self, *lines: str, above: Iterable[str] = ()) -> None:
        """Show ``lines`` (empty ones are dropped) as the live status.

        ``above`` are finished lines, printed first; they stay in the scrollback.
        """
        finished = "".join(self.clean(line) + "\n" for line in above)
        new = [self.clean(line) for line in lines if self.clean(line)]
        if self.live:
            if new != self._lines or finished:
                erase = self._erase()
                self._lines = new
                self._write(erase + finished + self._draw())
            return
        self._write(finished)
        self._lines = new
        if new == self._printed or not new:
            return
        if new[:1] != self._printed[:1] or self.clock() - self._printed_at >= self.min_interval:
            old = self._printed
            fresh = [line for i, line in enumerate(new) if i >= len(old) or old[i] != line]
            self._printed, self._printed_at = new, self.clock()
            self._write("".join(line + "\n" for line in fresh))

    def print(self, line: str) -> None:
        """Print a finished ``line`` above the live status; it stays in the scrollback."""
        self.set(*self._lines, above=[line])

    def clear(self) -> None:
        """Remove the live status (at a terminal) and forget it."""
        if self.live:
            self._write(self._erase())
        self._lines, self._drawn, self._printed = [], 0, []
        self._printed_at = float("-inf")

    def _write(self, text: str) -> None:
        if text:
            self.stream.write(text)
            self.stream.flush()
