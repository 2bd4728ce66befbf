"""The FMUs a robot's loop needs: found in the build cache, or built (possibly in the background).

:func:`fmus_for` returns the paths of the plant (PCC or sections model),
regulator, IMU and camera FMUs of a robot; :func:`_fmus_in_background` starts
that in a forked process so that the IK and the loop can compile meanwhile.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from softpcc.errors import SoftPCCError
from softpcc.model import plant as plant_mod
from softpcc.model.robot import Robot
from softpcc.paths import REPO_ROOT


def fmu_dir() -> Path:
    """Where built FMUs land: ``$SOFTPCC_FMU_DIR`` or ``<repo>/fmus``.

    Raises
    ------
    SoftPCCError
        ``$SOFTPCC_FMU_DIR`` names a folder that cannot be made or written, in
        one line that says it is the FMU folder (a bare "No such file or
        directory" named no setting).
    """
    import os

    env = os.environ.get("SOFTPCC_FMU_DIR")
    if not env:
        return REPO_ROOT / "fmus"
    d = Path(env)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SoftPCCError(f"SOFTPCC_FMU_DIR={env}: cannot create the folder built FMUs go "
                           f"to: {e.strerror or e}") from None
    if not os.access(d, os.W_OK | os.X_OK):
        raise SoftPCCError(f"SOFTPCC_FMU_DIR={env}: the folder built FMUs go to is not writable")
    return d


def fmus_for(robot: Robot, out_dir: Path | None = None, fmi_version: int = 2,
             plant_model: str = "pcc", sections: int | None = None) -> dict:
    """Build (or find in the build cache) the four FMUs a robot's loop needs.

    ``plant_model = "sections"`` builds the plant from
    :func:`softpcc.model.sections.sections_plant_model` with ``sections``
    sections per segment (same inputs and outputs as the PCC plant).

    Within a process the answer is remembered while the files exist, and across
    processes while the files and everything they are built from are unchanged
    (:func:`lookup_key`): building the plant's symbolic model and hashing it for
    the build cache costs more CPU than a short run's loop.

    ``plant_model = "external"`` (``[plant] fmu``) builds only the components:
    the plant is the caller's FMU.

    Returns
    -------
    dict
        Paths of ``"plant"``, ``"regulator"``, ``"imu"``, ``"camera"``.
    """
    out = Path(out_dir) if out_dir else fmu_dir()
    key = _plant_key(plant_model, sections)
    lookup = lookup_key(robot, out, fmi_version, key)
    found = _looked_up(lookup)
    if found is not None:
        return found
    paths = _fmus_for(robot, str(out), fmi_version, key)
    if not all(p.exists() for p in paths.values()):
        _fmus_for.cache_clear()
        paths = _fmus_for(robot, str(out), fmi_version, key)
    _remember(lookup, paths)
    return dict(paths)


def _plant_key(plant_model: str, sections: int | None) -> tuple:
    return (plant_model, int(sections) if plant_model == "sections" else None)


def lookup_key(robot: Robot, out: Path, fmi_version: int, plant: tuple) -> str:
    """SHA-256 of what a robot's four FMUs are built from, without building them.

    A superset of the build cache's keys (``softpcc.fmi.build``): the robot's
    every parameter, the plant model, the FMI version, the folder, the source of
    this module and of all it imports (the symbolic models, the FMU builder), the
    whole C layer ``fmus/``, the compiler, CasADi and the generation date; any
    change to one of them misses, and the FMUs are found the long way.
    """
    import hashlib

    import casadi as ca

    from softpcc.fmi import build as fb
    from softpcc.native import compiler_id, source_fingerprint

    h = hashlib.sha256(repr((robot, str(Path(out).resolve()), fmi_version, plant,
                             fb.BUILDER_VERSION, fb.CFLAGS, fb.HOT_CFLAGS, fb.DEFAULT_PLATFORMS,
                             fb.generation_date(), ca.__version__, compiler_id("gcc"),
                             source_fingerprint(__name__))).encode())
    for d in (fb.fmu_sources_dir(), fb.fmu_models_dir()):
        for f in sorted(p for p in Path(d).rglob("*") if p.is_file()):
            h.update(f.relative_to(d).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def _lookup_file() -> Path:
    from softpcc.native import cache_path

    return cache_path("fmu_cache") / "lookup.json"


def _digest(path: Path) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _looked_up(lookup: str) -> dict | None:
    """The FMU paths remembered under ``lookup``, if each file is still the one remembered."""
    import json

    try:
        entry = json.loads(_lookup_file().read_text()).get(lookup)
        if entry and all(_digest(Path(p)) == d for p, d in entry.values()):
            return {role: Path(p) for role, (p, _) in entry.items()}
    except (OSError, ValueError, TypeError):
        pass
    return None


def _remember(lookup: str, paths: dict) -> None:
    """Add ``lookup -> paths`` (with each file's SHA-256) to the lookup file, atomically."""
    import json
    import os

    f = _lookup_file()
    try:
        known = json.loads(f.read_text()) if f.is_file() else {}
    except (OSError, ValueError):
        known = {}
    known[lookup] = {role: [str(p), _digest(p)] for role, p in paths.items()}
    try:
        f.parent.mkdir(parents=True, exist_ok=True)
        tmp = f.with_name(f".{f.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(known, indent=0))
        os.replace(tmp, f)
    except OSError:  # a read-only cache only costs the long way next time
        pass


def _plant_model(robot: Robot, plant: tuple):
    """The symbolic plant model of ``plant = (model, sections)``."""
    if plant[0] == "pcc":
        return plant_mod.plant_model(robot)
    if plant[0] == "sections":
        from softpcc.model.sections import sections_plant_model
        return sections_plant_model(robot, plant[1])
    raise SoftPCCError(f"plant model {plant[0]!r} unknown; allowed: pcc, sections")


@lru_cache(maxsize=64)
def _fmus_for(robot: Robot, out: str, fmi_version: int, plant: tuple = ("pcc", None)) -> dict:
    from softpcc.fmi.build import build_component_fmu, build_plant_fmu

    from concurrent.futures import ThreadPoolExecutor

    out = Path(out).resolve()
    N = robot.n_segments
    comps = {"regulator": 3 * N, "imu": 1, "camera": N}
    if plant[0] == "external":  # [plant] fmu: the caller has the plant, only the components
        return {k: build_component_fmu(k, n, out, fmi_version) for k, n in comps.items()}
    # the components (no CasADi, absolute paths) build in threads while this one
    # builds the plant's symbolic model; the plant's C generation changes the
    # working directory, so it starts only once they are done
    with ThreadPoolExecutor(len(comps)) as pool:
        futs = {k: pool.submit(build_component_fmu, k, n, out, fmi_version) for k, n in comps.items()}
        model = _plant_model(robot, plant)
        paths = {k: f.result() for k, f in futs.items()}
    return {"plant": build_plant_fmu(model, out, fmi_version), **paths}


def _fmus_in_background(robot: Robot, fmi_version: int, plant_model: str = "pcc",
                        sections: int | None = None):
    """Start finding or building the robot's FMUs; returns a call that waits for their paths.

    The build (symbolic model, C generation, gcc: tens of seconds for a new
    robot) runs in a forked process while this one solves the IK and
    compiles the loop; CasADi is not thread-safe, so a thread would not do.
    Paths already known to this process, or a process that may not fork
    (a daemon, e.g. a Dask worker, or one running other threads) take the
    direct way.

    The returned call has a ``cancel()``: a caller that stops before waiting
    (a refused reference, Ctrl-C) must call it, or the forked build is never
    told to end and the process's exit waits for it forever.
    """
    import multiprocessing as mp

    out = str(fmu_dir())
    key = (robot, out, fmi_version, plant_model, sections)
    known = _KNOWN_FMUS.get(key)
    if known and all(Path(p).exists() for p in known.values()):
        return _Ready(lambda: dict(known))
    # unchanged since an earlier process found them: a few milliseconds, no fork
    known = _looked_up(lookup_key(robot, Path(out), fmi_version, _plant_key(plant_model, sections)))
    if known is not None:
        return _Ready(lambda: dict(known))
    import threading

    # forking a process with other threads running (a Dask client, a test
    # runner's helpers) could copy a held lock into the child: direct way then
    if (mp.current_process().daemon or threading.active_count() > 1
            or "fork" not in mp.get_all_start_methods()):
        return _Ready(lambda: fmus_for(robot, fmi_version=fmi_version, plant_model=plant_model,
                                       sections=sections))
    return _Background(key, robot, fmi_version, plant_model, sections)


class _Ready:
    """A call that finds the FMUs in this process when called; nothing to cancel."""

    def __init__(self, find):
        self._find = find

    def __call__(self) -> dict:
        return self._find()

    def cancel(self) -> None:
        """Nothing was started."""


class _Background:
    """The FMUs found or built in one forked process: call to wait, ``cancel()`` to abandon.

    The executor's own exit handler, which would tell its worker to end, runs
    only at the interpreter's thread shutdown, and ``softpcc``'s command ends
    with :func:`os._exit` after the ``atexit`` handlers, where multiprocessing
    joins its children: an executor neither waited for nor shut down leaves
    that join waiting on a worker that waits for more work (and the figure
    workers forked earlier on their pipes, whose write end that worker holds).
    """

    def __init__(self, key, robot: Robot, fmi_version: int, plant_model: str, sections):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self._key = key
        self._pool = ProcessPoolExecutor(1, mp_context=mp.get_context("fork"),
                                         initializer=_end_on_sigterm)
        self._fut = self._pool.submit(fmus_for, robot, None, fmi_version, plant_model, sections)

    def __call__(self) -> dict:
        try:
            paths = self._fut.result()
        finally:
            self._pool.shutdown()
        _KNOWN_FMUS[self._key] = dict(paths)
        return paths

    def cancel(self) -> None:
        """End the build now (its temporary folders removed) and its worker; idempotent."""
        import os
        import signal

        if self._pool is None:
            return
        if not self._fut.done():
            for proc in list(getattr(self._pool, "_processes", {}).values()):
                try:
                    os.kill(proc.pid, signal.SIGTERM)
                except (OSError, AttributeError):
                    pass
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._pool = None


def _end_on_sigterm() -> None:
    """In the build's worker: SIGTERM unwinds the build (``finally`` and ``with`` blocks run)."""
    import signal
    import sys

    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))


_KNOWN_FMUS: dict = {}
"""FMU paths this process found or built: (robot, dir, fmi version, plant model, sections) -> paths."""
