"""Ctrl-C that is never lost.

Python runs a signal's handler between two bytecodes of the main thread,
wherever it is.  When that is inside a weak reference's callback or a
``__del__`` (Dask's clean-up runs many), the :class:`KeyboardInterrupt` the
default handler raises is printed as "Exception ignored in ..." and dropped,
and the command goes on as if no one had asked it to stop.  The handler here
raises it too, and also records it: a long loop calls :func:`check` between
steps, and the command line asks :func:`interrupted` when its command
returns, so a swallowed Ctrl-C still ends the command with status 130.  The
"Exception ignored" report of that swallowed interrupt is dropped (the user
pressed Ctrl-C; the traceback of where it landed is not news); every other
unraisable exception is reported as before.
"""

from __future__ import annotations

import signal
import sys
import threading

__all__ = ["install", "check", "interrupted"]

_seen = threading.Event()


def _on_sigint(signum, frame):  # noqa: ARG001 - the signal module's signature
    _seen.set()
    raise KeyboardInterrupt


def _unraisable(report) -> None:
    if _seen.is_set() and issubclass(report.exc_type, KeyboardInterrupt):
        return
    _report_unraisable(report)


_report_unraisable = sys.unraisablehook


def install() -> None:
    """Take SIGINT in this process (main thread only; elsewhere nothing changes)."""
    global _report_unraisable
    _seen.clear()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _on_sigint)
        if sys.unraisablehook is not _unraisable:
            _report_unraisable = sys.unraisablehook
            sys.unraisablehook = _unraisable


def interrupted() -> bool:
    """Whether SIGINT arrived since :func:`install`, even if its exception was swallowed."""
    return _seen.is_set()


def check() -> None:
    """Raise :class:`KeyboardInterrupt` if SIGINT arrived (and was swallowed somewhere)."""
    if _seen.is_set():
        raise KeyboardInterrupt
