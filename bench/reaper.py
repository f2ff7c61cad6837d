"""A watchdog that ends the Ray processes of a sweep with the sweep, even when the sweep is killed.

A local Ray instance's processes (GCS server, raylet, workers) descend from the driver. When the driver
is killed (SIGKILL, a crash), a worker in the middle of a trial runs on until it next talks to its
raylet: measured here, the last process of a SIGKILLed toy sweep ended up to 61 s later. `start()` runs this
file as its own small process (its own session, so a terminal's Ctrl-C does not reach it; it imports
nothing of the harness). It remembers the driver's descendants, refreshed every 0.25 s; when its stdin
closes without the word "done" (the driver is gone), it sends them SIGTERM, then SIGKILL to any alive
2 s later. A process is signalled only while its start time is the one remembered, so a reused PID is
never hit. `Reaper.stand_down()` is the normal end, after `ray.shutdown`. Linux (/proc) only; elsewhere
`start` returns None.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

POLL_S = 0.25
GRACE_S = 2.0


def _stat(pid: int) -> tuple[int, int] | None:
    """(parent pid, start time in clock ticks) of a live (not zombie) process, or None."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()  # after "pid (comm) ": state, ppid, ..., starttime (22nd field)
    if fields[0] == "Z":
        return None
    return int(fields[1]), int(fields[19])


def descendants(*pids: int) -> dict[int, int]:
    """{pid: start time} of every live descendant of `pids` (one scan of /proc)."""
    parent_of: dict[int, tuple[int, int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (st := _stat(int(entry))) is not None:
            parent_of[int(entry)] = st
    children: dict[int, list[int]] = {}
    for child, (ppid, _) in parent_of.items():
        children.setdefault(ppid, []).append(child)
    out, todo = {}, list(pids)
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in out:
                out[child] = parent_of[child][1]
                todo.append(child)
    return out


def _alive(known: dict[int, int]) -> dict[int, int]:
    return {pid: start for pid, start in known.items() if (st := _stat(pid)) is not None and st[1] == start}


def reap(known: dict[int, int]) -> None:
    """SIGTERM every process of `known` still alive with its start time (and their descendants now), then
    SIGKILL those alive GRACE_S later."""
    known.update(descendants(*_alive(known)))
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in _alive(known):
            try:
                os.kill(pid, sig)
            except OSError:
                pass
        deadline = time.monotonic() + GRACE_S
        while _alive(known) and time.monotonic() < deadline:
            time.sleep(0.05)


def watch(parent: int) -> None:
    """The watchdog's loop; stdin is the pipe from `parent`."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # it outlives a signal sent to the driver's process group
    me, fd = os.getpid(), sys.stdin.fileno()
    known: dict[int, int] = {}
    while True:
        known.update({p: s for p, s in descendants(parent).items() if p != me})
        if select.select([fd], [], [], POLL_S)[0]:
            data = os.read(fd, 64)
            if b"done" in data:
                return
            if not data:  # the driver is gone without standing the watchdog down
                break
        elif _stat(parent) is None:
            break
    reap(_alive(known))


class Reaper:
    def __init__(self, proc: subprocess.Popen):
        self.proc = proc

    def stand_down(self) -> None:
        try:
            self.proc.stdin.write(b"done\n")
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def start(pid: int | None = None) -> Reaper | None:
    """A watchdog over the descendants of `pid` (default: this process); None where /proc is missing."""
    if not Path("/proc/self/stat").exists():
        return None
    proc = subprocess.Popen([sys.executable, "-I", __file__, str(pid or os.getpid())], stdin=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    return Reaper(proc)


if __name__ == "__main__":
    watch(int(sys.argv[1]))
