"""Progress displays: what one run's progress is (`Status`) and the line `star train` writes
(`Progress`). When they write is `reach.progress.Pacer`'s, shared with `verify batch` and with
`star sweep`'s table (star/sweep.py): on a terminal a live display rewritten at most once a
second, anywhere else (a file, a pipe, a CI log) plain lines every `every_s` seconds, each
ending in "\\n"."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

from reach.progress import Pacer, eta_text

__all__ = ["Pacer", "Status", "Progress", "eta_text"]


@dataclass(frozen=True)
class Status:
    """One run's progress: env steps done of `total`, the rate since this process started
    counting (`rate`, steps/s), the last evaluation's success (NaN before the first) and the
    partition size."""
    step: int
    total: int
    rate: float
    success: float
    boxes: int

    @property
    def eta(self) -> float:
        return (self.total - self.step) / self.rate if self.rate > 0 else math.inf

    def line(self) -> str:
        succ = "-" if math.isnan(self.success) else f"{self.success:.2f}"
        return (f"{self.step:>9d}/{self.total} steps  {self.rate:6.0f} steps/s  ETA {eta_text(self.eta)}  "
                f"eval success {succ}  boxes {self.boxes}")


class Progress:
    """The progress line on stderr: steps, steps/s, ETA, the last evaluation success, boxes.

    On a terminal it is one live line, rewritten with "\\r" at most once a second. Anywhere else
    (a file, a pipe, a CI log) it is a plain line every `every_s` seconds (default 10), each
    ending in "\\n": a log of a 30,000-step demo is a few readable lines, not one line of
    carriage returns. With `sink`, each due `Status` is handed to `sink` (every `every_s`
    seconds, no stream) instead: how a sweep's run reports to the sweep's table."""

    def __init__(self, total: int, enabled: bool = True, every_s: float = 10.0, stream=None,
                 clock=time.perf_counter, sink=None):
        self.total, self.enabled, self.sink = total, enabled, sink
        self.pacer = Pacer(every_s, stream, clock, terminal=False if sink is not None else None)
        self.t0 = self.s0 = None

    @property
    def stream(self):
        return self.pacer.stream

    def tty(self) -> bool:
        return self.pacer.tty()

    def __call__(self, step: int, success: float, n_boxes: int, force: bool = False) -> None:
        now = self.pacer.clock()
        if self.s0 is None:  # the first call: rates and intervals count from here
            self.s0, self.t0 = step, now
        if not self.enabled or not self.pacer.due(force, now):
            return
        status = Status(step, self.total, (step - self.s0) / max(now - self.t0, 1e-9), success, n_boxes)
        if self.sink is not None:
            self.sink(status)
            return
        self.pacer.write_line(status.line())

    def close(self) -> None:
        """End the live line (terminal only: plain lines already end in "\\n")."""
        if self.enabled:
            self.pacer.end_line()
