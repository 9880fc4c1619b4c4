"""Progress of long steps, readable on a terminal and in a log.

On a terminal the line is redrawn in place (``\\r``); when the output is a file, a
pipe or a batch system's log, it is written as plain lines, at most one every
``interval_s`` seconds plus the first and the last, so that logs stay readable
instead of filling with carriage returns.

    from gaitsam.progress import Progress

    with Progress("pairs", total=len(pairs)) as progress:
        for pair in pairs:
            run(pair)
            progress.advance(detail=pair.key)

prints, in a log::

    pairs: 1/10 (10 %), 12 s, about 1 min 48 s left: s1/batch
    ...
    pairs: 10/10 (100 %), 2 min 01 s: done

Estimators and other stages that know how far they are call :meth:`Progress.set`
(``progress.set(iteration, detail=f"error {e:.3g}")``); a step with no known total
(``total=None``) reports its count and elapsed time only.  :func:`stage` times one
stage of a pipeline with a start and a done line.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable, Iterator
from typing import TextIO

DEFAULT_INTERVAL_S = 2.0
"""At most one plain line per this many seconds (the first and the last are always written)."""
HEARTBEAT_S = 30.0
"""In a log, a line that only says time has passed is written at most this often (:meth:`Progress.refresh`)."""
TERMINAL_INTERVAL_S = 0.2


def format_duration(seconds: float) -> str:
    """``"8 s"``, ``"2 min 05 s"``, ``"1 h 03 min"``."""
    seconds = max(0.0, float(seconds))
    if seconds < 60:
        return f"{seconds:.0f} s" if seconds >= 10 else f"{seconds:.1f} s"
    minutes, secs = divmod(round(seconds), 60)
    if minutes < 60:
        return f"{minutes} min {secs:02d} s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes:02d} min"


def is_terminal(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class Progress:
    """Progress of one step: count, share, elapsed time and time left.

    Parameters
    ----------
    label : str
        What is counted (``"pairs"``, ``"cam0.mp4 frames"``, ``"LM iterations"``).
    total : int, optional
        How many there are; None when unknown.
    stream : text stream, optional
        Default ``sys.stdout``.
    interval_s : float, optional
        Minimum time between two lines; default 2 s for plain lines, 0.2 s on a terminal.
    terminal : bool, optional
        Force the terminal (``True``) or plain-line (``False``) form; default: whether
        ``stream`` is a terminal.
    clock : callable
        Seconds (``time.perf_counter``); tests pass a fake clock.
    enabled : bool
        False writes nothing, so that library code can always count and let its caller
        decide (``Progress("LM iterations", enabled=verbose)``).

    Attributes
    ----------
    done : int
        Items counted so far.
    lines : int
        Plain lines written (not counting terminal redraws).
    """

    def __init__(
        self,
        label: str,
        total: int | None = None,
        *,
        stream: TextIO | None = None,
        interval_s: float | None = None,
        terminal: bool | None = None,
        clock: Callable[[], float] = time.perf_counter,
        enabled: bool = True,
    ) -> None:
        self.enabled = enabled
        self.label = label
        self.total = None if total is None else max(0, int(total))
        self.stream = stream if stream is not None else sys.stdout
        self.terminal = is_terminal(self.stream) if terminal is None else terminal
        self.interval_s = (
            (TERMINAL_INTERVAL_S if self.terminal else DEFAULT_INTERVAL_S) if interval_s is None else interval_s
        )
        self.clock = clock
        self.start = clock()
        self.done = 0
        self.lines = 0
        self.detail = ""
        self._last_write: float | None = None
        self._written: tuple[int, str] | None = None
        self._width = 0
        self._closed = False

    # ------------------------------------------------------------------ counting
    def advance(self, n: int = 1, *, detail: str | None = None) -> None:
        """Count ``n`` more items done."""
        self.set(self.done + n, detail=detail)

    def set(self, done: int, *, detail: str | None = None) -> None:
        """Set the count (an iteration number, a frame index)."""
        self.done = int(done)
        if detail is not None:
            self.detail = detail
        finished = self.total is not None and self.done >= self.total
        self._write(force=finished or self._last_write is None)

    def refresh(self) -> None:
        """Show that time passes while one long item runs: redrawn on a terminal, a plain
        line at most every :data:`HEARTBEAT_S` when nothing else changed (and as soon as the
        interval allows when the detail changed)."""
        if not self.terminal and self._written == (self.done, self.detail):
            if self._last_write is not None and self.clock() - self._last_write < HEARTBEAT_S:
                return
        self._write(force=False)

    def close(self, detail: str = "done") -> None:
        """Write the final line (always, in both forms)."""
        if self._closed:
            return
        self._closed = True
        self.detail = detail
        self._write(force=True, final=True)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close("done" if exc_type is None else f"stopped ({exc_type.__name__})")

    # ------------------------------------------------------------------ text
    @property
    def elapsed_s(self) -> float:
        return self.clock() - self.start

    @property
    def remaining_s(self) -> float | None:
        """Time left at the mean pace so far; None before the first item or without a total."""
        if self.total is None or self.done <= 0:
            return None
        return self.elapsed_s / self.done * max(self.total - self.done, 0)

    def text(self, *, final: bool = False) -> str:
        """The current line, without line ending."""
        if self.total is not None:
            share = 100.0 * self.done / self.total if self.total else 100.0
            parts = [f"{self.label}: {self.done}/{self.total} ({share:.0f} %)", format_duration(self.elapsed_s)]
            left = self.remaining_s
            if not final and left is not None and self.done < self.total:
                parts[-1] += f", about {format_duration(left)} left"
        else:
            parts = [f"{self.label}: {self.done}", format_duration(self.elapsed_s)]
        line = ", ".join(parts)
        return f"{line}: {self.detail}" if self.detail else line

    def _write(self, *, force: bool, final: bool = False) -> None:
        if not self.enabled:
            return
        now = self.clock()
        if not force and self._last_write is not None and now - self._last_write < self.interval_s:
            return
        self._last_write = now
        self._written = (self.done, self.detail)
        line = self.text(final=final)
        if self.terminal:
            pad = " " * max(0, self._width - len(line))
            self._width = len(line)
            self.stream.write("\r" + line + pad + ("\n" if final else ""))
        else:
            self.stream.write(line + "\n")
            self.lines += 1
        self.stream.flush()

    def write(self, message: str) -> None:
        """A message line that does not disturb the progress line (on a terminal it is
        printed above the redrawn line)."""
        if not self.enabled:
            return
        if self.terminal and self._width:
            self.stream.write("\r" + " " * self._width + "\r")
            self._width = 0
        self.stream.write(message + "\n")
        self.stream.flush()
        if self.terminal and self._last_write is not None and not self._closed:
            self._last_write = None
            self._write(force=True)


class TrialProgress(Progress):
    """Seconds of a trial processed so far, from the times of its measurements.

    For estimators that go through a session's measurement stream: :meth:`at` with
    each measurement's time.  :meth:`of_session` spans the session's IMU and marker
    streams (duck-typed: ``imu`` of streams with ``t``, ``markers`` with ``t``).
    """

    def __init__(self, label: str, t0: float, t1: float, **kwargs) -> None:
        super().__init__(label, total=max(0, int(t1 - t0 + 0.999)), **kwargs)
        self.t0 = float(t0)

    @classmethod
    def of_session(cls, label: str, session, stream: TextIO | None) -> TrialProgress:
        """Over ``session``'s measurements, written to ``stream`` (None: silent)."""
        times = [s.t for s in session.imu.values() if len(s.t)]
        if len(session.markers):
            times.append(session.markers.t)
        t0 = min((float(t[0]) for t in times), default=0.0)
        t1 = max((float(t[-1]) for t in times), default=0.0)
        return cls(label, t0, t1, stream=stream, enabled=stream is not None)

    def at(self, t: float) -> None:
        """The measurement at time ``t`` (s) was processed."""
        seconds = min(int(t - self.t0), self.total or 0)
        if self.enabled and seconds > self.done:
            self.set(seconds)


def iterate(items, label: str, total: int | None = None, **kwargs) -> Iterator:
    """Yield ``items`` while counting them with a :class:`Progress`."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)
    with Progress(label, total, **kwargs) as progress:
        for item in items:
            yield item
            progress.advance()


@contextlib.contextmanager
def stage(name: str, *, stream: TextIO | None = None, clock: Callable[[], float] = time.perf_counter) -> Iterator[None]:
    """Time one stage of a pipeline: ``name ...`` when it starts, ``name: done in 3.2 s`` at the end."""
    out = stream if stream is not None else sys.stdout
    out.write(f"{name} ...\n")
    out.flush()
    start = clock()
    try:
        yield
    except BaseException as e:
        out.write(f"{name}: stopped after {format_duration(clock() - start)} ({type(e).__name__})\n")
        out.flush()
        raise
    out.write(f"{name}: done in {format_duration(clock() - start)}\n")
    out.flush()
