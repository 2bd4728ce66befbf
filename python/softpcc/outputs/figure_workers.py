"""Figure workers: processes forked when a run starts, matplotlib ready when its figures are due.

A closed-loop run's four figures cost about 0.35 s of CPU to import matplotlib and
0.1-0.25 s to draw each, more than the set-up, the IK and the loop of a short run
together.  :func:`start` forks one worker at the start of the run; it imports
matplotlib and renders a throw-away text (the font, the Agg renderer) on the second
core while this process sets up and runs the loop, then forks the other worker(s)
from itself, so that they inherit the import instead of repeating it.  When the run
is over, :meth:`FigureWorkers.submit` sends each worker its share of the figures
(picklable ``(function, args, kwargs)`` jobs, balanced by their estimated cost)
and :meth:`FigureWorkers.wait` collects the outcome.  This process never imports
matplotlib unless a worker fails: a figure whose worker raised or died is drawn
again here, where its error is raised.

Only where forking is safe: POSIX, and no other thread running (a thread holding
a lock at the fork would leave the lock held in the child for ever).
"""

from __future__ import annotations

import contextlib
import os
import pickle
import struct
import sys
import threading
from typing import Any, Sequence

__all__ = ["FigureWorkers", "start", "balance", "run_jobs"]

Job = tuple  # (function, args, kwargs): the function picklable by reference

_HEADER = struct.Struct("!Q")


def start(n: int = 2) -> "FigureWorkers | None":
    """Fork ``n`` figure workers (see the module docstring), or None where forking is unsafe.

    Parameters
    ----------
    n : int
        Number of workers (the machine's cores is the useful maximum).
    """
    if n < 1 or not hasattr(os, "fork") or threading.active_count() > 1:
        return None
    return FigureWorkers(n)


class FigureWorkers:
    """Worker processes that draw figures; use :func:`start` to get one.

    Parameters
    ----------
    n : int
        Number of workers.
    """

    def __init__(self, n: int):
        pipes = [(os.pipe(), os.pipe()) for _ in range(n)]  # (jobs r, w), (results r, w)
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # the first worker; never returns
            _worker_root([(j[0], r[1]) for j, r in pipes],
                         [fd for j, r in pipes for fd in (j[1], r[0])])
        self._pid, self._n = pid, n
        for j, r in pipes:
            os.close(j[0])
            os.close(r[1])
        self._jobs_fd = [j[1] for j, _ in pipes]
        self._results_fd = [r[0] for _, r in pipes]
        self._shares: list[list[Job]] = []
        self._senders: list[threading.Thread] = []

    @property
    def n(self) -> int:
        """Number of workers."""
        return self._n

    def submit(self, jobs: Sequence[Job], costs: Sequence[float] | None = None) -> None:
        """Send the jobs to the workers, each its share; returns at once.

        Parameters
        ----------
        jobs : sequence of (function, args, kwargs)
            Each writes its own file; return values are not collected.
        costs : sequence of float, optional
            Estimated cost of each job: the longest go first, each to the
            least loaded worker (default: all equal).
        """
        if self._shares:
            raise RuntimeError("FigureWorkers.submit: jobs were submitted already")
        self._shares = balance(list(jobs), costs, self.n)
        for fd, share in zip(self._jobs_fd, self._shares):
            payload = _message(share)
            # a pipe holds 64 KB: a worker still importing matplotlib would block
            # this process on a larger write, so a thread writes
            t = threading.Thread(target=_send_and_close, args=(fd, payload), daemon=True)
            t.start()
            self._senders.append(t)
        self._jobs_fd = []

    def wait(self) -> None:
        """Wait for the submitted jobs; redraw here what a worker could not draw.

        Raises
        ------
        Exception
            A job's own error, raised by running it again in this process.
        """
        redo: list[Job] = []
        for fd, share in zip(self._results_fd, self._shares):
            failed = _receive(fd)
            os.close(fd)
            # a worker that died (no answer) leaves its whole share to redo
            redo += share if failed is None else [share[i] for i in failed]
        self._results_fd = []
        for t in self._senders:
            t.join()
        self._reap()
        for fn, args, kwargs in redo:
            fn(*args, **kwargs)

    def close(self) -> None:
        """End the workers without jobs (a run that failed); a no-op after :meth:`wait`.

        A worker still importing matplotlib is terminated rather than waited for (it
        holds nothing but the import); one forked from it reads the end of its pipe
        and exits.
        """
        import signal

        if self._pid and not self._shares:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self._pid, signal.SIGTERM)
        for fd in self._jobs_fd + self._results_fd:
            os.close(fd)
        self._jobs_fd, self._results_fd = [], []
        self._reap()

    def _reap(self) -> None:
        if self._pid:
            os.waitpid(self._pid, 0)
            self._pid = 0


def balance(jobs: list, costs: Sequence[float] | None, n: int) -> list[list]:
    """Split ``jobs`` into ``n`` shares of about equal cost (longest first, to the least loaded)."""
    costs = [1.0] * len(jobs) if costs is None else list(costs)
    if len(costs) != len(jobs):
        raise ValueError(f"{len(costs)} costs for {len(jobs)} jobs")
    shares: list[list] = [[] for _ in range(n)]
    load = [0.0] * n
    for k in sorted(range(len(jobs)), key=lambda k: -costs[k]):
        w = load.index(min(load))
        shares[w].append(jobs[k])
        load[w] += costs[k]
    return shares


# ---------------------------------------------------------------------------
# the worker side
# ---------------------------------------------------------------------------
def _worker_root(own: list[tuple[int, int]], parents: list[int]) -> None:
    """The first worker: warm up, fork the others, serve its own share, exit."""
    code = 0
    try:
        for fd in parents:
            os.close(fd)
        _warm_up()
        kids = []
        for k in range(1, len(own)):
            pid = os.fork()
            if pid == 0:
                for i, (a, b) in enumerate(own):
                    if i != k:
                        os.close(a)
                        os.close(b)
                _serve(*own[k])
                os._exit(0)
            kids.append(pid)
            # closed here so that the parent sees the worker's end of file if it dies
            os.close(own[k][0])
            os.close(own[k][1])
        _serve(*own[0])
        for pid in kids:
            os.waitpid(pid, 0)
    except BaseException:  # noqa: BLE001 - the parent redraws what is missing
        code = 1
    finally:
        os._exit(code)  # no cleanup handlers of the parent's (atexit, buffered files)


def _warm_up() -> None:
    """Import what the figures use and render one text (font file, Agg) while nothing waits."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    import matplotlib.legend  # noqa: F401
    import matplotlib.patches  # noqa: F401

    fig = Figure(figsize=(1, 1), dpi=20, layout="constrained")
    fig.subplots().set_xlabel("x [mm]")
    FigureCanvasAgg(fig).draw()


def _serve(jobs_fd: int, results_fd: int) -> None:
    """Run the jobs read from ``jobs_fd``; write the indices of the failed ones."""
    jobs = _receive(jobs_fd)
    os.close(jobs_fd)
    if jobs is None:  # the parent closed without jobs
        return
    failed = []
    for i, (fn, args, kwargs) in enumerate(jobs):
        try:
            fn(*args, **kwargs)
        except Exception:  # noqa: BLE001 - redrawn by the parent, which raises it
            failed.append(i)
    _write_all(results_fd, _message(failed))
    os.close(results_fd)


def _send_and_close(fd: int, payload: bytes) -> None:
    try:
        _write_all(fd, payload)
    except OSError:  # the worker died: wait() finds no answer and redraws
        pass
    finally:
        os.close(fd)


def _message(obj: Any) -> bytes:
    """``obj`` pickled, after its length: a reader needs no end of file (another
    forked process may hold a copy of the pipe's writing end)."""
    body = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    return _HEADER.pack(len(body)) + body


def _receive(fd: int) -> Any:
    """The object of one :func:`_message` read from ``fd``, or None at an early end of file."""
    head = _read_exactly(fd, _HEADER.size)
    if head is None:
        return None
    body = _read_exactly(fd, _HEADER.unpack(head)[0])
    return None if body is None else pickle.loads(body)


def _read_exactly(fd: int, size: int) -> bytes | None:
    chunks, left = [], size
    while left:
        b = os.read(fd, min(left, 1 << 20))
        if not b:
            return None
        chunks.append(b)
        left -= len(b)
    return b"".join(chunks)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def run_jobs(jobs: Sequence[Job]) -> None:
    """Run the jobs in this process, one after the other (where no worker could start)."""
    for fn, args, kwargs in jobs:
        fn(*args, **kwargs)
