"""Where the plant FMU's co-simulation step spends its time.

The step (``softpcc.model.plant.implicit_midpoint``) is an MX graph over three
generated SX functions: ``factor`` (the modified Newton matrix M + h/2 R +
h^2/4 dK/dq and its QR factors, once per step), ``resid`` (the momentum
residual, once per Newton iteration and once more for the step's residual
check) and ``update`` (the back substitution, once per iteration).  This
script generates C for them and for ``step`` exactly as the FMU build does
(gcc -O2), times each in a C loop (process CPU time, no Python in the loop)
and prints the breakdown.

Usage: ``softpcc bench plant_step --json [--segments 1,4]``
"""

from __future__ import annotations

import subprocess
import tempfile
from pathlib import Path

import numpy as np

from softpcc.bench import machine
from softpcc.model import dynamics as dy
from softpcc.model import plant as plant_mod
from softpcc.model.robot import make_robot
from softpcc.native import generate_c

MAIN = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "prof.h"
static double now(void) {
    struct timespec ts; clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}
static casadi_int iw[1024]; static casadi_real w[1 << 16];
#define TIME(label, fn, ...) do { \
    const casadi_real *arg[16] = {__VA_ARGS__}; casadi_real *res[4] = {out0, out1, 0, 0}; \
    fn(arg, res, iw, w, 0); \
    double t0 = now(); for (long i = 0; i < N; i++) fn(arg, res, iw, w, 0); \
    printf("%s %.4f\n", label, (now() - t0) / N * 1e6); } while (0)
int main(void) {
    static casadi_real out0[4096], out1[4096];
    const long N = NCALLS;
    %BODY%
    return 0;
}
"""


def profile(n_seg: int, calls: int = 20000) -> dict:
    robot = make_robot(n_seg)
    model = plant_mod.plant_model(robot, disturbance=False)  # the plain step's functions
    step = model.step
    funs = {f.name(): f for f in step.find_functions()}
    resid, factor, update = funs["resid"], funs["factor"], funs["update"]
    n = dy.n_dof(robot)
    p0 = np.asarray(dy.dynamics(robot).p0, float)
    u = np.tile((12e3, -6e3, 3e3), robot.n_segments).astype(float)
    rng = np.random.default_rng(0)
    q0 = rng.uniform(-0.02, 0.02, n) + np.tile([0.0, 3.0, -2.0], n_seg)
    v0 = rng.uniform(-1.0, 1.0, n)
    h = 4e-3
    # the Newton matrix at this point, for update's inputs
    F = np.asarray(factor(v0, q0, v0, u, p0, h)).ravel()
    Q, R = F[:n * n], F[n * n:2 * n * n]
    r = np.asarray(resid(v0, q0, v0, u, p0, h)).ravel()

    def arr(name, x):
        return f"static const casadi_real {name}[{len(x)}] = {{{', '.join(repr(float(v)) for v in x)}}};"

    x0 = np.concatenate([q0, v0])
    body = "\n    ".join([arr("q0", q0), arr("v0", v0), arr("u", u), arr("p", p0),
                          arr("h", [h]), arr("x0", x0), arr("Q", Q), arr("R", R), arr("r", r),
                          'TIME("factor", prof_factor, v0, q0, v0, u, p, h);',
                          'TIME("resid", prof_resid, v0, q0, v0, u, p, h);',
                          'TIME("update", prof_update, v0, r, Q, R);',
                          'TIME("step", prof_step, x0, u, p, h);',
                          'TIME("ode", prof_ode, x0, u, p);',
                          'TIME("output", prof_output, x0, u, p);'])
    import casadi as ca
    ren = []
    for name, f in (("factor", factor), ("resid", resid), ("update", update), ("step", step),
                    ("ode", model.ode), ("output", model.output)):
        sym = [ca.MX.sym(f"i{i}", f.sparsity_in(i)) for i in range(f.n_in())]
        ren.append(ca.Function(f"prof_{name}", sym, f.call(sym)))
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for fname, text in generate_c(ren, "prof", {"with_header": True}).items():
            (d / fname).write_text(text)
        (d / "main.c").write_text(MAIN.replace("%BODY%", body).replace("NCALLS", str(calls)))
        proc = subprocess.run(["gcc", "-O2", "-std=c99", "-o", str(d / "prof"),
                               str(d / "main.c"), str(d / "prof.c"), "-lm"], cwd=d,
                              capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(proc.stderr[-3000:])
        out = subprocess.run([str(d / "prof")], capture_output=True, text=True, check=True).stdout
    t = {k: float(v) for k, v in (line.split() for line in out.splitlines())}
    t["sum_factor+4resid+3update"] = t["factor"] + 4 * t["resid"] + 3 * t["update"]
    t["ops"] = {k: f.n_instructions() for k, f in (("factor", factor), ("resid", resid),
                                                   ("update", update))}
    return t


def run(segments=(1, 4)) -> dict:
    """Profile the plant step of spatial robots of each size in ``segments``.

    Returns
    -------
    dict
        ``{"machine", "cases": [{"segments", "us": {step, factor, resid, update, ode,
        output, ...}, "share_of_step": {factor, resid, update}, "ops"}]}``; times in
        microseconds of process CPU per call.
    """
    out = {"machine": machine(), "cases": []}
    for n in segments:
        t = profile(n)
        total = t["sum_factor+4resid+3update"]
        share = {k: t[k] * m / total for k, m in (("factor", 1), ("resid", 4), ("update", 3))}
        ops = t.pop("ops")
        out["cases"].append({"case": f"{n} segment(s), spatial", "segments": n, "us": t,
                             "share_of_step": share, "ops": ops})
    return out
