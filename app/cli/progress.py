"""Progress of the command line's long work on stderr, with rate and time left (tqdm).

On a terminal, tqdm's bar redraws in place. Off a terminal (a log, a pipe, CI) a redrawn
line is noise, so the same tqdm line is printed whole at most every
:data:`LINE_EVERY_S` seconds, plus the first and the last (at ``total``, or at
:meth:`Progress.close` for work that stops early). Quiet prints nothing.
"""

from __future__ import annotations

import sys
import time
from typing import TYPE_CHECKING, Any, TextIO

if TYPE_CHECKING:
    from app.runs.cluster import Runner

__all__ = ["LINE_EVERY_S", "Progress", "run_progress"]

LINE_EVERY_S = 2.0
_clock = time.perf_counter


class Progress:
    """``update(done, note)`` reports ``done`` of ``total`` ``unit``; ``close()`` ends the bar
    (also done by the update that reaches ``total``)."""

    def __init__(
        self, label: str, total: int, quiet: bool, stream: TextIO | None = None, unit: str = "it"
    ) -> None:
        self.label, self.total, self.quiet, self.unit = label, max(total, 1), quiet, f" {unit}"
        self.stream = stream or sys.stderr
        self._tty = not quiet and self.stream.isatty()
        self._bar: Any = None
        if self._tty:
            from tqdm import tqdm  # here: a quiet command never imports it

            self._bar = tqdm(total=self.total, desc=label, unit=self.unit, file=self.stream, dynamic_ncols=True)
        self._start = _clock()
        self._last: float | None = None  # when the latest line was printed (off a terminal)
        self._unprinted: tuple[int, str, float] | None = None

    def update(self, done: int, note: str = "") -> None:
        if self.quiet:
            return
        done = min(done, self.total)
        if self._tty:
            if self._bar is None:  # closed
                return
            self._bar.set_postfix_str(note, refresh=False)
            self._bar.update(done - self._bar.n)
            if done >= self.total:
                self.close()
            return
        now = _clock()
        self._unprinted = (done, note, now)
        if done >= self.total or self._last is None or now - self._last >= LINE_EVERY_S:
            self._print()

    def close(self) -> None:
        """End the bar: on a terminal on its own line, elsewhere with the latest state if it
        was not printed yet. Closing twice does nothing."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self._unprinted is not None:
            self._print()

    def _print(self) -> None:
        assert self._unprinted is not None
        done, note, now = self._unprinted
        self._unprinted, self._last = None, now
        from tqdm import tqdm

        line = tqdm.format_meter(
            done, self.total, now - self._start, prefix=self.label, unit=self.unit, postfix=note or None, ascii=True
        )
        self.stream.write(line + "\n")
        self.stream.flush()


def run_progress(label: str, total: int, quiet: bool, runner: Runner, unit: str = "trajectories") -> Progress:
    """The progress of a run, after saying where it runs when that is not here."""
    from app.runs.cluster import InProcess

    if not quiet and not isinstance(runner, InProcess):
        print(f"{label}: on {runner.where}", file=sys.stderr)
    return Progress(label, total, quiet, unit=unit)
