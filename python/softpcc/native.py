"""Compile CasADi functions to native code and call them with no Python overhead.

A ``casadi.Function`` called from Python costs tens of microseconds per call
in argument conversion alone, which would dominate a 250 Hz control loop or a
per-point IK.  :func:`compile_function` generates C with
``casadi.CodeGenerator``, builds it with gcc into a shared library cached by
the hash of its source, and returns a :class:`NativeFunction` whose call is
one ctypes call on preallocated buffers (about a microsecond).

This module is also the one place that knows the build caches (all of them
per checkout, under ``<repo>/build/`` unless redirected):

========== ================================== ===================================
folder     holds                              keyed by
========== ================================== ===================================
native     compiled CasADi functions          generated C, flags, compiler, CasADi
ik_cache   the compiled IK solvers            source of ``softpcc.ik`` and all it
                                              imports, options, compiler, CasADi
fmu_cache  built FMUs (plant, components,     every file of the FMU, C layer,
           controller)                        generator sources, compiler, CasADi
unpacked   FMUs extracted for loading, with   the FMU file's path, size and time
           their parsed descriptions          (``softpcc.fmi.instance``)
========== ================================== ===================================

``$SOFTPCC_CACHE`` moves the four folders, ``$SOFTPCC_FMU_CACHE`` the FMU
cache alone; :func:`clear_caches` (``softpcc cache clear``) empties them.
"""

from __future__ import annotations

import ast
import ctypes
import functools
import hashlib
import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from softpcc.paths import REPO_ROOT
from softpcc.errors import SoftPCCError


CACHE_NAMES = ("native", "ik_cache", "fmu_cache", "unpacked")
"""The build caches, as folder names under :func:`cache_root`."""


def cache_root() -> Path:
    """``$SOFTPCC_CACHE`` or ``<repo>/build``: per checkout, so that no two share a cache."""
    env = os.environ.get("SOFTPCC_CACHE")
    # absolute: compilers run in threads while code generation changes the working directory
    return Path(env).resolve() if env else REPO_ROOT / "build"


def cache_path(name: str) -> Path:
    """Folder of one build cache (of :data:`CACHE_NAMES`), without creating it.

    ``fmu_cache`` is ``$SOFTPCC_FMU_CACHE`` when that is set.
    """
    if name not in CACHE_NAMES:
        raise ValueError(f"cache name must be one of {CACHE_NAMES}, got {name!r}")
    env = os.environ.get("SOFTPCC_FMU_CACHE") if name == "fmu_cache" else None
    return Path(env).resolve() if env else cache_root() / name


def cache_dir(name: str = "native") -> Path:
    """Folder of one build cache (see :func:`cache_path`), created if needed."""
    d = cache_path(name)
    d.mkdir(parents=True, exist_ok=True)
    return d


def clear_caches() -> list[Path]:
    """Delete every file of the build caches (:data:`CACHE_NAMES`).

    Returns
    -------
    list of Path
        The files removed, sorted.  Libraries already loaded by this
        process stay loaded (a fresh process rebuilds them).
    """
    removed = []
    for name in CACHE_NAMES:
        d = cache_path(name)
        if d.is_dir():
            removed += [p for p in d.rglob("*") if p.is_file() or p.is_symlink()]
            shutil.rmtree(d)
    return sorted(removed)


def compiler() -> str:
    """Path of the C compiler: ``$CC`` (default gcc), else ``cc``."""
    cc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if cc is None:
        raise SoftPCCError("no C compiler found: install gcc (apt-get install gcc) or set CC")
    return cc


@functools.lru_cache(maxsize=8)
def _compiler_version(path: str, mtime_ns: int) -> str:
    proc = subprocess.run([path, "--version"], capture_output=True, text=True)
    return (proc.stdout.strip().splitlines() or [""])[0]


def compiler_id(cc: str | None = None) -> str:
    """What identifies a compiler for a cache key: its resolved path and ``--version`` line.

    Parameters
    ----------
    cc : str, optional
        Compiler name or path (default :func:`compiler`).
    """
    path = shutil.which(cc) if cc else compiler()
    if path is None:
        raise SoftPCCError(f"C compiler {cc!r} not found")
    real = os.path.realpath(path)
    return f"{path} -> {real}: {_compiler_version(real, os.stat(real).st_mtime_ns)}"


def _module_file(mod: str, root: Path) -> Path | None:
    base = root.joinpath(*mod.split("."))
    for f in (base.with_suffix(".py"), base / "__init__.py"):
        if f.is_file():
            return f
    return None


def _parsed_imports(text: str, path: str, package: list) -> tuple[list, list]:
    """``(modules, candidates)`` a source imports: the modules named, and the
    ``module.name`` of each ``from module import name`` (a submodule if its file exists)."""
    mods, cands = set(), set()
    for node in ast.walk(ast.parse(text, path)):
        if isinstance(node, ast.Import):
            mods.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level:
                base = package[:len(package) - node.level + 1]
                mod = ".".join(base + ([mod] if mod else []))
            mods.add(mod)
            cands.update(f"{mod}.{a.name}" for a in node.names)
    keep = lambda ms: sorted(m for m in ms if m == "softpcc" or m.startswith("softpcc."))
    return keep(mods), keep(cands)


_AST_MEMO: dict = {}
"""Parsed imports by the SHA-256 of (source, package): parsing the ~20 sources of a
cache key costs about half a second, paid once per source version across processes
(``<cache root>/native/ast_imports.json``)."""


def _memo_file() -> Path:
    return cache_path("native") / "ast_imports.json"


def _memo_lookup(digest: str):
    if not _AST_MEMO:
        try:
            _AST_MEMO.update(json.loads(_memo_file().read_text()))
        except (OSError, ValueError):
            _AST_MEMO["_"] = None  # nothing on disk: do not look again
    return _AST_MEMO.get(digest)


def _memo_store(digest: str, entry: list) -> None:
    _AST_MEMO[digest] = entry
    try:
        f = _memo_file()
        f.parent.mkdir(parents=True, exist_ok=True)
        tmp = f.with_name(f".{f.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({k: v for k, v in _AST_MEMO.items() if k != "_"}))
        os.replace(tmp, f)
    except OSError:  # a read-only cache only costs the parse next time
        pass


@functools.lru_cache(maxsize=512)
def _softpcc_imports(path: str, mtime_ns: int, size: int, root: str) -> tuple[str, ...]:
    """softpcc modules imported anywhere in a file (module level and in functions).

    The parse is memoised on disk by the file's content; which ``from m import
    name`` are submodules is decided here, from the files that exist now.
    """
    rootp = Path(root)
    package = list(Path(path).relative_to(rootp).with_suffix("").parts[:-1])
    data = Path(path).read_bytes()
    digest = hashlib.sha256(data + b"\0" + ".".join(package).encode()).hexdigest()
    entry = _memo_lookup(digest)
    if entry is None:
        entry = list(_parsed_imports(data.decode(), path, package))
        _memo_store(digest, entry)
    mods, cands = entry
    # "from softpcc.model import dynamics" imports softpcc.model.dynamics
    out = set(mods) | {c for c in cands if _module_file(c, rootp) is not None}
    return tuple(sorted(out))


def source_closure(*modules: str, root: Path | None = None) -> list[Path]:
    """The files of ``modules`` and of every softpcc module they import, transitively.

    Imports are read from the source with :mod:`ast` (nothing is imported),
    inside functions too, so a lazily imported generator counts.

    Parameters
    ----------
    *modules : str
        Dotted names, e.g. ``"softpcc.ik"``.
    root : Path, optional
        Folder holding the ``softpcc`` package (default this checkout's ``python/``).
    """
    root = Path(root) if root else Path(__file__).resolve().parents[1]
    todo, seen = list(modules), {}
    while todo:
        mod = todo.pop()
        f = _module_file(mod, root)
        if f is None or mod in seen:
            continue
        seen[mod] = f
        st = f.stat()
        todo += _softpcc_imports(str(f), st.st_mtime_ns, st.st_size, str(root))
    return [seen[m] for m in sorted(seen)]


def source_fingerprint(*modules: str, root: Path | None = None) -> str:
    """SHA-256 of the source of ``modules`` and all they import (see :func:`source_closure`).

    The cache key of an artefact generated by Python code: any change to a
    module that feeds the symbolic model or the code generator changes it.
    """
    root = Path(root) if root else Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for f in source_closure(*modules, root=root):
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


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
    cc = compiler()
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    cmd = [cc, *flags, "-fPIC", "-shared", str(c_source), "-o", tmp, "-lm"]
    # cwd fixed: code generation in another thread may change the working directory
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=out.parent)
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
    from softpcc.csource import mark_unused_parameters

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


DEFAULT_FLAGS = ("-O1",)
"""gcc flags of generated functions.  -O1, not -O2: on CasADi's long straight-line
code -O2 takes about twice as long to compile (the 3-segment plant: 15 s against
25-29 s, loaded machine) for no measurable gain at run time (BENCHMARKS.md, "First
contact")."""


def _library_for(f: ca.Function, name: str, flags: tuple[str, ...]) -> tuple[Path, str]:
    """The cached library's path for ``f`` and the C source it is built from."""
    src = generate_c([f], name, {"with_header": False, "casadi_int": "long long"})[name + ".c"]
    # the generated C is the whole input (it holds the model); plus how it is compiled
    key = hashlib.sha256("\0".join((src, " ".join(flags), compiler_id(), ca.__version__))
                         .encode()).hexdigest()[:16]
    return cache_dir() / f"{name}_{key}.so", src


def _build_missing(so: Path, src: str, flags: tuple[str, ...]) -> Path:
    """Build ``so`` from ``src`` unless it is in the cache (no CasADi: safe in a thread)."""
    if not so.exists():
        from softpcc.outputs import progress

        c = so.with_suffix(".c")
        c.write_text(src)
        with progress.step(f"compiling {so.name.rsplit('_', 1)[0]} "
                           f"({len(src) // 1000} kB of C, gcc {' '.join(flags)})"):
            build_shared_library(c, so, flags)
    return so


def _compile(f: ca.Function, name: str, flags: tuple[str, ...]) -> Path:
    """Generate C for ``f`` and build it, or find the library built from the same source."""
    so, src = _library_for(f, name, flags)
    return _build_missing(so, src, flags)


def prebuild(functions, flags: tuple[str, ...] = DEFAULT_FLAGS, wait: bool = True):
    """Compile several functions at once, gcc processes running in parallel.

    The C code is generated here, one function after the other (CasADi is
    not thread-safe); only the compilers run concurrently, in threads.  A
    later ``NativeFunction(f)`` of one of these functions then loads the
    library at once.

    Parameters
    ----------
    functions : iterable of casadi.Function
    flags : tuple of str
        Compiler flags (those of the later :class:`NativeFunction`).
    wait : bool
        Return when the libraries are built; with False, at once, and the
        call returned waits for them (meanwhile this thread may go on with
        other CasADi work: the compilers touch no CasADi object).

    Returns
    -------
    callable or None
        With ``wait=False``: call it before using the functions.
    """
    from concurrent.futures import ThreadPoolExecutor

    jobs = []
    for fun in functions:
        key = (id(fun), flags)
        hit = _LIBRARIES.get(key)
        if hit is not None and hit[0] is fun:
            continue
        name = "spcc_" + fun.name()
        f = densified(fun, name)
        so, src = _library_for(f, name, flags)
        jobs.append((key, fun, f, so, src))
    if not jobs:
        return None if wait else (lambda: None)
    pool = ThreadPoolExecutor(max_workers=len(jobs))
    futs = [pool.submit(_build_missing, j[3], j[4], flags) for j in jobs]

    def finish() -> None:
        try:
            for (key, fun, f, _, _), fut in zip(jobs, futs):
                _LIBRARIES[key] = (fun, f, fut.result())
        finally:
            pool.shutdown()

    if wait:
        finish()
        return None
    return finish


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

    def __init__(self, fun: ca.Function, flags: tuple[str, ...] = DEFAULT_FLAGS):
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

    def raw_pointers(self) -> tuple[int, int, int, int, int]:
        """``(function, arg, res, iw, w)`` addresses: the call a C caller makes,
        ``function(arg, res, iw, w, 0)``, on this object's buffers (kept alive by it)."""
        fn = ctypes.cast(self._lib[self.name], ctypes.c_void_p).value
        return (fn, ctypes.addressof(self._arg), ctypes.addressof(self._res),
                ctypes.addressof(self._iw), self._w.ctypes.data)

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
