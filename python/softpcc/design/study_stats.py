"""Statistics and figures of a study's results: what a controller designer reads.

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
    a = np.asarray([v for v in x if v is not None], dtype=float)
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


def _numeric(rows, p) -> bool:
    return all(isinstance(r["params"].get(p), (int, float)) and not isinstance(r["params"].get(p), bool)
               for r in rows)


def _ok(rows, metric):
    return [r for r in rows if not r.get("error") and r["metrics"].get(metric) is not None]


def study_statistics(study, rows: list) -> dict:
    """Percentiles and sensitivities of a study's errors (see the module docstring).

    Parameters
    ----------
    study : softpcc.design.study.Study
    rows : list of dict
        The run rows (``params``, ``metrics``, ``error``).

    Returns
    -------
    dict
        ``{"metrics": [...], "overall": {metric: percentiles}, "per_point": [{"point": {..},
        metric: percentiles}], "sensitivity": {metric: {"parameters": {p: {"spearman",
        "src"}}, "r2"}}}``, values in SI (m).
    """
    metrics = [m for m in ERROR_METRICS if m in study.metrics]
    stats = {"metrics": metrics, "runs_ok": len(_ok(rows, metrics[0])) if metrics else 0,
             "overall": {m: percentiles(r["metrics"][m] for r in _ok(rows, m)) for m in metrics}}
    keys = list(study.grid)
    stats["per_point"] = []
    if keys and any(len(v) > 1 for v in study.grid.values()):
        for combo in itertools.product(*study.grid.values()):
            point = dict(zip(keys, combo))
            here = [r for r in rows if all(r["params"].get(k) == v for k, v in point.items())]
            stats["per_point"].append({"point": point, **{
                m: percentiles(r["metrics"][m] for r in _ok(here, m)) for m in metrics}})
    stats["sensitivity"] = {}
    for m in metrics:
        ok = _ok(rows, m)
        params = [p for p in study.parameters if ok and _numeric(ok, p)]
        y = np.array([r["metrics"][m] for r in ok], dtype=float)
        X = np.array([[r["params"][p] for p in params] for r in ok], dtype=float).reshape(len(ok), len(params))
        coef, r2 = standardised_regression(X, y) if params else ([], None)
        stats["sensitivity"][m] = {"r2": r2, "parameters": {
            p: {"spearman": spearman(X[:, j], y), "src": coef[j]} for j, p in enumerate(params)}}
    return stats


def _mm(v):
    return "—" if v is None else f"{v * 1e3:.4g}"


def _num(v):
    return "—" if v is None else f"{v:+.3f}"


def format_table(stats: dict) -> str:
    """The statistics as a plain-text table (errors in mm)."""
    lines = []
    for m in stats["metrics"]:
        lines.append(f"{m} [mm]:")
        lines.append(f"  {'runs':<44} {'n':>6} {'p5':>9} {'p50':>9} {'p95':>9} {'max':>9}")
        entries = [("all", stats["overall"][m])]
        entries += [(", ".join(f"{k}={v:g}" if isinstance(v, (int, float)) else f"{k}={v}"
                               for k, v in e["point"].items()), e[m]) for e in stats["per_point"]]
        for label, q in entries:
            lines.append(f"  {label[:44]:<44} {q['n']:>6} {_mm(q['p5']):>9} {_mm(q['p50']):>9} "
                         f"{_mm(q['p95']):>9} {_mm(q['max']):>9}")
        sens = stats["sensitivity"][m]
        if sens["parameters"]:
            r2 = "—" if sens["r2"] is None else f"{sens['r2']:.2f}"
            lines.append(f"  sensitivity {'parameter':<32} {'spearman':>9} {'SRC':>9}   (R² {r2})")
            for p, s in sens["parameters"].items():
                lines.append(f"  {'':<11} {p[:32]:<32} {_num(s['spearman']):>9} {_num(s['src']):>9}")
    return "\n".join(lines)


def param_label(p: str) -> str:
    """Axis label of a study parameter, with its unit where known."""
    if p.startswith("plant_scale."):
        return f"{p} [× nominal]"
    if p in _UNITS:
        return f"{p} [{_UNITS[p]}]"
    return f"{p} [scenario units]"


def figures(out: Path, study, rows: list, stats: dict) -> list:
    """``error_distribution.png``, ``error_vs_<param>.png`` and (two grid axes) ``heatmap.png``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not stats["metrics"]:
        return []
    m = stats["metrics"][0]
    ok = _ok(rows, m)
    if not ok:
        return []
    files = [_distribution(plt, out, study, ok, stats, m)]
    rho = stats["sensitivity"][m]["parameters"]
    for p in rho:
        fig, ax = plt.subplots(figsize=(5, 3.6))
        for label, group in _groups(study, ok, p):
            ax.plot([r["params"][p] for r in group], [r["metrics"][m] * 1e3 for r in group],
                    "o", ms=3, alpha=0.6, label=f"{label} ({len(group)} runs)")
        s = rho[p]
        ax.set_title(f"{study.name}\nSpearman ρ = {_num(s['spearman'])}, SRC = {_num(s['src'])}",
                     fontsize=9)
        ax.set_xlabel(param_label(p))
        ax.set_ylabel(metric_label(m))
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        name = "error_vs_" + p.replace(".", "_") + ".png"
        fig.savefig(out / name, dpi=120)
        plt.close(fig)
        files.append(name)
    files += _heatmap(plt, out, study, ok, m)
    return files


def _groups(study, ok, p) -> list:
    """Runs grouped by the first other grid parameter with several values (for colours)."""
    others = [k for k in study.grid if k != p and len(study.grid[k]) > 1]
    if not others or len(study.grid[others[0]]) > 8:
        return [("all", ok)]
    k = others[0]
    groups = [(f"{k} = {v:g}" if isinstance(v, (int, float)) else f"{k} = {v}",
               [r for r in ok if r["params"].get(k) == v]) for v in study.grid[k]]
    return [g for g in groups if g[1]]


def _distribution(plt, out, study, ok, stats, m) -> str:
    e = np.array([r["metrics"][m] for r in ok]) * 1e3
    q = stats["overall"][m]
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    ax.hist(e, bins=min(50, max(10, int(np.sqrt(e.size)))), color="0.7", edgecolor="0.4",
            label=f"{e.size} runs")
    for p, style in (("p5", ":"), ("p50", "-"), ("p95", "--")):
        ax.axvline(q[p] * 1e3, color="C3", ls=style, label=f"{p} = {q[p] * 1e3:.4g} mm")
    ax.set_xlabel(metric_label(m))
    ax.set_ylabel("runs")
    ax.set_title(f"{study.name}: error distribution (max {q['max'] * 1e3:.4g} mm)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "error_distribution.png", dpi=120)
    plt.close(fig)
    return "error_distribution.png"


def _heatmap(plt, out, study, ok, m) -> list:
    gk = [k for k in study.grid if len(study.grid[k]) > 1]
    if len(gk) < 2:
        return []
    a, b = gk[:2]
    va, vb = study.grid[a], study.grid[b]
    Z = np.full((len(vb), len(va)), np.nan)
    for i, x in enumerate(va):
        for j, y in enumerate(vb):
            vals = [r["metrics"][m] for r in ok if r["params"].get(a) == x and r["params"].get(b) == y]
            if vals:
                Z[j, i] = np.median(vals) * 1e3
    fig, ax = plt.subplots(figsize=(5.5, 4))
    im = ax.imshow(Z, origin="lower", aspect="auto", cmap="viridis")
    ax.set_xticks(range(len(va)), [f"{x:g}" for x in va])
    ax.set_yticks(range(len(vb)), [f"{y:g}" for y in vb])
    ax.set_xlabel(param_label(a))
    ax.set_ylabel(param_label(b))
    fig.colorbar(im, ax=ax, label=f"median {metric_label(m)} (failed: blank)")
    fig.tight_layout()
    fig.savefig(out / "heatmap.png", dpi=120)
    plt.close(fig)
    return ["heatmap.png"]
