"""Figures of IK runs and closed-loop runs (matplotlib, Agg backend).

The functions take plain arrays (SI units) and write PNGs atomically through
:func:`softpcc.outputs.results.save_figure`; they draw lengths in mm and angles in
deg.  They know nothing of the kinematics: the caller passes the backbone
points of the poses to draw.

* :func:`plot_ik` — the robot at several poses along the desired path, and
  the configuration variables (L, theta, phi per segment) and the position
  error along the trajectory (the paper's Figs. 3-5).
* :func:`plot_tracking`, :func:`plot_error`, :func:`plot_pressures`,
  :func:`plot_states` — closed-loop figures (Figs. 5-8): desired vs
  followed tip path in 3D and top view, error norm over time, commanded vs
  delivered pressures per bellow, states desired / simulated / estimated.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from softpcc.outputs.results import save_figure

# figures are built as matplotlib.figure.Figure, outside pyplot: no GUI
# backend, no global figure registry, and pyplot's import (0.2-0.5 s) saved;
# matplotlib itself is imported where a figure is drawn, so that a run's own
# process, which leaves its figures to forked workers (outputs.figure_workers),
# never imports it

__all__ = ["plot_ik", "plot_tracking", "plot_error", "plot_pressures", "plot_states",
           "config_arrays", "run_figures", "start_run_figures", "run_figure_jobs", "replot_run",
           "state_label"]

_MM = 1e3
_DEG = 180.0 / np.pi


def config_arrays(configs: Any, n_segments: int, planar: bool = False
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(L, theta, phi)``, each (N, n_segments), from the accepted config layouts.

    Parameters
    ----------
    configs : mapping or ndarray
        A mapping with ``"L"``, ``"theta"`` and (spatial) ``"phi"`` arrays of
        shape (N, n_segments) — e.g. ``IKResult.table`` — or an array of shape
        (N, n_segments, k) or (N, k * n_segments) holding per segment
        ``(L, theta[, phi])`` with k = 3 (k = 2 allowed for planar robots).
    """
    if isinstance(configs, Mapping):
        L = np.asarray(configs["L"], float).reshape(-1, n_segments)
        th = np.asarray(configs["theta"], float).reshape(-1, n_segments)
        ph = np.asarray(configs["phi"], float).reshape(-1, n_segments) if "phi" in configs \
            else np.zeros_like(th)
        return L, th, ph
    a = np.asarray(configs, float)
    if a.ndim == 2:
        k = a.shape[1] // n_segments
        if k * n_segments != a.shape[1] or k not in (2, 3):
            raise ValueError(f"configs of shape {a.shape} do not hold (L, theta[, phi]) "
                             f"for {n_segments} segments")
        a = a.reshape(a.shape[0], n_segments, k)
    if a.ndim != 3 or a.shape[1] != n_segments or a.shape[2] not in (2, 3):
        raise ValueError(f"configs of shape {a.shape} do not hold (L, theta[, phi]) "
                         f"for {n_segments} segments")
    if a.shape[2] == 2 and not planar:
        raise ValueError("a spatial robot's configs need (L, theta, phi) per segment")
    ph = a[:, :, 2] if a.shape[2] == 3 else np.zeros(a.shape[:2])
    return a[:, :, 0], a[:, :, 1], ph


def _pose_indices(n: int, n_poses: int) -> list[int]:
    if n_poses <= 0 or n == 0:
        return []
    if n_poses >= n:
        return list(range(n))
    return sorted({int(round(i)) for i in np.linspace(0, n - 1, n_poses)})


def _backbones(fk_backbone: Any, n: int, n_poses: int) -> list[tuple[int, np.ndarray]]:
    """(index, (K, 3) points) pairs of the poses to draw."""
    if fk_backbone is None:
        return []
    if callable(fk_backbone):
        return [(i, np.asarray(fk_backbone(i), float).reshape(-1, 3)) for i in _pose_indices(n, n_poses)]
    if isinstance(fk_backbone, Mapping):
        return [(int(i), np.asarray(b, float).reshape(-1, 3)) for i, b in sorted(fk_backbone.items())]
    seq = list(fk_backbone)
    if len(seq) == n:
        return [(i, np.asarray(seq[i], float).reshape(-1, 3)) for i in _pose_indices(n, n_poses)]
    idx = _pose_indices(n, len(seq))
    if len(idx) != len(seq):
        idx = list(range(len(seq)))
    return [(i, np.asarray(b, float).reshape(-1, 3)) for i, b in zip(idx, seq)]


def _equal_3d(ax, pts: np.ndarray) -> None:
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    c, r = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-9) * 1.05
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_box_aspect((1, 1, 1))


IK_ERROR_FLOOR_MM = 1e-6
"""ik.png's error axis floor [mm] (1 nm): below it an IK error is round-off."""


def _ik_error_axes(a, x: np.ndarray, e_m: np.ndarray) -> None:
    """ik.png's error panel: round-off on a linear axis in nm, larger errors in mm on a log axis.

    A log axis of round-off spans 1e-34 m and leaves gaps at exact zeros; an
    error that stays below 1 µm is drawn as it is, in nm, linear; above, in mm
    on a log axis floored at 1 nm (what is below is drawn there, and said).
    """
    e = e_m * _MM
    top = float(np.nanmax(e)) if e.size else 0.0
    if top < 1e3 * IK_ERROR_FLOOR_MM:
        a.plot(x, e * 1e6, color="k", lw=0.8)
        a.set_ylim(0.0, max(1.15 * top * 1e6, 1.0))
        a.set_ylabel("tip position\nerror [nm]")
        note = f"max {top * 1e6:.2g} nm" + (": round-off" if top < IK_ERROR_FLOOR_MM else "")
        a.text(0.99, 0.92, note, transform=a.transAxes, ha="right", va="top", fontsize=7)
        return
    a.semilogy(x, np.maximum(e, IK_ERROR_FLOOR_MM), color="k", lw=0.8, label="tip position error")
    a.axhline(IK_ERROR_FLOOR_MM, color="gray", ls=":", lw=0.8,
              label="1 nm: round-off below (drawn at 1 nm)")
    a.set_ylim(IK_ERROR_FLOOR_MM / 3, top * 3)
    a.legend(fontsize=7, loc="upper right", framealpha=0.8)
    a.set_ylabel("tip position\nerror [mm]")


def plot_ik(robot: Any, targets: np.ndarray, configs: Any, fk_backbone: Any,
            path_png: str | os.PathLike, *, t: np.ndarray | None = None,
            errors: np.ndarray | None = None, reached: np.ndarray | None = None,
            n_poses: int = 6, title: str | None = None, t_label: str = "t [s]",
            dpi: int = 120) -> Path:
    """Figure of an IK run: poses along the path, configuration variables, error.

    Parameters
    ----------
    robot : softpcc.model.robot.Robot
        Used for the number of segments, ``planar`` (drawn in the X-Z plane)
        and the bounds (drawn dotted).
    targets : ndarray, shape (N, 3)
        Desired tip positions [m].
    configs : mapping or ndarray
        Per point and segment ``L`` [m], ``theta`` [rad], ``phi`` [rad]; see
        :func:`config_arrays` for the layouts accepted.
    fk_backbone : callable or sequence or mapping or None
        Backbone points [m] of the poses to draw: ``fk_backbone(i) -> (K, 3)``
        for point index ``i`` (called for ``n_poses`` evenly spaced
        indices); or a sequence of N arrays (K, 3), one per point (every
        ``N/n_poses``-th is drawn); or a shorter sequence of already chosen
        poses (taken as evenly spaced); or a mapping ``{index: (K, 3)}``.
    path_png : path-like
        Output PNG, written atomically.
    t : ndarray, shape (N,), optional
        Trajectory parameter for the x-axis (default: point index).
    errors : ndarray, shape (N,), optional
        Position error [m] per point (plotted in mm on a log scale, floored at 1 nm).
    reached : ndarray, shape (N, 3), optional
        Tip positions reached [m], drawn as a thin line.
    n_poses : int
        Number of poses drawn.
    title : str, optional
        Figure title.
    t_label : str
        Label of the x-axis when ``t`` is given, with its unit, e.g. ``"t [s]"``
        (the legend names each pose by the label's first word and its unit).

    Returns
    -------
    Path
        ``path_png``.
    """
    P = np.asarray(targets, float).reshape(-1, 3)
    n = P.shape[0]
    nseg = robot.n_segments
    planar = bool(robot.planar)
    L, th, ph = config_arrays(configs, nseg, planar)
    if L.shape[0] != n:
        raise ValueError(f"plot_ik: {L.shape[0]} configurations for {n} targets")
    x = np.arange(n) if t is None else np.asarray(t, float)
    xl = "point index" if t is None else t_label
    sym, unit = (("point", "") if t is None else
                 (t_label.split()[0], t_label[t_label.index("[") + 1:t_label.index("]")]
                  if "[" in t_label and "]" in t_label else ""))
    at = lambda v: f"pose at {sym} = {v:.3g}" + (f" {unit}" if unit else "")
    poses = _backbones(fk_backbone, n, n_poses)

    rows = ["L", "theta"] + ([] if planar else ["phi"]) + (["err"] if errors is not None else [])
    import matplotlib
    from matplotlib.figure import Figure

    fig = Figure(figsize=(13, 2.0 + 1.6 * len(rows)))
    # top/bottom: no band of white under the title; room for the poses' legend below
    gs = fig.add_gridspec(len(rows), 2, width_ratios=(1.15, 1.0), hspace=0.35, wspace=0.18,
                          top=0.9 if title else 0.95, bottom=0.14)
    if planar:
        ax = fig.add_subplot(gs[:, 0])
    else:
        ax = fig.add_subplot(gs[:, 0], projection="3d")
    cmap = matplotlib.colormaps["viridis"]
    allpts = [P]
    if planar:
        ax.plot(P[:, 0] * _MM, P[:, 2] * _MM, "k--", lw=1.2, label="desired path")
        if reached is not None:
            R = np.asarray(reached, float).reshape(-1, 3)
            ax.plot(R[:, 0] * _MM, R[:, 2] * _MM, color="tab:red", lw=0.7, label="reached")
        for k, (i, B) in enumerate(poses):
            c = cmap(k / max(len(poses) - 1, 1))
            ax.plot(B[:, 0] * _MM, B[:, 2] * _MM, "-o", color=c, ms=2.0, lw=2.0,
                    label=at(x[i]))
            allpts.append(B)
        ax.plot([0], [0], "ks", ms=6)
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("z [mm]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, lw=0.3)
    else:
        ax.plot(*(P.T * _MM), "k--", lw=1.2, label="desired path")
        if reached is not None:
            R = np.asarray(reached, float).reshape(-1, 3)
            ax.plot(*(R.T * _MM), color="tab:red", lw=0.7, label="reached")
        for k, (i, B) in enumerate(poses):
            c = cmap(k / max(len(poses) - 1, 1))
            ax.plot(*(B.T * _MM), "-o", color=c, ms=1.5, lw=2.0, label=at(x[i]))
            allpts.append(B)
        ax.scatter([0], [0], [0], color="k", marker="s")
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
        ax.set_zlabel("z [mm]")
        _equal_3d(ax, np.vstack(allpts + [np.zeros((1, 3))]) * _MM)
    # below the poses, not over them (a 3D axes fills its box)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.07 if planar else 0.0), ncol=3,
              fontsize=7, frameon=False)
    ax.set_title("robot poses and desired path")

    seg_colors = matplotlib.colormaps["tab10"]
    axes = []
    for r, name in enumerate(rows):
        a = fig.add_subplot(gs[r, 1], sharex=axes[0] if axes else None)
        axes.append(a)
        if name == "L":
            for s in range(nseg):
                a.plot(x, L[:, s] * _MM, color=seg_colors(s), label=f"segment {s + 1}")
                seg = robot.segments[s]
                for k, b in enumerate((seg.L0 + seg.dL_min, seg.L0 + seg.dL_max)):
                    a.axhline(b * _MM, color=seg_colors(s), ls=":", lw=0.8,
                              label="bounds (dotted)" if s == nseg - 1 and k == 0 else None)
            a.set_ylabel("L [mm]")
            a.legend(fontsize=7, ncol=min(nseg + 1, 5), loc="lower left", bbox_to_anchor=(0, 1.0),
                     frameon=False, borderaxespad=0.1)
        elif name == "theta":
            for s in range(nseg):
                a.plot(x, th[:, s] * _DEG, color=seg_colors(s))
            tm = max(seg.theta_max for seg in robot.segments) * _DEG
            if np.nanmax(np.abs(th)) * _DEG > 0.8 * tm:
                for b in (-tm, tm) if planar else (tm,):
                    a.axhline(b, color="gray", ls=":", lw=0.8)
            a.set_ylabel("θ [deg]")
        elif name == "phi":
            for s in range(nseg):
                # unwrapped for display: phi's jumps at +-180 deg are not motions
                a.plot(x, np.unwrap(ph[:, s]) * _DEG, color=seg_colors(s))
            a.set_ylabel("φ [deg] (unwrapped)")
        else:
            _ik_error_axes(a, x, np.asarray(errors, float).reshape(-1))
        a.grid(True, lw=0.3)
        if r < len(rows) - 1:
            a.tick_params(labelbottom=False)
    axes[-1].set_xlabel(xl)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path_png, dpi=dpi)


# ---------------------------------------------------------------------------
# closed-loop figures
# ---------------------------------------------------------------------------
_DES = dict(color="k", ls="--", lw=1.1, zorder=3)   # desired: dashed, drawn on top
_SIM = dict(color="tab:blue", lw=2.2, alpha=0.75, zorder=2)  # simulated: wide, beneath
_EST = dict(color="tab:orange", lw=0.8, alpha=0.9, zorder=2.5)


def _figure(w: float, h: float):
    """A figure outside pyplot (cheaper, nothing global) with constrained layout (no overlaps)."""
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), layout="constrained")


def _suptitle(fig, what: str, title: str | None) -> None:
    """``what — title`` over the figure, wrapped to its width (a narrow planar
    figure would clip a long scenario name: constrained layout does not wrap)."""
    import textwrap

    text = f"{what} — {title}" if title else what
    # about 9 characters of the 12-point title font per inch of figure width
    fig.suptitle(textwrap.fill(text, width=max(20, int(9 * fig.get_figwidth()))))


def _lead_in(ax, transient: float | None, label: bool = False) -> None:
    """Shade the lead-in, which the error statistics leave out."""
    if transient:
        ax.axvspan(0.0, transient, color="0.85", zorder=0, lw=0,
                   label="lead-in (not in RMS)" if label else None)


def _stopped(ax, stopped: float | None, label: bool = False) -> None:
    """Mark where a failed run stopped: its records end there (``summary.json``'s ``failed``)."""
    if stopped is not None:
        ax.axvline(stopped, color="tab:red", ls="-.", lw=1.2, zorder=3,
                   label=_stopped_text(stopped) if label else None)


def _stopped_text(stopped: float) -> str:
    """The legend's words for :func:`_stopped`'s mark."""
    return f"run failed: stopped at t = {stopped:.4g} s"


def plot_tracking(t: np.ndarray, desired: np.ndarray, actual: np.ndarray,
                  path_png: str | os.PathLike, *, estimated: np.ndarray | None = None,
                  planar: bool = False, transient: float | None = None,
                  title: str | None = None, stopped: float | None = None,
                  dpi: int = 100) -> Path:
    """Desired vs simulated tip path in mm, in the robot's plane(s).

    Parameters
    ----------
    t : ndarray (N,)
        Time [s].
    desired, actual : ndarray (N, 3)
        Desired and simulated tip positions [m].
    estimated : ndarray (N, 3), optional
        Estimated tip positions [m].
    planar : bool
        A planar robot: its path is drawn in the bending plane x-z (world);
        otherwise top view x-y and side view x-z.
    transient : float, optional
        Lead-in [s]: the simulated path during it is drawn grey.
    stopped : float, optional
        A failed run's last time [s]: its last point is marked.
    """
    t = np.asarray(t, float)
    D = np.asarray(desired, float).reshape(-1, 3) * _MM
    A = np.asarray(actual, float).reshape(-1, 3) * _MM
    E = None if estimated is None else np.asarray(estimated, float).reshape(-1, 3) * _MM
    planes = [(0, 2)] if planar else [(0, 1), (0, 2)]
    fig = _figure(5.5 * len(planes) + 0.5, 5.0)
    axs = fig.subplots(1, len(planes), squeeze=False)[0]
    lead = t < (transient or 0.0)
    for ax, (a, b) in zip(axs, planes):
        ax.plot(A[~lead, a], A[~lead, b], label="simulated", **_SIM)
        if lead.any():
            ax.plot(A[lead, a], A[lead, b], color="0.6", lw=1.2, zorder=2.2,
                    label=f"simulated, lead-in (t < {transient:g} s)")
        if E is not None:
            ax.plot(E[:, a], E[:, b], label="estimated", **_EST)
        ax.plot(D[:, a], D[:, b], label="desired", **_DES)
        ax.plot(*A[0, [a, b]], "o", color="tab:green", ms=5, zorder=4, label="start")
        if stopped is not None:
            ax.plot(*A[-1, [a, b]], "X", color="tab:red", ms=8, zorder=4,
                    label=_stopped_text(stopped))
        ax.set_xlabel(f"{'xyz'[a]} [mm]")
        ax.set_ylabel(f"{'xyz'[b]} [mm]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, lw=0.3)
        ax.set_title("bending plane (x–z)" if planar else
                     ("top view (x–y)" if b == 1 else "side view (x–z)"))
    h, lab = axs[0].get_legend_handles_labels()
    fig.legend(h, lab, loc="outside lower center", ncol=len(h), fontsize=8, frameon=False)
    _suptitle(fig, "Tip path", title)
    return save_figure(fig, path_png, dpi=dpi)


_EVENT_TEXT = {"payload": "payload picked up", "push": "push", "leak": "bellow leaks"}


def disturbance_events(record: dict | None) -> list[tuple[str, float]]:
    """``(kind, t)`` of the disturbances a run's ``summary["plant"]["disturbance"]`` records."""
    d = record or {}
    out = []
    if d.get("payload_mass", 0) > 0:
        out.append(("payload", float(d["payload_t"])))
    if d.get("push_duration", 0) > 0 and any(d.get("push_force", ())):
        out.append(("push", float(d["push_t"])))
    if d.get("leak_bellow", 0) > 0 and d.get("leak_gain", 1) < 1:
        out.append(("leak", float(d["leak_t"])))
    return out


def plot_error(t: np.ndarray, error: np.ndarray, path_png: str | os.PathLike, *,
               reference: np.ndarray | None = None, transient: float | None = None,
               title: str | None = None, stopped: float | None = None, dpi: int = 100,
               events=()) -> Path:
    """Tip position error over time [mm]; with ``reference`` (N, 3) also as % of |x_d|.

    ``transient`` [s]: the lead-in, shaded; the RMS and maximum in the
    legend are those after it (as in ``summary.json``).  ``stopped`` [s]: where
    a failed run stopped, marked.  ``events``: ``(kind, t)`` of disturbances
    (:func:`disturbance_events`), marked.
    """
    t = np.asarray(t, float)
    e = np.asarray(error, float).reshape(-1)
    after = t >= min(transient or 0.0, 0.5 * t[-1]) - 1e-9 if t.size else np.ones(0, bool)
    nplots = 2 if reference is not None else 1
    fig = _figure(10, 2.6 * nplots + 0.6)
    axs = fig.subplots(nplots, 1, sharex=True, squeeze=False)[:, 0]
    ea = e[after] if after.any() else e
    rms, mx = (float(np.sqrt(np.mean(ea**2))), float(np.max(ea))) if ea.size else (np.nan, np.nan)
    _lead_in(axs[0], transient, label=True)
    axs[0].plot(t, e * _MM, color="tab:red", lw=0.9,
                label=f"after lead-in: RMS {rms * _MM:.3g} mm, max {mx * _MM:.3g} mm")
    for k, (kind, te) in enumerate(events):
        for a in axs:
            a.axvline(te, color="k", lw=0.8, ls="--",
                      label=f"{_EVENT_TEXT.get(kind, kind)}, t = {te:g} s" if a is axs[0] else None)
    axs[0].set_ylabel("‖x − x_d‖ [mm]")
    for i, a in enumerate(axs):
        _stopped(a, stopped, label=i == 0)
    # above the axes, not in them: a steady error runs along the top right, where
    # an inner legend would sit on it
    axs[0].legend(fontsize=8, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=2,
                  frameon=False, borderaxespad=0.2)
    if reference is not None:
        ref = np.linalg.norm(np.asarray(reference, float).reshape(-1, 3), axis=1)
        _lead_in(axs[1], transient)
        axs[1].plot(t, 100 * e / np.where(ref > 0, ref, np.nan), color="tab:purple", lw=0.9)
        axs[1].set_ylabel("‖x − x_d‖ / ‖x_d‖ [%]")
    for a in axs:
        a.grid(True, lw=0.3)
    axs[-1].set_xlabel("t [s]")
    _suptitle(fig, "Tip position error", title)
    return save_figure(fig, path_png, dpi=dpi)


def plot_pressures(t: np.ndarray, commanded: np.ndarray, delivered: np.ndarray,
                   path_png: str | os.PathLike, *, labels: Sequence[str] | None = None,
                   limits: tuple[float, float] | None = None, transient: float | None = None,
                   title: str | None = None, stopped: float | None = None, dpi: int = 100) -> Path:
    """Commanded vs delivered pressure per bellow [kPa], one panel per segment.

    Parameters
    ----------
    t : ndarray (N,)
        Time [s].
    commanded, delivered : ndarray (N, 3 * n_segments)
        Pressures [Pa], three bellows per segment.
    labels : sequence of str, optional
        One per bellow of a segment (default ``bellow 1..3``).
    limits : (p_min, p_max), optional
        Regulator range [Pa], drawn dotted.
    transient : float, optional
        Lead-in [s], shaded.
    stopped : float, optional
        A failed run's last time [s], marked.
    """
    from matplotlib.lines import Line2D

    t = np.asarray(t, float)
    U = np.atleast_2d(np.asarray(commanded, float))
    V = np.atleast_2d(np.asarray(delivered, float))
    nch = U.shape[1]
    nseg = max(1, (nch + 2) // 3)
    labels = list(labels) if labels is not None else [f"bellow {j + 1}" for j in range(3)]
    fig = _figure(10, 2.2 * nseg + 1.2)
    axs = fig.subplots(nseg, 1, sharex=True, squeeze=False)[:, 0]
    cols = ["tab:blue", "tab:orange", "tab:green"]
    # narrower for each later bellow: bellows that carry the same pressure (a planar
    # robot's 2 and 3) show as a band inside a band, not as one hiding the other
    widths = [2.8, 1.9, 1.0]
    for c in range(nch):
        a = axs[min(c // 3, nseg - 1)]
        a.plot(t, V[:, c] / 1e3, "-", color=cols[c % 3], lw=widths[c % 3], alpha=0.85)
        a.plot(t, U[:, c] / 1e3, "--", color=cols[c % 3], lw=0.9)
    for s, a in enumerate(axs):
        same = _equal_bellows(V[:, 3 * s:3 * s + 3], labels)
        if same:
            a.text(0.005, 0.97, same, transform=a.transAxes, fontsize=8, va="top",
                   bbox=dict(facecolor="white", edgecolor="none", alpha=0.8, pad=1.0))
        _lead_in(a, transient)
        _stopped(a, stopped)
        if limits is not None:
            for b in limits:
                a.axhline(b / 1e3, color="gray", ls=":", lw=0.8)
        a.set_ylabel(f"segment {s + 1}\np [kPa]")
        a.grid(True, lw=0.3)
    axs[-1].set_xlabel("t [s]")
    handles = [Line2D([], [], color=cols[j], lw=widths[j], label=labels[j]) for j in range(min(3, nch))]
    handles += [Line2D([], [], color="k", lw=1.6, alpha=0.8, label="delivered (regulator output)"),
                Line2D([], [], color="k", ls="--", lw=0.9, label="commanded")]
    if limits is not None:
        handles.append(Line2D([], [], color="gray", ls=":", lw=0.8, label="regulator range"))
    if transient:
        from matplotlib.patches import Patch
        handles.append(Patch(color="0.85", label="lead-in"))
    if stopped is not None:
        handles.append(Line2D([], [], color="tab:red", ls="-.", lw=1.2, label=_stopped_text(stopped)))
    # seven entries fit the width in one row; more in two
    fig.legend(handles=handles, loc="outside lower center", fontsize=8, frameon=False,
               ncol=len(handles) if len(handles) <= 7 else (len(handles) + 1) // 2)
    _suptitle(fig, "Bellow pressures", title)
    return save_figure(fig, path_png, dpi=dpi)


def _equal_bellows(P: np.ndarray, labels: Sequence[str]) -> str:
    """``"bellow 2 = bellow 3"`` for a segment's bellows whose pressures agree to 1 Pa, else ""."""
    pairs = [f"{labels[i]} = {labels[j]}" for i in range(P.shape[1]) for j in range(i + 1, P.shape[1])
             if P.shape[0] and float(np.max(np.abs(P[:, i] - P[:, j]))) < 1.0]
    return ", ".join(pairs) + " (the same pressure, drawn over each other)" if pairs else ""


def plot_states(t: np.ndarray, desired: np.ndarray, simulated: np.ndarray,
                path_png: str | os.PathLike, *, estimated: np.ndarray | None = None,
                labels: Sequence[str] | None = None, transient: float | None = None,
                title: str | None = None, stopped: float | None = None, dpi: int = 100,
                simulated_label: str = "simulated") -> Path:
    """State variables over time: desired, simulated and (optionally) estimated.

    Parameters
    ----------
    t : ndarray (N,)
        Time [s].
    desired, simulated, estimated : ndarray (N, nq)
        States in SI (strain [-], curvatures [1/m]).
    labels : sequence of str, optional
        Axis label per state with its unit (default ``q1 .. q{nq}``), e.g.
        ``"seg1.eps [1]"``.
    transient : float, optional
        Lead-in [s], shaded.
    stopped : float, optional
        A failed run's last time [s], marked.
    simulated_label : str
        Legend of ``simulated`` ("estimated" for a plant without PCC states).
    """
    t = np.asarray(t, float)
    Qd = np.atleast_2d(np.asarray(desired, float))
    Qs = np.atleast_2d(np.asarray(simulated, float))
    Qe = None if estimated is None else np.atleast_2d(np.asarray(estimated, float))
    nq = Qs.shape[1]
    labels = list(labels) if labels is not None else [f"q{i + 1}" for i in range(nq)]
    ncol = 3 if nq % 3 == 0 else 2 if nq % 2 == 0 else 1
    nrow = int(np.ceil(nq / ncol))
    fig = _figure(4.4 * ncol, 2.0 * nrow + 1.0)
    axs = fig.subplots(nrow, ncol, sharex=True, squeeze=False)
    for i in range(nq):
        a = axs[i // ncol, i % ncol]
        _lead_in(a, transient, label=i == 0)
        _stopped(a, stopped, label=i == 0)
        a.plot(t, Qs[:, i], label=simulated_label, **(_EST if simulated_label == "estimated"
                                                       else _SIM))
        if Qe is not None:
            a.plot(t, Qe[:, i], label="estimated", **_EST)
        a.plot(t, Qd[:, i], label="desired", **_DES)
        a.set_ylabel(labels[i])
        a.grid(True, lw=0.3)
    for j in range(nq, nrow * ncol):
        axs[j // ncol, j % ncol].set_visible(False)
    for a in axs[-1]:
        a.set_xlabel("t [s]")
    h, lab = axs[0, 0].get_legend_handles_labels()
    fig.legend(h, lab, loc="outside lower center", ncol=len(h), fontsize=8, frameon=False)
    _suptitle(fig, "States", title)
    return save_figure(fig, path_png, dpi=dpi)


_STATE_SYMBOL = {"eps": "ε", "kx": "κx", "ky": "κy", "k": "κ"}
_UNIT_TEXT = {"1": "–", "1/m": "1/m", "1/s": "1/s", "1/(m.s)": "1/(m·s)"}


def state_label(name: str, unit: str) -> str:
    """``"seg2.kx"``, ``"1/m"`` -> ``"κx, segment 2 [1/m]"``."""
    seg, _, comp = name.partition(".")
    sym = _STATE_SYMBOL.get(comp, comp)
    where = f", segment {seg[3:]}" if seg.startswith("seg") else ""
    return f"{sym}{where} [{_UNIT_TEXT.get(unit, unit)}]"


RUN_FIGURES = ("tracking", "error", "pressures", "states")


def run_figures(columns: Mapping[str, np.ndarray], units: Mapping[str, str], info: Mapping[str, Any],
                out: str | os.PathLike, fmt: str = "png", workers: Any = None) -> list[Path]:
    """The figures of a closed-loop run from its recorded columns (as in ``results.csv``).

    Parameters
    ----------
    columns, units : mapping
        The columns of ``results.csv`` (``t``, ``x_d``, ``x``, ``err``,
        ``seg<i>.p<j>_cmd`` and ``seg<i>.p<j>`` (commanded and delivered pressures),
        ``q_d.*``, ``q.*`` (rates ``q.*_dot`` are not drawn), ``q_hat.*``) and their units.
    info : mapping
        From ``summary.json``: ``scenario`` (title), ``transient_s``,
        ``planar`` and ``pressure_range_pa`` (each optional).
    out : path-like
        Directory; writes ``tracking``, ``error``, ``pressures`` and
        ``states`` (and ``tip_angle`` when ``info`` has a ``tip_angle``) with the suffix ``fmt``.
    fmt : {"png", "pdf", "svg"}
    workers : softpcc.outputs.figure_workers.FigureWorkers, optional
        Workers started earlier (matplotlib imported meanwhile); by default two
        are forked now.  Without fork (or with other threads running) the
        figures are drawn in this process.

    Returns
    -------
    list of Path
    """
    return start_run_figures(columns, units, info, out, fmt, workers)()


def start_run_figures(columns: Mapping[str, np.ndarray], units: Mapping[str, str],
                      info: Mapping[str, Any], out: str | os.PathLike, fmt: str = "png",
                      workers: Any = None):
    """Start drawing :func:`run_figures`'s figures; returns the call that waits for them.

    Between the two the caller's process is free (e.g. to write ``results.csv``).
    """
    from softpcc.outputs import figure_workers

    jobs, costs = run_figure_jobs(columns, units, info, out, fmt)
    workers = workers or figure_workers.start(2)
    names = [out_path(out, name, fmt) for name in RUN_FIGURES]
    if len(jobs) > len(RUN_FIGURES):  # a tip-angle task: its figure too
        names.append(out_path(out, "tip_angle", fmt))
    if workers is None:
        figure_workers.run_jobs(jobs)
        return lambda: names
    workers.submit(jobs, costs)

    def wait() -> list[Path]:
        workers.wait()
        return names

    return wait


def out_path(out: str | os.PathLike, name: str, fmt: str) -> Path:
    """Where figure ``name`` of a run goes."""
    return Path(out) / f"{name}.{fmt}"


def run_figure_jobs(columns: Mapping[str, np.ndarray], units: Mapping[str, str],
                    info: Mapping[str, Any], out: str | os.PathLike, fmt: str = "png"
                    ) -> tuple[list[tuple], list[float]]:
    """:func:`run_figures`'s figures as ``(function, args, kwargs)`` jobs, with their costs.

    Each job holds only the arrays its figure draws (the jobs are pickled to
    the figure workers).  The costs are the CPU seconds a figure took on the
    development machine (per panel: tracking 0.12, states 0.08, pressures
    0.05 + 0.08; error 0.15), only used to balance the workers.
    """
    if fmt not in ("png", "pdf", "svg"):
        raise ValueError(f"figure format {fmt!r}: allowed png, pdf, svg")
    c = columns
    t = np.asarray(c["t"], float)
    stack = lambda names: np.stack([np.asarray(c[k], float) for k in names], axis=1)
    block = lambda pre: stack([k for k in c if k.startswith(pre)])
    des, act = stack(["x_d", "y_d", "z_d"]), stack(["x", "y", "z"])
    # a failed run's records end where it stopped: every figure marks the place
    stopped = float(t[-1]) if info.get("failed") and t.size else None
    kw = dict(title=info.get("scenario"), transient=info.get("transient_s"), stopped=stopped)
    lim = info.get("pressure_range_pa")
    planar = bool(info.get("planar"))
    snames = [k[2:] for k in c if k.startswith("q.") and not k.endswith("_dot")]
    pressures = [k for k in c if re.fullmatch(r"seg\d+\.p\d+", k)]
    p = lambda name: out_path(out, name, fmt)
    if snames:
        states = dict(estimated=block("q_hat."), labels=[state_label(nm, units.get("q." + nm, ""))
                                                         for nm in snames], **kw)
        actual = stack(["q." + nm for nm in snames])
    else:  # an external plant has no PCC states: the estimate is all there is
        snames = [k[6:] for k in c if k.startswith("q_hat.")]
        states = dict(labels=[state_label(nm, units.get("q_hat." + nm, "")) for nm in snames],
                      simulated_label="estimated", **kw)
        actual = block("q_hat.")
    jobs = [
        (plot_tracking, (t, des, act, p("tracking")), dict(planar=planar, **kw)),
        (plot_states, (t, block("q_d."), actual, p("states")), states),
        (plot_error, (t, np.asarray(c["err"], float), p("error")),
         dict(reference=des, events=disturbance_events((info.get("plant") or {}).get("disturbance")),
              **kw)),
        (plot_pressures, (t, stack([k + "_cmd" for k in pressures]), stack(pressures),
                          p("pressures")), dict(limits=tuple(lim) if lim else None, **kw)),
    ]
    costs = [0.12 * (1 if planar else 2), 0.08 * len(snames), 0.15,
             0.05 + 0.08 * max(1, len(pressures) // 3)]
    ta = info.get("tip_angle")
    if ta and all(k in c and "q_d." + k[2:] in c for k in ta["weights"]):
        w = ta["weights"]
        angle = lambda pre: sum(np.asarray(c[pre + k[2:]], float) * f for k, f in w.items())
        jobs.append((plot_tip_angle, (t, angle("q_d."), angle("q."), ta["target_rad"],
                                      p("tip_angle")), dict(kw)))
        costs.append(0.1)
    return jobs, costs


def plot_tip_angle(t: np.ndarray, desired: np.ndarray, simulated: np.ndarray, target: float,
                   path_png: str | os.PathLike, *, transient: float | None = None,
                   title: str | None = None, dpi: int = 100, **_ignored) -> Path:
    """The tip angle over a run [deg]: the IK's task, the reference's and the simulated one.

    ``desired``, ``simulated`` [rad] per sample (the sum of the segments'
    bending angles, as ``summary.json``'s ``tip_angle`` weights say);
    ``target`` [rad], the IK's ``[ik] tip_angle``.
    """
    t = np.asarray(t, float)
    d, s = np.degrees(np.asarray(desired, float)), np.degrees(np.asarray(simulated, float))
    fig = _figure(10, 3.6)
    ax = fig.subplots()
    _lead_in(ax, transient, label=True)
    ax.axhline(np.degrees(target), color="0.5", ls=":", lw=1.0,
               label=f"IK task: tip angle {np.degrees(target):.4g} deg")
    ax.plot(t, s, label="simulated", **_SIM)
    ax.plot(t, d, label="desired (IK reference)", **_DES)
    after = t >= (transient or 0.0)
    if after.any():
        err = np.abs(s[after] - np.degrees(target))
        ax.plot([], [], " ", label=f"after lead-in: |simulated - task| max {err.max():.3g} deg")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("tip angle [deg]")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=8, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=2, frameon=False,
              borderaxespad=0.2)
    _suptitle(fig, "Tip angle", title)
    return save_figure(fig, path_png, dpi=dpi)


def replot_run(run_dir: str | os.PathLike, fmt: str = "png") -> list[Path]:
    """Redraw a closed-loop run's figures from its ``results.csv`` and ``summary.json``.

    What ``softpcc plot DIR [--format png|pdf|svg]`` does.

    Raises
    ------
    SoftPCCError
        ``run_dir`` has no ``results.csv`` of a closed-loop run.
    """
    import json

    from softpcc.errors import SoftPCCError
    from softpcc.outputs.results import read_csv

    run_dir = Path(run_dir)
    csv = run_dir / "results.csv"
    if not csv.is_file():
        raise SoftPCCError(f"{csv}: no such file (a directory written by 'softpcc run' holds it)")
    cols, units = read_csv(csv)
    missing = [k for k in ("t", "x_d", "x", "err") if k not in cols]
    if missing:
        raise SoftPCCError(f"{csv}: column(s) {', '.join(missing)} missing: not a closed-loop run")
    summ = run_dir / "summary.json"
    info = json.loads(summ.read_text()) if summ.is_file() else {}
    from softpcc.outputs import progress

    with progress.step("writing figures"):
        return run_figures(cols, units, info, run_dir, fmt)
