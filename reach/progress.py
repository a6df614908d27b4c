"""When a progress display writes, and how its line is put on the stream; shared by `star train`,
`star sweep` and `verify batch` (reach imports nothing from them, so the one copy lives here).

On a terminal a display is a live line rewritten with "\\r" at most once a second; anywhere else
(a file, a pipe, a CI log) it is a plain line every `every_s` seconds, each ending in "\\n", so
a log stays a few readable lines rather than one line of carriage returns."""
from __future__ import annotations

import math
import sys
import time

__all__ = ["Pacer", "eta_text"]


class Pacer:
    """Says when a display is due (`due`) and writes its line (`write_line`, `end_line`): on a
    terminal at most once a second, elsewhere every `every_s` seconds. `stream` (default:
    sys.stderr, looked up at each use so that a redirection made after construction is followed),
    `clock` and `terminal` (a TTY or not, whatever the stream says) are there for tests."""

    def __init__(self, every_s: float = 10.0, stream=None, clock=time.perf_counter, terminal: bool | None = None):
        self.every_s, self._stream, self.clock, self.terminal = every_s, stream, clock, terminal
        self.t_last = None
        self.live = False  # whether the last line written is a "\r" line left open

    @property
    def stream(self):
        return self._stream if self._stream is not None else sys.stderr

    def tty(self) -> bool:
        """Whether the display is a live one: `terminal` if given, else whether `stream` is a TTY."""
        if self.terminal is not None:
            return self.terminal
        isatty = getattr(self.stream, "isatty", None)
        return bool(isatty and isatty())

    def restart(self, now: float | None = None) -> None:
        """Start the interval now (`now`: the caller's reading of `clock`, if it took one)."""
        self.t_last = self.clock() if now is None else now

    def due(self, force: bool = False, now: float | None = None) -> bool:
        """True (and the interval restarts) if a display should be written now. The first call
        only starts the interval (unless `restart` did), unless forced."""
        now = self.clock() if now is None else now
        if self.t_last is None:
            self.t_last = now
            if not force:
                return False
        if now - self.t_last < (1.0 if self.tty() else self.every_s) and not force:
            return False
        self.t_last = now
        return True

    def write_line(self, line: str) -> None:
        """The display's one line: rewritten in place on a terminal, a plain line elsewhere."""
        tty = self.tty()
        self.stream.write(f"\r{line}   " if tty else f"{line}\n")
        self.live = tty
        self.stream.flush()

    def end_line(self) -> None:
        """End a live line left open (plain lines already end in "\\n")."""
        if self.live:
            self.stream.write("\n")
            self.stream.flush()
        self.live = False


def eta_text(seconds: float) -> str:
    """H:MM:SS (days as 1d03:04:05), "?" when unknown."""
    if not math.isfinite(seconds):
        return "?"
    days, rest = divmod(int(seconds), 86_400)
    return (f"{days}d" if days else "") + time.strftime("%H:%M:%S", time.gmtime(rest))
