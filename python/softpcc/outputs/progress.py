"""What a long step is doing, on stderr: one line per step, a bar where it has a length.

The library is silent by default; the ``softpcc`` command turns the messages
on (``--quiet`` keeps them off).  A step announces itself when it starts --
building an FMU, compiling a function, simulating, writing figures -- so a
user never waits on a silent terminal; a step that took longer than a second
also says how long when it ends.

>>> from softpcc.outputs import progress
>>> progress.enable(True)
>>> with progress.step("building plant FMU"):
...     pass

Also here: :func:`process_elapsed`, the wall time since the process started
(what ``summary.json``'s ``process_wall_time_s`` reports).
"""

from __future__ import annotations

import os
import sys
import time
from contextlib import contextmanager
from typing import Iterator

__all__ = ["enable", "enabled", "message", "step", "Bar", "process_elapsed"]

_ENABLED = False
_T_IMPORT = time.perf_counter()


def enable(on: bool = True) -> None:
    """Turn the messages on (the ``softpcc`` command) or off (the library's default)."""
    global _ENABLED
    _ENABLED = bool(on)


def enabled() -> bool:
    """Whether messages are printed."""
    return _ENABLED


def message(text: str) -> None:
    """One line ``softpcc: <text>`` on stderr (when enabled)."""
    if _ENABLED:
        sys.stderr.write(f"softpcc: {text}\n")
        sys.stderr.flush()


@contextmanager
def step(what: str, *, min_report_s: float = 1.0) -> Iterator[None]:
    """Announce ``what`` now; when it took longer than ``min_report_s``, say how long."""
    message(f"{what} ...")
    t0 = time.perf_counter()
    yield
    dt = time.perf_counter() - t0
    if dt >= min_report_s:
        message(f"{what}: done in {dt:.1f} s")


class Bar:
    """A progress bar over ``total`` units of work, redrawn in place on a terminal.

    Off a terminal (a log file, CI) it prints only its start and end lines,
    not a stream of carriage returns.

    Parameters
    ----------
    what : str
        What is being done, e.g. ``"simulating 10 s"``.
    total : int
        Units of work (e.g. communication steps).
    """

    def __init__(self, what: str, total: int):
        self.what, self.total, self.last = what, max(int(total), 1), -1
        self.tty = _ENABLED and sys.stderr.isatty()
        self.t0 = time.perf_counter()
        if _ENABLED and not self.tty:
            message(f"{what} ...")

    def __call__(self, k: int) -> None:
        """Work done so far: ``k`` of ``total``."""
        if not self.tty:
            return
        pct = min(100, (100 * k) // self.total)
        if pct != self.last:
            self.last = pct
            sys.stderr.write(f"\rsoftpcc: {self.what} [{'#' * (pct // 4):<25}] {pct:3d}%")
            sys.stderr.flush()

    def close(self) -> None:
        """End the bar (a newline on a terminal, the time taken when over a second)."""
        dt = time.perf_counter() - self.t0
        if self.tty:
            self(self.total)
            sys.stderr.write(f" {dt:.1f} s\n")
            sys.stderr.flush()
        elif dt >= 1.0:
            message(f"{self.what}: done in {dt:.1f} s")


def process_elapsed() -> float:
    """Wall time [s] since this process started.

    From the kernel's start time of the process (``/proc/self/stat``, Linux),
    so the interpreter's start-up and every import count; elsewhere, since
    this module was imported.
    """
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        start_ticks = int(fields[19])  # field 22 (starttime), after pid and comm
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return max(uptime - start_ticks / os.sysconf("SC_CLK_TCK"), 0.0)
    except (OSError, ValueError, IndexError):
        return time.perf_counter() - _T_IMPORT
