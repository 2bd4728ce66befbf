"""The FMUs a robot's loop needs: found in the build cache, or built (possibly in the background).

:func:`fmus_for` returns the paths of the plant (PCC or sections model),
regulator, IMU and camera FMUs of a robot; :func:`_fmus_in_background` starts
that in a forked process so that the IK and the loop can compile meanwhile.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from softpcc.errors import SoftPCCError
from softpcc.model import dynamics as dyn_mod
from softpcc.model.robot import Robot
from softpcc.paths import REPO_ROOT


def fmu_dir() -> Path:
    """Where built FMUs land: ``$SOFTPCC_FMU_DIR`` or ``<repo>/fmus``."""
    import os

    env = os.environ.get("SOFTPCC_FMU_DIR")
    return Path(env) if env else REPO_ROOT / "fmus"


def fmus_for(robot: Robot, out_dir: Path | None = None, fmi_version: int = 2,
             plant_model: str = "pcc", sections: int | None = None) -> dict:
    """Build (or find in the build cache) the four FMUs a robot's loop needs.

    ``plant_model = "sections"`` builds the plant from
    :func:`softpcc.model.sections.sections_plant_model` with ``sections``
    sections per segment (same inputs and outputs as the PCC plant).

    Within a process the answer is remembered while the files exist (building
    the plant's symbolic model and hashing it for the cache costs more than a
    short run).

    Returns
    -------
    dict
        Paths of ``"plant"``, ``"regulator"``, ``"imu"``, ``"camera"``.
    """
    out = Path(out_dir) if out_dir else fmu_dir()
    key = (plant_model, int(sections) if plant_model == "sections" else None)
    paths = _fmus_for(robot, str(out), fmi_version, key)
    if not all(p.exists() for p in paths.values()):
        _fmus_for.cache_clear()
        paths = _fmus_for(robot, str(out), fmi_version, key)
    return dict(paths)


def _plant_model(robot: Robot, plant: tuple):
    """The symbolic plant model of ``plant = (model, sections)``."""
    if plant[0] == "pcc":
        return dyn_mod.plant_model(robot)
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
    """
    import multiprocessing as mp

    out = str(fmu_dir())
    key = (robot, out, fmi_version, plant_model, sections)
    known = _KNOWN_FMUS.get(key)
    if known and all(Path(p).exists() for p in known.values()):
        return lambda: dict(known)
    import threading

    # forking a process with other threads running (a Dask client, a test
    # runner's helpers) could copy a held lock into the child: direct way then
    if (mp.current_process().daemon or threading.active_count() > 1
            or "fork" not in mp.get_all_start_methods()):
        return lambda: fmus_for(robot, fmi_version=fmi_version, plant_model=plant_model,
                                sections=sections)
    from concurrent.futures import ProcessPoolExecutor

    pool = ProcessPoolExecutor(1, mp_context=mp.get_context("fork"))
    fut = pool.submit(fmus_for, robot, None, fmi_version, plant_model, sections)

    def wait() -> dict:
        try:
            paths = fut.result()
        finally:
            pool.shutdown()
        _KNOWN_FMUS[key] = dict(paths)
        return paths

    return wait


_KNOWN_FMUS: dict = {}
"""FMU paths this process found or built: (robot, dir, fmi version, plant model, sections) -> paths."""
