"""`--memory-per-trial`: a trial whose process grows past its memory limit stops with
MemoryLimitExceeded (a failed row saying so) instead of taking the machine, or the sweep, down.

A watchdog thread samples the process's resident memory every `poll_s` and raises the exception
asynchronously in the trial's thread. It is raised between Python bytecodes: a single huge native
allocation is only caught after it returns, so keep the limit below what the machine can give.
Ray's own memory monitor (node memory above its threshold) is the backstop; the scheduler records
its kills the same way."""

from __future__ import annotations

import contextlib
import ctypes
import os
import threading
from collections.abc import Iterator

# A trial's process holds ~330 MB after its imports (torch, numpy, gymnasium, the simulators) and a Ray worker's
# ~70 MB more before any work; a --memory-per-trial below this fails every trial at its first sample.
MEMORY_FLOOR_MB = 512


class MemoryLimitExceeded(MemoryError):
    pass


def rss_mb() -> float:
    """This process's current resident memory in MB."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _raise_in(thread_id: int, exc: type[BaseException] | None) -> None:
    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread_id), ctypes.py_object(exc) if exc else None)


@contextlib.contextmanager
def memory_limit(limit_mb: float | None, poll_s: float = 0.1) -> Iterator[None]:
    """Run the block under a resident-memory limit (None: no limit)."""
    if not limit_mb:
        yield
        return
    target, done, seen = threading.get_ident(), threading.Event(), {}

    def watch():
        while not done.wait(poll_s):
            rss = rss_mb()
            if rss > limit_mb:
                seen["rss"] = rss
                _raise_in(target, MemoryLimitExceeded)
                return

    watcher = threading.Thread(target=watch, name="memory-limit", daemon=True)
    watcher.start()
    try:
        yield
    except MemoryLimitExceeded:
        raise MemoryLimitExceeded(f"the trial's process reached {seen.get('rss', 0):,.0f} MB resident, over its "
                                  f"--memory-per-trial limit of {limit_mb:,.0f} MB") from None
    finally:
        done.set()
        watcher.join()
        if "rss" in seen:
            _raise_in(target, None)  # an exception scheduled after the block ended is cancelled
