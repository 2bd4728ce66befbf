"""Statistics and figures of a study's results: what a controller designer reads.

Everything here reads a :class:`StudyTable` -- the runs' parameters and metrics as NumPy
columns, no rows -- so a study of any size is summed up from about 100 bytes a run.
For the tracking errors (:data:`ERROR_METRICS`) over the runs that finished:

* percentiles p5, p50, p95 and the maximum, over all runs and per grid point
  (:func:`numpy.percentile`, linear interpolation);
* the sensitivity of each error to each varied numeric parameter: Spearman's rank
  correlation (monotone, scale-free; ties get average ranks) and the standardised
  coefficient of a joint linear regression on all of them (SRC: the error's change
  in standard deviations per standard deviation of the parameter, the others held;
  ``r2`` says how much of the spread the linear model explains);
* figures: the error distribution (histogram with p5/p50/p95) and the error against
  each parameter.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

ERROR_METRICS = ("rms_error_m", "max_error_m")
PERCENTILES = (5, 50, 95)

# units of study parameters the figures can name (the scenario's units otherwise)
_UNITS = {"regulator.delay": "s", "regulator.tau": "s", "sensors.camera.latency": "s",
          "controller.kv": "1/s", "controller.kp": "1/s²", "duration": "s"}


def metric_label(m: str) -> str:
    """Axis label of an error metric, in mm."""
    return {"rms_error_m": "RMS tip error [mm]", "max_error_m": "max tip error [mm]"}.get(
        m, f"{m} [mm]")


def percentiles(x) -> dict:
    """``{"n", "p5", "p50", "p95", "max"}`` of the finite values of ``x`` (None when empty)."""
    a = np.asarray(x if isinstance(x, np.ndarray) else [v for v in x if v is not None], dtype=float)
    a = a[np.isfinite(a)]
    out = {"n": int(a.size)}
    for p in PERCENTILES:
        out[f"p{p}"] = float(np.percentile(a, p)) if a.size else None
    out["max"] = float(a.max()) if a.size else None
    return out


def ranks(x) -> np.ndarray:
    """Ranks 1..n, ties sharing their average rank."""
    x = np.asarray(x, dtype=float)
    order = np.argsort(x, kind="mergesort")
    r = np.empty(x.size)
    r[order] = np.arange(1, x.size + 1)
    _, inv, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inv, weights=r)
    return (sums / counts)[inv]


def spearman(x, y) -> float | None:
    """Spearman's rank correlation of ``x`` and ``y`` (None if either is constant)."""
    rx, ry = ranks(x), ranks(y)
    if rx.size < 3 or np.ptp(rx) == 0 or np.ptp(ry) == 0:
        return None
    return float(np.corrcoef(rx, ry)[0, 1])


def standardised_regression(X: np.ndarray, y: np.ndarray) -> tuple:
    """Standardised regression coefficients of ``y`` on the columns of ``X``, and R².

    Constant columns get None.  Needs more runs than parameters.
    """
    X = np.asarray(X, dtype=float)
    y = np.asarray(y, dtype=float)
    sx, sy = X.std(axis=0), y.std()
    live = sx > 0
    coef = [None] * X.shape[1]
    if sy == 0 or live.sum() == 0 or y.size <= live.sum() + 1:
        return coef, None
    Z = (X[:, live] - X[:, live].mean(axis=0)) / sx[live]
    zy = (y - y.mean()) / sy
    b, *_ = np.linalg.lstsq(Z, zy, rcond=None)
    r2 = 1.0 - float(np.sum((zy - Z @ b) ** 2) / np.sum(zy ** 2))
    for j, v in zip(np.flatnonzero(live), b):
        coef[j] = float(v)
    return coef, r2


class StudyTable:
    """A study's numeric columns, one row per run: all its statistics and figures read.

    Parameter values and metrics as float64 arrays (NaN: the run has no value, or the
    parameter is not a number), 8 bytes a value -- the least that exact percentiles
    need -- plus two flags a run; no dicts or strings per run, so a study's driver
    holds about ``8 * (parameters + metrics + 2) + 2`` bytes a run.

    Parameters
    ----------
    study : softpcc.design.study.Study
    """

    EXTRA = ("run_wall_s", "run_cpu_s")

    def __init__(self, study):
        self.parameters = list(study.parameters)
        self.metrics = list(study.metrics) + [c for c in self.EXTRA if c not in study.metrics]
        self.grid = dict(study.grid)
        self.samples = getattr(study.runs, "samples", 1)
        n = len(study.runs)
        self.P = np.full((n, len(self.parameters)), np.nan)
        self.M = np.full((n, len(self.metrics)), np.nan)
        self.done = np.zeros(n, dtype=bool)
        self.failed = np.zeros(n, dtype=bool)

    @classmethod
    def from_rows(cls, study, rows) -> "StudyTable":
        """The table of run rows (dicts with ``index``, ``params``, ``metrics``, ``error``)."""
        t = cls(study)
        for r in rows:
            t.set(r["index"], r)
        return t

    def set(self, i: int, row: dict) -> None:
        """Record run ``i``'s row (its last record wins)."""
        for j, p in enumerate(self.parameters):
            v = row["params"].get(p)
            self.P[i, j] = v if isinstance(v, (int, float)) and not isinstance(v, bool) else np.nan
        vals = {**row.get("metrics", {}), **{c: row.get(c) for c in self.EXTRA}}
        self.M[i] = [v if isinstance(v, (int, float)) and v is not None else np.nan
                     for v in map(vals.get, self.metrics)]
        self.done[i], self.failed[i] = True, bool(row.get("error"))

    def column(self, name: str) -> np.ndarray:
        """A metric's (or ``run_wall_s``/``run_cpu_s``'s) column."""
        return self.M[:, self.metrics.index(name)]

    def ok(self, metric: str) -> np.ndarray:
        """Runs that finished without error and have ``metric``."""
        return self.done & ~self.failed & np.isfinite(self.column(metric))

    def coords(self) -> tuple:
        """Each run's index along each grid axis (in ``study.grid`` order)."""
        shape = tuple(len(v) for v in self.grid.values())
        return np.unravel_index(np.arange(len(self.done)) // self.samples, shape) if shape else ()


def study_statistics(study, rows) -> dict:
    """Percentiles and sensitivities of a study's errors (see the module docstring).

    Parameters
    ----------
    study : softpcc.design.study.Study
    rows : StudyTable or list of dict
        The runs: a :class:`StudyTable`, or run rows (``index``, ``params``,
        ``metrics``, ``error``).

    Returns
    -------
    dict
        ``{"metrics": [...], "overall": {metric: percentiles}, "per_point": [{"point": {..},
        metric: percentiles}], "sensitivity": {metric: {"parameters": {p: {"spearman",
        "src"}}, "r2"}}}``, values in SI (m).
    """
    t = rows if isinstance(rows, StudyTable) else StudyTable.from_rows(study, rows)
    metrics = [m for m in ERROR_METRICS if m in study.metrics]
    stats = {"metrics": metrics, "runs_ok": int(t.ok(metrics[0]).sum()) if metrics else 0,
             "overall": {m: percentiles(t.column(m)[t.ok(m)]) for m in metrics}}
    stats["per_point"] = []
    if t.grid and any(len(v) > 1 for v in t.grid.values()):
        coords = t.coords()
        for combo in itertools.product(*(range(len(v)) for v in t.grid.values())):
            here = np.logical_and.reduce([c == k for c, k in zip(coords, combo)])
            point = {k: v[c] for (k, v), c in zip(t.grid.items(), combo)}
            stats["per_point"].append({"point": point, **{
                m: percentiles(t.column(m)[t.ok(m) & here]) for m in metrics}})
    stats["sensitivity"] = {}
    for m in metrics:
        ok = t.ok(m)
        cols = [j for j in range(len(t.parameters)) if ok.any() and np.isfinite(t.P[ok, j]).all()]
        y, X = t.column(m)[ok], t.P[ok][:, cols]
        coef, r2 = standardised_regression(X, y) if cols else ([], None)
        stats["sensitivity"][m] = {"r2": r2, "parameters": {
            t.parameters[j]: {"spearman": spearman(X[:, i], y), "src": coef[i]}
            for i, j in enumerate(cols)}}
    return stats


def _mm(v):
    return "—" if v is None else f"{v * 1e3:.4g}"


def _num(v):
    return "—" if v is None else f"{v:+.3f}"


def format_table(stats: dict) -> str:
    """The statistics as a plain-text table (errors in mm)."""
    lines = []
    for m in stats["metrics"]:
        entries = [("all", stats["overall"][m])]
        entries += [(", ".join(f"{k}={v:g}" if isinstance(v, (int, float)) else f"{k}={v}"
                               for k, v in e["point"].items()), e[m]) for e in stats["per_point"]]
        # the label column as wide as its longest label: a label cut short can make
        # two grid points read the same
        w = max([44] + [len(label) for label, _ in entries])
        lines.append(f"{m} [mm]:")
        lines.append(f"  {'runs':<{w}} {'n':>6} {'p5':>9} {'p50':>9} {'p95':>9} {'max':>9}")
        for label, q in entries:
            lines.append(f"  {label:<{w}} {q['n']:>6} {_mm(q['p5']):>9} {_mm(q['p50']):>9} "
                         f"{_mm(q['p95']):>9} {_mm(q['max']):>9}")
        sens = stats["sensitivity"][m]
        if sens["parameters"]:
            r2 = "—" if sens["r2"] is None else f"{sens['r2']:.2f}"
            pw = max([32] + [len(p) for p in sens["parameters"]])
            lines.append(f"  sensitivity {'parameter':<{pw}} {'spearman':>9} {'SRC':>9}   (R² {r2})")
            for p, s in sens["parameters"].items():
                lines.append(f"  {'':<11} {p:<{pw}} {_num(s['spearman']):>9} {_num(s['src']):>9}")
    return "\n".join(lines)


_LENGTH_KEYS = ("robot.L0", "robot.radius", "robot.bellow_offset", "sensors.camera.noise_std",
                "ik.tol")
_ANGLE_KEYS = ("robot.theta_max", "sensors.imu.noise_std", "sensors.imu.quantisation",
               "ik.tip_angle")
"""Scenario keys given in the scenario's ``[units]`` (length, angle); the others are SI."""


def param_label(p: str, units=None) -> str:
    """Axis label of a study parameter, with its unit.

    ``units``: the scenario's :class:`~softpcc.scenario.Units` (its length and
    angle units, in which its length and angle keys are given); ``plant.*``
    values are the plant FMU's, in SI.  A key whose unit is not known here is
    labelled without one rather than with a guess.
    """
    if p.startswith("plant_scale."):
        return f"{p} [× nominal]"
    if p in _UNITS:
        return f"{p} [{_UNITS[p]}]"
    if p.startswith("plant."):
        unit = _fmu_units().get(p.split(".")[-1])
        return f"{p} [{unit}]" if unit else p
    if p in _LENGTH_KEYS or p in _ANGLE_KEYS:
        if units is None:
            return f"{p} [the scenario's {'length' if p in _LENGTH_KEYS else 'angle'} unit]"
        return f"{p} [{units.length if p in _LENGTH_KEYS else units.angle}]"
    if p.endswith("_hz"):
        return f"{p} [Hz]"
    return p


def _fmu_units() -> dict:
    """The plant FMU's parameter units by name (``L0`` -> ``m``, ``gravity`` -> ``m/s2``)."""
    from softpcc.model import dynamics as dyn_mod
    from softpcc.model.robot import make_robot

    return {v.name.split(".")[-1]: v.unit for v in dyn_mod.param_vars(make_robot(n_segments=1))}


def _scenario_units(study):
    """The study's scenario's ``[units]``, or None when it cannot be read here."""
    try:
        from softpcc.scenario import load_scenario
        return load_scenario(study.scenario).units
    except Exception:  # noqa: BLE001 -- a label falls back to naming the unit's kind
        return None


def figures(out: Path, study, rows, stats: dict) -> list:
    """``error_distribution.png``, ``error_vs_<param>.png`` and (two grid axes) ``heatmap.png``.

    ``rows``: a :class:`StudyTable` or run rows, as for :func:`study_statistics`.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = rows if isinstance(rows, StudyTable) else StudyTable.from_rows(study, rows)
    if not stats["metrics"]:
        return []
    m = stats["metrics"][0]
    ok = t.ok(m)
    if not ok.any():
        return []
    units = _scenario_units(study)
    files = [_distribution(plt, out, study, t.column(m)[ok], stats, m,
                           failed=int((t.done & ~ok).sum()))]
    rho = stats["sensitivity"][m]["parameters"]
    for p in rho:
        fig, ax = plt.subplots(figsize=(5, 3.6))
        x = t.P[:, t.parameters.index(p)]
        for label, sel in _groups(t, ok, p):
            ax.plot(x[sel], t.column(m)[sel] * 1e3, "o", ms=3, alpha=0.6,
                    label=f"{label} ({int(sel.sum())} runs)")
        s = rho[p]
        ax.set_title(f"{study.name}\nSpearman ρ = {_num(s['spearman'])}, SRC = {_num(s['src'])}",
                     fontsize=9)
        ax.set_xlabel(param_label(p, units))
        ax.set_ylabel(metric_label(m))
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        name = "error_vs_" + p.replace(".", "_") + ".png"
        fig.savefig(out / name, dpi=120)
        plt.close(fig)
        files.append(name)
    files += _heatmap(plt, out, t, ok, m, study, units)
    return files


def _value(k, v) -> str:
    return f"{k} = {v:g}" if isinstance(v, (int, float)) else f"{k} = {v}"


def _groups(t: StudyTable, ok, p) -> list:
    """Runs grouped by the first other grid parameter with several values (for colours)."""
    others = [k for k in t.grid if k != p and len(t.grid[k]) > 1]
    if not others or len(t.grid[others[0]]) > 8:
        return [("all", ok)]
    k = others[0]
    c = t.coords()[list(t.grid).index(k)]
    groups = [(_value(k, v), ok & (c == i)) for i, v in enumerate(t.grid[k])]
    return [g for g in groups if g[1].any()]


def _distribution(plt, out, study, e, stats, m, failed: int = 0) -> str:
    fig = distribution_figure(plt, study, e, stats, m, failed)
    fig.savefig(out / "error_distribution.png", dpi=120)
    plt.close(fig)
    return "error_distribution.png"


def distribution_figure(plt, study, e, stats, m, failed: int = 0):
    """``error_distribution.png``: the runs' errors (>= 0 mm), whole runs on the y-axis,
    and the failed runs, which have no error to show, counted in the legend."""
    from matplotlib.ticker import MaxNLocator

    e = np.asarray(e) * 1e3
    q = stats["overall"][m]
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    lo, hi = float(e.min()), float(e.max())
    # bins over the runs' range (a single run's value gets a bin around it, not one
    # reaching below 0 mm)
    span = hi - lo if hi > lo else max(abs(hi), 1e-9) * 0.1
    edges = np.linspace(max(lo - 0.05 * span, 0.0), hi + 0.05 * span,
                        min(50, max(10, int(np.sqrt(e.size)))) + 1)
    shown = f"{e.size} runs" + (f" ({failed} failed, no error to show)" if failed else "")
    ax.hist(e, bins=edges, color="0.7", edgecolor="0.4", label=shown)
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlim(left=edges[0])
    for p, style in (("p5", ":"), ("p50", "-"), ("p95", "--")):
        ax.axvline(q[p] * 1e3, color="C3", ls=style, label=f"{p} = {q[p] * 1e3:.4g} mm")
    ax.set_xlabel(metric_label(m))
    ax.set_ylabel("runs")
    ax.set_title(f"{study.name}: error distribution (max {q['max'] * 1e3:.4g} mm)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _heatmap(plt, out, t: StudyTable, ok, m, study=None, units=None) -> list:
    gk = [k for k in t.grid if len(t.grid[k]) > 1]
    if len(gk) < 2:
        return []
    a, b = gk[:2]
    va, vb = t.grid[a], t.grid[b]
    coords = t.coords()
    ca, cb = coords[list(t.grid).index(a)], coords[list(t.grid).index(b)]
    Z = np.full((len(vb), len(va)), np.nan)
    for i in range(len(va)):
        for j in range(len(vb)):
            vals = t.column(m)[ok & (ca == i) & (cb == j)]
            if vals.size:
                Z[j, i] = np.median(vals) * 1e3
    fig, ax = plt.subplots(figsize=(5.5, 4))
    im = ax.imshow(Z, origin="lower", aspect="auto", cmap="viridis")
    ax.set_xticks(range(len(va)), [f"{x:g}" if isinstance(x, (int, float)) else str(x) for x in va])
    ax.set_yticks(range(len(vb)), [f"{y:g}" if isinstance(y, (int, float)) else str(y) for y in vb])
    ax.set_xlabel(param_label(a, units))
    ax.set_ylabel(param_label(b, units))
    ax.set_title(f"{getattr(study, 'name', 'study')}: median {metric_label(m)} per grid point",
                 fontsize=9)
    fig.colorbar(im, ax=ax, label=f"median {metric_label(m)} (failed: blank)")
    fig.tight_layout()
    fig.savefig(out / "heatmap.png", dpi=120)
    plt.close(fig)
    return ["heatmap.png"]
