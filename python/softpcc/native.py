"""Compile CasADi functions to native code and call them with no Python overhead.

A ``casadi.Function`` called from Python costs tens of microseconds per call
in argument conversion alone, which would dominate a 250 Hz control loop or a
per-point IK.  :func:`compile_function` generates C with
``casadi.CodeGenerator``, builds it with gcc into a shared library cached by
the hash of its source, and returns a :class:`NativeFunction` whose call is
one ctypes call on preallocated buffers (about a microsecond).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from .errors import SoftPCCError


def cache_dir(name: str = "native") -> Path:
    """Directory of compiled artefacts: ``$SOFTPCC_CACHE/<name>`` or ``<repo>/build/<name>``."""
    env = os.environ.get("SOFTPCC_CACHE")
    root = Path(env) if env else Path(__file__).resolve().parents[2] / "build"
    d = root / name
    d.mkdir(parents=True, exist_ok=True)
    return d


def densified(fun: ca.Function, name: str | None = None) -> ca.Function:
    """A copy of ``fun`` with dense inputs and outputs (so buffers are plain arrays)."""
    name = name or fun.name()
    # SX functions are re-traced in SX; anything else (map, external, MX) is
    # called through MX so that it is not inlined
    sym = ca.SX.sym if fun.is_a("SXFunction") else ca.MX.sym
    ins = [sym(fun.name_in(i), fun.size_in(i)) for i in range(fun.n_in())]
    outs = fun.call(ins)
    return ca.Function(name, ins, [ca.densify(o) for o in outs],
                       fun.name_in(), fun.name_out())


def build_shared_library(c_source: Path, out: Path, flags: tuple[str, ...] = ("-O2",)) -> Path:
    """Compile one C file into a shared library (atomically: temp file, then rename)."""
    cc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if cc is None:
        raise SoftPCCError("no C compiler found: install gcc (apt-get install gcc) or set CC")
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    cmd = [cc, *flags, "-fPIC", "-shared", str(c_source), "-o", tmp, "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        os.unlink(tmp)
        first = (proc.stderr.strip().splitlines() or ["?"])[0]
        raise SoftPCCError(f"gcc failed on {c_source.name}: {first}")
    os.replace(tmp, out)
    return out


_LIBRARIES: dict = {}
"""In-process cache: id of a CasADi Function -> (function, densified, library path)."""


def generate_c(functions, basename: str, options: dict) -> dict[str, str]:
    """C sources of CasADi functions, by file name.

    ``casadi.CodeGenerator`` writes into the working directory, so this runs
    it in a temporary one and returns ``{"<basename>.c": ..., ["<basename>.h": ...]}``.
    Unused parameters of the generated functions are marked as such
    (:func:`softpcc.csource.mark_unused_parameters`), so that the sources
    compile without warnings at ``-Wall -Wextra``.
    """
    from .csource import mark_unused_parameters

    gen = ca.CodeGenerator(basename + ".c", options)
    for f in functions:
        gen.add(f)
    with tempfile.TemporaryDirectory(prefix="softpcc_gen_") as tmp:
        old = os.getcwd()
        os.chdir(tmp)
        try:
            gen.generate()
        finally:
            os.chdir(old)
        return {p.name: mark_unused_parameters(p.read_text()) if p.suffix == ".c"
                else p.read_text() for p in sorted(Path(tmp).iterdir())}


def _compile(f: ca.Function, name: str, flags: tuple[str, ...]) -> Path:
    """Generate C for ``f`` and build it, or find the library built from the same source."""
    src = generate_c([f], name, {"with_header": False, "casadi_int": "long long"})[name + ".c"]
    key = hashlib.sha256((src + " ".join(flags) + ca.__version__).encode()).hexdigest()[:16]
    so = cache_dir() / f"{name}_{key}.so"
    if not so.exists():
        c = cache_dir() / f"{name}_{key}.c"
        c.write_text(src)
        build_shared_library(c, so, flags)
    return so


class NativeFunction:
    """A compiled CasADi function with preallocated buffers.

    Parameters
    ----------
    fun : casadi.Function
        Any function; inputs and outputs are densified.
    flags : tuple of str
        Compiler flags.

    Notes
    -----
    ``__call__`` returns views of internal output buffers that the next call
    overwrites; copy them if they must live longer.
    """

    def __init__(self, fun: ca.Function, flags: tuple[str, ...] = ("-O2",)):
        name = "spcc_" + fun.name()
        key = (id(fun), flags)
        hit = _LIBRARIES.get(key)
        if hit is None or hit[0] is not fun:
            f = densified(fun, name)
            hit = (fun, f, _compile(f, name, flags))
            _LIBRARIES[key] = hit  # keeps ``fun`` alive, so its id stays unique
        _, f, so = hit
        self._bind(f, so, name)

    @classmethod
    def load(cls, library: Path, name: str) -> "NativeFunction":
        """A function of an already built CasADi library (dense inputs and outputs)."""
        f = ca.external(name, str(library))
        dense = all(f.nnz_in(i) == f.numel_in(i) for i in range(f.n_in())) and \
            all(f.nnz_out(i) == f.numel_out(i) for i in range(f.n_out()))
        if not dense:
            raise SoftPCCError(f"{library}: {name} has sparse inputs or outputs")
        self = cls.__new__(cls)
        self._bind(f, Path(library), name)
        return self

    def _bind(self, f: ca.Function, so: Path, name: str) -> None:
        self.name = name
        self.function = f
        self.library = so
        lib = ctypes.CDLL(str(so))
        self._lib = lib
        LL = ctypes.c_longlong
        work = getattr(lib, self.name + "_work")
        work.argtypes = [ctypes.POINTER(LL)] * 4
        sz = [LL(0) for _ in range(4)]
        work(*[ctypes.byref(s) for s in sz])
        n_arg, n_res, n_iw, n_w = (max(int(s.value), 1) for s in sz)
        self._iw = (LL * n_iw)()
        self._w = np.zeros(n_w)
        self.inputs = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self.outputs = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        self._shapes = [f.size_out(i) for i in range(f.n_out())]
        dp = ctypes.POINTER(ctypes.c_double)
        self._arg = (dp * n_arg)(*[b.ctypes.data_as(dp) for b in self.inputs])
        self._res = (dp * n_res)(*[b.ctypes.data_as(dp) for b in self.outputs])
        # no declared argument types, arguments converted once: ctypes skips
        # per-call conversion (about a third of the cost of a call)
        fn = lib[self.name]
        fn.restype = ctypes.c_int
        self._call = functools.partial(
            fn, *(ctypes.c_void_p(a) for a in (ctypes.addressof(self._arg),
                                               ctypes.addressof(self._res),
                                               ctypes.addressof(self._iw), self._w.ctypes.data)),
            ctypes.c_int(0))

    def __call__(self, *args) -> list[np.ndarray]:
        """Evaluate; returns the flat (column-major) output buffers."""
        for buf, a in zip(self.inputs, args):
            buf[:] = np.ravel(a, order="F")
        self.run()
        return self.outputs

    def run(self) -> None:
        """Evaluate with whatever is in :attr:`inputs` (fastest path)."""
        if self._call():
            raise SoftPCCError(f"native function {self.name} failed")

    def bind_output(self, i: int, buffer: np.ndarray) -> None:
        """Write output ``i`` into ``buffer`` (contiguous float64 of its size) from now on."""
        if (buffer.dtype != np.float64 or buffer.shape != self.outputs[i].shape
                or not buffer.flags.c_contiguous):
            raise ValueError(f"{self.name}: output {i} needs a contiguous float64 buffer of "
                             f"{self.outputs[i].size}")
        self.outputs[i] = buffer
        self._res[i] = buffer.ctypes.data_as(ctypes.POINTER(ctypes.c_double))

    def output_matrix(self, i: int) -> np.ndarray:
        """Output ``i`` reshaped to its matrix shape (a copy)."""
        return self.outputs[i].reshape(self._shapes[i], order="F").copy()
