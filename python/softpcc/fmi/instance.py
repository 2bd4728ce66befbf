"""FMU instances for the master algorithm: FMPy loads, raw calls step.

FMPy's object API converts arguments and checks statuses in Python on every
call, a few microseconds each; a 250 Hz loop over four FMUs makes tens of
such calls per step.  :class:`Instance` lets FMPy do everything once
(extract, read the modelDescription, load the library, instantiate,
initialise) and then calls the FMI C functions directly on preallocated
value-reference and value buffers.  Both FMI 2.0 and FMI 3.0 are handled, as
co-simulation or as model exchange (then the master owns the integrator:
:class:`MEStepper`).
"""

from __future__ import annotations

import atexit
import ctypes
import functools
import os
import shutil
from ctypes import CFUNCTYPE, POINTER, c_bool, c_double, c_int, c_size_t, c_uint, c_void_p
from pathlib import Path

import numpy as np

from softpcc.errors import SoftPCCError

_F2_SET = CFUNCTYPE(c_int, c_void_p, c_void_p, c_size_t, c_void_p)
_F2_STEP = CFUNCTYPE(c_int, c_void_p, c_double, c_double, c_int)
_F3_STEP = CFUNCTYPE(c_int, c_void_p, c_double, c_double, c_bool, c_void_p, c_void_p, c_void_p, c_void_p)


def _raw(dll, name, proto):
    addr = ctypes.cast(getattr(dll, name), c_void_p).value
    return proto(addr)


_UNPACKED: dict = {}
"""In-process cache: (path, mtime, size) -> (model description, extracted directory)."""


def _unpacked(path: Path):
    """Model description and extracted directory of an FMU (once per process and file version).

    Extracted once per file version on disk too (:func:`_unpacked_on_disk`): a new
    process finds the folder and the parsed description of an FMU it ran before.
    """
    st = path.stat()
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    if key not in _UNPACKED:
        try:
            hit = _unpacked_on_disk(path, key)
        except Exception as exc:  # fmpy raises many kinds
            raise SoftPCCError(f"{path}: not a readable FMU ({exc})") from None
        if not _UNPACKED:
            atexit.register(_cleanup)
        _UNPACKED[key] = hit
    return _UNPACKED[key][:2]


def _unpacked_on_disk(path: Path, key: tuple):
    """``(model description, folder, temporary?)``.

    Extracted once per file version into ``<unpacked>/<name>_<key>/`` (the build cache
    ``softpcc.native.cache_path("unpacked")``) with its parsed description: into a
    temporary folder renamed at once, so that processes racing for it find a whole
    one.  Beyond :data:`UNPACKED_KEEP` folders, those of FMU versions that are gone are
    removed (:func:`_evict_unpacked`).  When the cache cannot be written, a temporary
    folder removed at exit.
    """
    import hashlib
    import json
    import pickle
    import tempfile

    from fmpy import extract, read_model_description

    from softpcc import native

    digest = hashlib.sha256(repr(key).encode()).hexdigest()[:20]
    try:
        root = native.cache_dir("unpacked")
    except OSError:
        return read_model_description(str(path), validate=False), extract(str(path)), True
    final = root / f"{path.stem}_{digest}"
    pick = final / "softpcc_model_description.pickle"
    if pick.is_file():
        try:
            return pickle.loads(pick.read_bytes()), str(final), False
        except Exception:  # unreadable: extract again below
            pass
    _evict_unpacked(root)
    md = read_model_description(str(path), validate=False)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=root))
    extract(str(path), unzipdir=str(tmp))
    (tmp / "softpcc_source.json").write_text(json.dumps(list(key[:3])))
    (tmp / pick.name).write_bytes(pickle.dumps(md))
    try:
        os.rename(tmp, final)
    except OSError:  # another process was first (or a stale, broken folder is there)
        shutil.rmtree(tmp, ignore_errors=True)
        if not pick.is_file():
            return md, extract(str(path)), True
    return md, str(final), False


UNPACKED_KEEP = 64
"""Extracted FMU folders kept on disk before unused ones are removed."""


def _evict_unpacked(root: Path) -> None:
    """Beyond :data:`UNPACKED_KEEP` folders, remove those whose FMU version is gone:
    the file deleted (a test's temporary FMU) or rebuilt since (another size or time)."""
    import json

    try:
        dirs = [d for d in root.iterdir() if d.is_dir() and not d.name.startswith(".")]
        if len(dirs) < UNPACKED_KEEP:
            return
        for d in dirs:
            try:
                src, mtime, size = json.loads((d / "softpcc_source.json").read_text())
                st = Path(src).stat()
                stale = (st.st_mtime_ns, st.st_size) != (mtime, size)
            except (OSError, ValueError):
                stale = True
            if stale:
                shutil.rmtree(d, ignore_errors=True)
    except OSError:  # another process cleaning at the same time
        pass


def _cleanup():
    for _, d, temporary in _UNPACKED.values():
        if temporary:
            shutil.rmtree(d, ignore_errors=True)


class Signals:
    """A group of FMU variables read or written together (preallocated buffers)."""

    def __init__(self, vrs, fmi_version: int, out: np.ndarray | None = None):
        n = len(vrs)
        self.n = n
        if out is None:
            self.values = np.zeros(max(n, 1))
        else:  # a caller's buffer (e.g. a slice of the master's per-step record)
            if out.dtype != np.float64 or out.shape != (n,) or not out.flags.c_contiguous:
                raise ValueError(f"Signals buffer must be a contiguous float64 array of {n}")
            self.values = out
        vr_type = c_uint
        self._vr = (vr_type * max(n, 1))(*vrs)
        self.vr_ptr = ctypes.addressof(self._vr)
        self.val_ptr = self.values.ctypes.data


class BoolSignals(Signals):
    """A group of Boolean variables read together: the FMU's own ``fmi2Boolean`` (int) or
    ``fmi3Boolean`` (bool) values in ``raw``, as 0.0 / 1.0 in ``values`` after each read."""

    def __init__(self, vrs, fmi_version: int, out: np.ndarray | None = None):
        super().__init__(vrs, fmi_version, out)
        self.raw = np.zeros(max(self.n, 1), np.int32 if fmi_version == 2 else np.uint8)
        self.raw_ptr = self.raw.ctypes.data


class Instance:
    """One FMU instance driven by the master.

    Parameters
    ----------
    path : Path
        The ``.fmu`` file.
    name : str
        Instance name (appears in the FMU's log messages).
    interface : {"cs", "me"}
        Co-simulation, or model exchange integrated by :class:`MEStepper`.
    parameters : dict, optional
        Start values to set before initialisation, by variable name.
    logger : callable, optional
        ``logger(message)`` for the FMU's log messages.
    """

    def __init__(self, path: Path, name: str, interface: str = "cs",
                 parameters: dict | None = None, start_time: float = 0.0, logger=None):
        self.path = Path(path)
        if not self.path.exists():
            raise SoftPCCError(f"{self.path}: FMU not found (build it with `softpcc build-fmus`)")
        md, self.unzipdir = _unpacked(self.path)
        self.md = md
        self.fmi_version = int(md.fmiVersion.split(".")[0])
        self.interface = interface
        kind = md.coSimulation if interface == "cs" else md.modelExchange
        if kind is None:
            raise SoftPCCError(f"{self.path}: FMU has no {'co-simulation' if interface == 'cs' else 'model-exchange'} interface")
        self.vars = {v.name: v for v in md.modelVariables}
        self._messages = []
        self._logger = logger  # replaced by reset()

        def log(*args):
            # fmi2: (env, instanceName, status, category, message); fmi3: (env, status, category, message)
            msg = args[-1]
            text = msg.decode(errors="replace") if isinstance(msg, bytes) else str(msg)
            self._messages.append(text)
            if self._logger:
                self._logger(f"{name}: {text}")

        args = dict(guid=md.guid, unzipDirectory=self.unzipdir,
                    modelIdentifier=kind.modelIdentifier, instanceName=name)
        if self.fmi_version == 2:
            from fmpy.fmi2 import FMU2Model, FMU2Slave
            cls = FMU2Slave if interface == "cs" else FMU2Model
        else:
            from fmpy.fmi3 import FMU3Model, FMU3Slave
            cls = FMU3Slave if interface == "cs" else FMU3Model
        self.fmu = cls(**args)
        # the FMU's messages are collected (and end up in error messages), not printed
        if self.fmi_version == 2:
            from fmpy import fmi2

            cb = fmi2.fmi2CallbackFunctions()
            cb.logger = fmi2.fmi2CallbackLoggerTYPE(log)
            cb.allocateMemory = fmi2.fmi2CallbackAllocateMemoryTYPE(fmi2.calloc)
            cb.freeMemory = fmi2.fmi2CallbackFreeMemoryTYPE(fmi2.free)
            self._callbacks = cb
            self.fmu.instantiate(loggingOn=False, callbacks=cb)
            set_name, get_name = "fmi2SetReal", "fmi2GetReal"
        else:
            self._log3 = log
            self.fmu.instantiate(loggingOn=False, logMessage=log)
            set_name, get_name = "fmi3SetFloat64", "fmi3GetFloat64"
        self.handle = self.fmu.component
        dll = self.fmu.dll
        if self.fmi_version == 2:
            self._set = _raw(dll, set_name, _F2_SET)
            self._get = _raw(dll, get_name, _F2_SET)
            self._step = _raw(dll, "fmi2DoStep", _F2_STEP) if interface == "cs" else None
        else:
            proto = CFUNCTYPE(c_int, c_void_p, c_void_p, c_size_t, c_void_p, c_size_t)
            self._set3 = _raw(dll, set_name, proto)
            self._get3 = _raw(dll, get_name, proto)
            self._step3 = _raw(dll, "fmi3DoStep", _F3_STEP) if interface == "cs" else None
            self._flags = (c_bool * 3)()
            self._last = c_double(0.0)
        self._h = self.handle if isinstance(self.handle, int) else \
            ctypes.cast(self.handle, c_void_p).value
        self._initialize(parameters, start_time)

    def _initialize(self, parameters: dict | None, start_time: float) -> None:
        """Parameters, then initialisation (an instance just instantiated or reset)."""
        if parameters:
            self.set_by_name(parameters)
        if self.fmi_version == 2:
            self.fmu.setupExperiment(startTime=start_time)
        self.fmu.enterInitializationMode(**({} if self.fmi_version == 2 else {"startTime": start_time}))
        self.fmu.exitInitializationMode()
        if self.interface == "me":
            self.me = MEStepper(self, start_time)

    def reset(self, parameters: dict | None = None, start_time: float = 0.0, logger=None) -> None:
        """Back to a just-instantiated instance (FMI ``Reset``), then initialised as a new one.

        The run that follows is the run of a freshly instantiated FMU, bit for bit
        (``tests/test_compiled_loop.py``), without loading and instantiating it again.
        """
        self.fmu.reset()  # FMPy raises on an error status
        self._messages.clear()
        self._logger = logger
        self._initialize(parameters, start_time)

    # --- variables ---------------------------------------------------------
    def vr(self, name: str) -> int:
        """Value reference of a variable by name."""
        try:
            return self.vars[name].valueReference
        except KeyError:
            raise SoftPCCError(f"{self.path.name}: no variable named {name!r}") from None

    def signals(self, names, out: np.ndarray | None = None) -> Signals:
        """A preallocated group of variables (values in ``out`` if given)."""
        return Signals([self.vr(n) for n in names], self.fmi_version, out)

    def bool_signals(self, names, out: np.ndarray | None = None) -> BoolSignals:
        """A preallocated group of Boolean variables, read as 0.0 / 1.0 (into ``out``)."""
        return BoolSignals([self.vr(n) for n in names], self.fmi_version, out)

    def _typed(self, names) -> tuple[list, dict]:
        """The Real (FMI 3: Float64) names, and the others by their FMI type."""
        reals, other = [], {}
        for n in names:
            t = self.vars[n].type if n in self.vars else "Real"
            if t in ("Real", "Float64"):
                reals.append(n)
            else:
                other.setdefault(t, []).append(n)
        return reals, other

    def set_by_name(self, values: dict) -> None:
        """Set variables by name (slow path, for parameters): Integer, Boolean and
        Enumeration variables with their own setters, refusing a value that is not a
        whole number (``seed = 1.5``) or, for a Boolean, not 0 or 1."""
        reals, other = self._typed(values)
        sig = self.signals(reals)
        sig.values[: sig.n] = [float(values[n]) for n in reals]
        self.write(sig)
        for t, names in other.items():
            vals = []
            for n in names:
                x = float(values[n])
                if x != round(x) or (t == "Boolean" and x not in (0.0, 1.0)):
                    raise SoftPCCError(f"{self.path.name}: {n} = {values[n]!r}: must be "
                                       f"{'0 or 1' if t == 'Boolean' else 'a whole number'} "
                                       f"(an FMI {t} variable)")
                vals.append(bool(x) if t == "Boolean" else int(x))
            setter = {"Boolean": "setBoolean", "Int32": "setInt32", "Integer": "setInteger",
                      "Enumeration": "setInteger" if self.fmi_version == 2 else "setInt64"}[t]
            try:
                getattr(self.fmu, setter)([self.vr(n) for n in names], vals)
            except Exception:
                self._fail("set", 3)

    def get_by_name(self, names) -> np.ndarray:
        """Read variables by name (slow path), every type as a float."""
        names = list(names)
        reals, other = self._typed(names)
        sig = self.signals(reals)
        self.read(sig)
        got = dict(zip(reals, sig.values[: sig.n]))
        for t, ns in other.items():
            getter = {"Boolean": "getBoolean", "Int32": "getInt32", "Integer": "getInteger",
                      "Enumeration": "getInteger" if self.fmi_version == 2 else "getInt64"}[t]
            got.update(zip(ns, map(float, getattr(self.fmu, getter)([self.vr(n) for n in ns]))))
        return np.array([got[n] for n in names], float)

    def write(self, sig: Signals) -> None:
        """Write a group's ``values`` to the FMU."""
        if self.fmi_version == 2:
            st = self._set(self._h, sig.vr_ptr, sig.n, sig.val_ptr)
        else:
            st = self._set3(self._h, sig.vr_ptr, sig.n, sig.val_ptr, sig.n)
        if st > 1:
            self._fail("set", st)

    def read(self, sig: Signals) -> np.ndarray:
        """Read a group into its ``values`` (returned)."""
        if self.fmi_version == 2:
            st = self._get(self._h, sig.vr_ptr, sig.n, sig.val_ptr)
        else:
            st = self._get3(self._h, sig.vr_ptr, sig.n, sig.val_ptr, sig.n)
        if st > 1:
            self._fail("get", st)
        return sig.values

    def do_step(self, t: float, h: float) -> None:
        """Advance from ``t`` by ``h`` (co-simulation, or the master's ME integrator)."""
        if self.interface == "me":
            self.me.advance(t, h)
            return
        if self.fmi_version == 2:
            st = self._step(self._h, t, h, 1)
        else:
            st = self._step3(self._h, t, h, True, ctypes.addressof(self._flags),
                             ctypes.addressof(self._flags) + 1,
                             ctypes.addressof(self._flags) + 2, ctypes.addressof(self._last))
        if st > 1:
            self._fail("doStep", st, t)

    # --- bound calls for the master's hot loop -----------------------------
    # The bound callables call fresh function pointers that declare no
    # argument types, on arguments converted to ctypes objects once: ctypes
    # then skips per-call conversion, about a third of the cost of a call
    # (BENCHMARKS.md).  The prototypes of the slow paths above stay as they are.
    def _bare(self, name: str):
        f = self.fmu.dll[name]  # __getitem__: a new pointer, not FMPy's typed one
        f.restype = c_int
        return f

    def bind_read(self, sig: Signals):
        """A zero-argument callable that reads ``sig`` and returns the FMI status."""
        if isinstance(sig, BoolSignals):
            return self._bind_read_bool(sig)
        args = [c_void_p(self._h), c_void_p(sig.vr_ptr), c_size_t(sig.n), c_void_p(sig.val_ptr)]
        if self.fmi_version == 2:
            return functools.partial(self._bare("fmi2GetReal"), *args)
        return functools.partial(self._bare("fmi3GetFloat64"), *args, c_size_t(sig.n))

    def _bind_read_bool(self, sig: BoolSignals):
        args = [c_void_p(self._h), c_void_p(sig.vr_ptr), c_size_t(sig.n), c_void_p(sig.raw_ptr)]
        if self.fmi_version == 2:
            get = functools.partial(self._bare("fmi2GetBoolean"), *args)
        else:
            get = functools.partial(self._bare("fmi3GetBoolean"), *args, c_size_t(sig.n))
        values, raw, n = sig.values, sig.raw, sig.n

        def read():
            st = get()
            values[:n] = raw[:n]
            return st
        return read

    def bind_write(self, sig: Signals):
        """A zero-argument callable that writes ``sig`` and returns the FMI status."""
        args = [c_void_p(self._h), c_void_p(sig.vr_ptr), c_size_t(sig.n), c_void_p(sig.val_ptr)]
        if self.fmi_version == 2:
            return functools.partial(self._bare("fmi2SetReal"), *args)
        return functools.partial(self._bare("fmi3SetFloat64"), *args, c_size_t(sig.n))

    def bind_step(self):
        """A callable ``(t, h) -> status`` advancing the instance."""
        if self.interface == "me":
            def step(t, h):
                self.me.advance(t, h)
                return 0
            return step
        hd, ct, ch = c_void_p(self._h), c_double(0.0), c_double(0.0)
        if self.fmi_version == 2:
            f, one = self._bare("fmi2DoStep"), c_int(1)

            def step(t, h):
                ct.value = t
                ch.value = h
                return f(hd, ct, ch, one)
            return step
        f, yes = self._bare("fmi3DoStep"), c_bool(True)
        a = ctypes.addressof(self._flags)
        flags = (c_void_p(a), c_void_p(a + 1), c_void_p(a + 2),
                 c_void_p(ctypes.addressof(self._last)))

        def step3(t, h):
            ct.value = t
            ch.value = h
            return f(hd, ct, ch, yes, *flags)
        return step3

    def function_address(self, name: str) -> int:
        """Address of one of the FMU's exported C functions (e.g. ``fmi2DoStep``), for a
        caller in C (:mod:`softpcc.loop.compiled`); valid while the instance lives."""
        return ctypes.cast(getattr(self.fmu.dll, name), c_void_p).value

    def check(self, what: str, status: int, t: float | None = None) -> None:
        """Raise :class:`SoftPCCError` with the FMU's last message if ``status`` is an error."""
        if status > 1:
            self._fail(what, status, t)

    def _fail(self, what, status, t=None):
        last = self._messages[-1] if self._messages else "no message"
        at = f" at t = {t:.6g} s" if t is not None else ""
        raise SoftPCCError(f"{self.path.name}: {what} failed{at} (status {status}): {last}")

    def free(self) -> None:
        """Terminate and free the instance."""
        try:
            self.fmu.terminate()
        except Exception:
            pass
        self.fmu.freeInstance()


class InstancePool:
    """FMU instances kept between runs and reset (FMI ``Reset``) rather than loaded again.

    :meth:`acquire` hands out an idle instance of the same FMU file (same path, size
    and modification time), interface and instance name, reset and initialised with
    the run's parameters, or a new :class:`Instance`; :meth:`release` keeps it for the
    next run (at most ``max_idle`` per kind) or frees it.  Thread-safe: an instance is
    used by one run at a time.  ``$SOFTPCC_FMU_REUSE=0`` (or ``enabled = False``) makes
    every run instantiate its FMUs afresh.
    """

    def __init__(self, max_idle: int = 4):
        import os
        import threading

        self.max_idle = max_idle
        self.enabled = os.environ.get("SOFTPCC_FMU_REUSE", "1") != "0"
        self._idle: dict = {}
        self._lock = threading.Lock()
        self.reused = self.created = 0

    @staticmethod
    def _key(path: Path, name: str, interface: str):
        st = Path(path).stat()
        return (str(Path(path).resolve()), st.st_mtime_ns, st.st_size, name, interface)

    def acquire(self, path: Path, name: str, interface: str = "cs",
                parameters: dict | None = None, logger=None) -> Instance:
        """An initialised instance of ``path`` (reset if it ran before), as :class:`Instance` takes."""
        if not Path(path).exists():  # Instance's message
            return Instance(path, name, interface, parameters, logger=logger)
        key = self._key(path, name, interface) if self.enabled else None
        inst = None
        if key is not None:
            with self._lock:
                idle = self._idle.get(key)
                inst = idle.pop() if idle else None
        if inst is not None:
            try:
                inst.reset(parameters, logger=logger)
                self.reused += 1
                return inst
            except Exception:  # a reset that fails: start afresh
                inst.free()
        inst = Instance(path, name, interface, parameters, logger=logger)
        inst._pool_key = key
        self.created += 1
        return inst

    def release(self, inst: Instance, healthy: bool = True) -> None:
        """Keep ``inst`` for the next run (``healthy``: its run ended without an FMU error), or free it."""
        key = getattr(inst, "_pool_key", None)
        if key is None or not healthy or not self.enabled:
            inst.free()
            return
        try:
            inst.fmu.terminate()
        except Exception:
            inst.free()
            return
        inst._logger = None
        with self._lock:
            idle = self._idle.setdefault(key, [])
            if len(idle) < self.max_idle:
                idle.append(inst)
                return
        inst.free()

    def clear(self) -> None:
        """Free every idle instance."""
        with self._lock:
            idle, self._idle = self._idle, {}
        for lst in idle.values():
            for inst in lst:
                inst.free()


POOL = InstancePool()
"""The process's pool (the master's FMUs: :func:`softpcc.loop.wiring._open_fmus`)."""


class MEStepper:
    """The master's integrator for a model-exchange instance.

    Classical RK4 with sub-steps of at most ``h_max``, stopping exactly at the
    FMU's time events (handled by event iteration).  Fit for the plant at
    the communication steps used here: its fastest mode times ``h_max``
    stays well inside RK4's stability region (checked by the CS/ME agreement
    tests).
    """

    def __init__(self, inst: Instance, t0: float, h_max: float = 1e-3):
        self.inst, self.fmu, self.h_max = inst, inst.fmu, h_max
        md = inst.md
        self.v2 = inst.fmi_version == 2
        self.nx = md.numberOfContinuousStates if self.v2 else len(md.derivatives)
        self.x = np.zeros(max(self.nx, 1))
        self.dx = np.zeros(max(self.nx, 1))
        dp = POINTER(c_double)
        self._xp, self._dxp = self.x.ctypes.data_as(dp), self.dx.ctypes.data_as(dp)
        self.t = t0
        self.next_event = np.inf
        self._event_iteration()  # after initialisation the FMU is in event mode
        self._get_states()

    def _event_iteration(self):
        f = self.fmu
        while True:
            info = f.newDiscreteStates() if self.v2 else f.updateDiscreteStates()
            if not info[0]:
                break
        self.next_event = info[5] if info[4] else np.inf
        f.enterContinuousTimeMode()

    def _get_states(self):
        if self.nx:
            self.fmu.getContinuousStates(self._xp, self.nx)

    def _deriv(self, t, x):
        f = self.fmu
        f.setTime(t)
        if not self.nx:
            return self.dx
        self.x[:] = x
        f.setContinuousStates(self._xp, self.nx)
        if self.v2:
            f.getDerivatives(self._dxp, self.nx)
        else:
            f.getContinuousStateDerivatives(self._dxp, self.nx)
        return self.dx.copy()

    def advance(self, t: float, h: float) -> None:
        """Integrate from ``t`` to ``t + h`` through any time events."""
        t_end = t + h
        while self.t < t_end - 1e-12:
            t1 = min(t_end, self.next_event)
            while self.t < t1 - 1e-12:
                dt = min(self.h_max, t1 - self.t)
                x, tt = self.x.copy(), self.t
                if self.nx:
                    k1 = self._deriv(tt, x)
                    k2 = self._deriv(tt + dt / 2, x + dt / 2 * k1)
                    k3 = self._deriv(tt + dt / 2, x + dt / 2 * k2)
                    k4 = self._deriv(tt + dt, x + dt * k3)
                    x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                self.t = tt + dt
                self._deriv(self.t, x)  # leave the FMU at the new point
                self.fmu.completedIntegratorStep()
            if self.next_event <= self.t + 1e-12:
                self.fmu.enterEventMode()
                self._event_iteration()
                self._get_states()
