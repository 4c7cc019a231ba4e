"""Progress of an evaluation or a collection, shaped for where it goes: a live tqdm bar on a
terminal; otherwise (a log file, a pipe, CI) one plain line every ``every_s`` seconds and a last one
at the end — a bar redrawn with carriage returns would write hundreds of frames into a file.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

from tqdm import tqdm

EVERY_S = 10.0  # seconds between plain progress lines


class Progress:
    """Episodes done and how many of them counted (``counted``: successes, kept episodes, …) so far,
    to ``stream`` (stderr by default)."""

    def __init__(self, total: int, desc: str, stream: TextIO | None = None, every_s: float = EVERY_S,
                 counted: str = "successes"):
        self.total, self.desc, self.every_s, self.counted = total, desc, every_s, counted
        self.stream = stream or sys.stderr
        self.done = self.successes = 0
        self.start = self.last = time.monotonic()
        isatty = getattr(self.stream, "isatty", None)
        self.bar = tqdm(total=total, desc=desc, unit="ep", file=self.stream) if isatty and isatty() else None

    def update(self, counts: bool) -> None:
        """One more episode done; ``counts``: it is one of the counted (a success, a kept episode)."""
        self.done += 1
        self.successes += bool(counts)
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix({self.counted: f"{self.successes}/{self.done}"})
            return
        now = time.monotonic()
        if now - self.last >= self.every_s or self.done == self.total:
            self.last = now
            print(self.line(now), file=self.stream, flush=True)

    def line(self, now: float) -> str:
        """``eval lorel (…): 40/77 episodes, 12 successes, 3.1 ep/s, 13 s elapsed, ~12 s left``."""
        elapsed = now - self.start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        left = ""
        if rate > 0 and self.done < self.total:
            left = f", ~{(self.total - self.done) / rate:.0f} s left"
        return (f"{self.desc}: {self.done}/{self.total} episodes, {self.successes} {self.counted}, "
                f"{rate:.1f} ep/s, {elapsed:.0f} s elapsed{left}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
