"""A progress bar on stderr: done / total, outcomes, rate and ETA.

On a terminal the bar redraws in place (at most 10 times a second); otherwise (a log
file, CI) one line is printed every ``log_every`` seconds and at the end.
"""

from __future__ import annotations

import sys
import time

__all__ = ["Progress", "format_duration"]


def format_duration(seconds: float) -> str:
    """``"1h02m"``, ``"3m05s"``, ``"42s"``; ``"?"`` when unknown."""
    if seconds != seconds or seconds == float("inf"):
        return "?"
    s = int(round(seconds))
    if s >= 3600:
        return f"{s // 3600}h{(s % 3600) // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


class Progress:
    """``total`` scenarios, ``start`` of them already done; ``counts`` (outcome -> n) is
    read at every redraw, so the caller updates it."""

    def __init__(self, total: int, start: int, counts: dict, *, enabled: bool = True, stream=None,
                 width: int = 28, log_every: float = 10.0):
        self.total, self.start, self.done = total, start, start
        self.counts = counts
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.width = width
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.log_every = log_every
        self.t0 = time.perf_counter()
        self._last = 0.0
        self._printed = -1     # `done` at the last printed line
        self._closed = False
        self._draw(force=True)

    def update(self, n: int) -> None:
        self.done += n
        self._draw()

    def line(self) -> str:
        elapsed = time.perf_counter() - self.t0
        ran = self.done - self.start
        rate = ran / elapsed if elapsed > 0 and ran else float("nan")
        eta = (self.total - self.done) / rate if ran else float("nan")
        frac = self.done / self.total if self.total else 1.0
        filled = int(round(frac * self.width))
        bar = "#" * filled + "." * (self.width - filled)
        failed = self.counts.get("diverged", 0) + self.counts.get("error", 0)
        rate_s = f"{rate:.2f}/s" if rate == rate else "-/s"
        return (f"[{bar}] {self.done}/{self.total} done, {failed} failed "
                f"(diverged {self.counts.get('diverged', 0)}, error {self.counts.get('error', 0)}), "
                f"{rate_s}, ETA {format_duration(eta) if self.done < self.total else '0s'}")

    def _draw(self, force: bool = False) -> None:
        if not self.enabled or self._closed:
            return
        now = time.perf_counter()
        finished = self.done >= self.total
        if self.tty:
            if force or finished or now - self._last >= 0.1:
                self.stream.write("\r" + self.line() + "\x1b[K")
                self.stream.flush()
                self._last = now
        elif force or finished or now - self._last >= self.log_every:
            self.stream.write(self.line() + "\n")
            self.stream.flush()
            self._last, self._printed = now, self.done

    def close(self) -> None:
        if self.enabled and not self._closed:
            if self.tty:
                self.stream.write("\r" + self.line() + "\x1b[K\n")
            elif self.done != self._printed:
                self.stream.write(self.line() + "\n")
            self.stream.flush()
        self._closed = True
