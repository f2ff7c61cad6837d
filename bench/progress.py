"""Progress lines for the work around trials (experts, demonstrations, pretraining): one line each
on stderr, which Ray forwards from its workers to the driver, so a sweep's first minutes are not
silent."""

from __future__ import annotations

import sys
import time


def note(message: str) -> None:
    print(f"bench: {message}", file=sys.stderr, flush=True)


class Ticker:
    """Throttled progress of `total` units of `what`: `tick(done, detail)` prints at most one line
    every `every_s` seconds, with the elapsed time and, from the rate
    so far, the time left if all `total` units run (an upper bound when the work may stop early)."""

    def __init__(self, what: str, total: int, unit: str, every_s: float = 15.0, upper_bound: bool = True):
        self.what, self.total, self.unit, self.every_s = what, total, unit, every_s
        self.left_word = "at most ~" if upper_bound else "~"
        self.t0 = self.last = time.perf_counter()

    def tick(self, done: int, detail: str = "") -> None:
        now = time.perf_counter()
        if now - self.last < self.every_s:
            return
        self.last = now
        elapsed = now - self.t0
        left = elapsed / max(done, 1) * (self.total - done)
        tail = f"; {detail}" if detail else ""
        note(f"{self.what}: {done:,}/{self.total:,} {self.unit}, {elapsed:.0f} s, "
             f"{self.left_word}{left:.0f} s left{tail}")
