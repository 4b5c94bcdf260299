"""Progress of long loops: a tqdm bar on a terminal, a few plain lines in a log file.

A bar redraws itself with carriage returns, which a terminal overwrites and a file keeps:
``train.py ... > log 2>&1`` would hold megabytes of them. :func:`progress` shows a bar only when stderr is a
terminal; otherwise it writes plain lines, at most one every ``interval`` seconds and one per further 10 % of
``total`` (so at most about ten per loop of known length), and a last line with the count and the time::

    for utt in progress(corpus, desc="evaluate", unit="utt", enabled=show):
        ...
    bar = progress(total=len(jobs), desc="render", unit="clip")   # or update it by hand
    bar.update(); bar.set_postfix(loss="0.12"); bar.close()

The plain lines go to ``log`` (default: stderr), e.g. ``evaluate: 60/150 utt (40 %), 12 s``, and
``evaluate: 150/150 utt (100 %) in 31 s`` at the end.
"""

from __future__ import annotations

import sys
import time
from typing import Callable, Iterable, Optional

__all__ = ["Progress", "progress", "is_terminal"]


def is_terminal(stream=None) -> bool:
    """Whether ``stream`` (default: the current ``sys.stderr``) is a terminal."""
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):  # no isatty, or a closed stream
        return False


def _stderr_line(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _seconds(s: float) -> str:
    return f"{s:.1f} s" if s < 10 else f"{s:.0f} s" if s < 600 else f"{s / 60:.0f} min"


class Progress:
    """What :func:`progress` returns: iterate over it (when made with an iterable), or call :meth:`update`;
    :meth:`set_postfix` adds ``key=value`` to the bar or the lines; :meth:`close` ends it (iterating to the end,
    leaving a ``with`` block or breaking out of the loop close it too)."""

    def __init__(self, iterable=None, desc: str = "", total: Optional[int] = None, unit: str = "it",
                 enabled: bool = True, log: Optional[Callable[[str], None]] = None, interval: float = 30.0,
                 leave: bool = True, stream=None, clock: Callable[[], float] = time.monotonic):
        if total is None and iterable is not None:
            try:
                total = len(iterable)
            except TypeError:
                total = None
        self.iterable, self.desc, self.total, self.unit = iterable, desc, total, unit
        self.enabled, self.interval, self.leave = enabled, float(interval), leave
        self.log = log or _stderr_line
        self.clock = clock
        self.n = 0
        self.postfix = ""
        self.closed = False
        self.bar = None
        if enabled and is_terminal(stream):
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc or None, unit=unit, leave=leave, dynamic_ncols=True,
                            file=sys.stderr if stream is None else stream)
        self.start = self.last_time = clock()
        self.last_n = 0
        self.lines = 0  # plain lines written so far

    @property
    def plain(self) -> bool:
        """Whether it writes plain lines (enabled, and not on a terminal)."""
        return self.enabled and self.bar is None

    def __iter__(self):
        if self.iterable is None:
            raise TypeError("progress(): nothing to iterate over (made without an iterable; call update())")
        try:
            for x in self.iterable:
                yield x
                self.update()
        finally:
            self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def _line(self, final: bool = False) -> str:
        head = f"{self.desc}: " if self.desc else ""
        count = f"{self.n}/{self.total} {self.unit}" if self.total else f"{self.n} {self.unit}"
        pct = f" ({100.0 * self.n / self.total:.0f} %)" if self.total else ""
        elapsed = _seconds(self.clock() - self.start)
        tail = f" in {elapsed}" if final else f", {elapsed}"
        return head + count + pct + tail + (f", {self.postfix}" if self.postfix else "")

    def update(self, n: int = 1) -> None:
        """``n`` more steps done."""
        self.n += n
        if self.bar is not None:
            self.bar.update(n)
        elif self.plain and not self.closed:
            now = self.clock()
            step_done = not self.total or (self.n - self.last_n) * 10 >= self.total
            if now - self.last_time >= self.interval and step_done and (not self.total or self.n < self.total):
                self.log(self._line())
                self.lines += 1
                self.last_time, self.last_n = now, self.n

    def set_postfix(self, **values) -> None:
        """``key=value`` pairs shown after the count (tqdm's ``set_postfix``)."""
        self.postfix = ", ".join(f"{k}={v}" for k, v in values.items())
        if self.bar is not None:
            self.bar.set_postfix(values, refresh=False)

    def close(self) -> None:
        """End the bar, or write the last line (always with ``leave``; without it only when periodic lines were
        written, like a bar that vanishes when done)."""
        if self.closed:
            return
        self.closed = True
        if self.bar is not None:
            self.bar.close()
        elif self.plain and (self.leave or self.lines):
            self.log(self._line(final=True))


def progress(iterable: Optional[Iterable] = None, desc: str = "", total: Optional[int] = None, unit: str = "it",
             enabled: bool = True, log: Optional[Callable[[str], None]] = None, interval: float = 30.0,
             leave: bool = True, stream=None) -> Progress:
    """Progress of a loop (module docstring): a tqdm bar when ``stream`` (default: stderr) is a terminal, plain
    lines to ``log`` (default: stderr) at most every ``interval`` seconds and every further 10 % otherwise, a
    last line at the end (without ``leave``, only after periodic lines); nothing when not ``enabled``.

    ``iterable``: what to loop over (``total`` defaults to its ``len``); without it, call ``update()``."""
    return Progress(iterable, desc=desc, total=total, unit=unit, enabled=enabled, log=log, interval=interval,
                    leave=leave, stream=stream)
