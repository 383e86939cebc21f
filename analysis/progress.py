"""A small progress bar on stderr for long experiments (silent for the first second)."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO

__all__ = ["ProgressBar"]


class ProgressBar:
    """Call with (done, total). Nothing is shown until ``delay_s`` has passed, so short work stays
    quiet; on a terminal the bar redraws in place at most ``rate_hz`` times a second, elsewhere
    (logs, pipes) it writes a line at every 10 % step. ``clock`` gives seconds (tests pass their
    own)."""

    def __init__(self, label: str, stream: TextIO | None = None, delay_s: float = 1.0,
                 rate_hz: float = 10.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.delay_s = delay_s
        self.interval = 1.0 / rate_hz
        self.clock = clock
        self.start = clock()
        self.last_draw = 0.0
        self.last_decile = -1
        self.shown = False
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def __call__(self, done: int, total: int) -> None:
        now = self.clock()
        elapsed = now - self.start
        if elapsed < self.delay_s and done < total:
            return
        if not self.shown and done >= total and elapsed < self.delay_s:
            return  # finished before it was worth showing
        frac = done / total if total else 1.0
        eta = elapsed / frac - elapsed if frac > 0 else float("nan")
        text = f"{self.label}: {done}/{total} runs {100 * frac:5.1f}%  {elapsed:6.1f} s"
        if done < total:
            text += f"  (about {eta:.0f} s left)"
        if self.tty:
            if now - self.last_draw < self.interval and done < total:
                return
            width = 24
            filled = int(round(width * frac))
            self.stream.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {text}")
            if done >= total:
                self.stream.write("\n")
        else:
            decile = int(10 * frac)
            if decile == self.last_decile and done < total:
                return
            self.last_decile = decile
            self.stream.write(text + "\n")
        self.stream.flush()
        self.last_draw = now
        self.shown = True
