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
from pathlib import Path
from typing import Any, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from softpcc.outputs.results import save_figure  # noqa: E402

__all__ = ["plot_ik", "plot_tracking", "plot_error", "plot_pressures", "plot_states",
           "config_arrays"]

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


def plot_ik(robot: Any, targets: np.ndarray, configs: Any, fk_backbone: Any,
            path_png: str | os.PathLike, *, t: np.ndarray | None = None,
            errors: np.ndarray | None = None, reached: np.ndarray | None = None,
            n_poses: int = 6, title: str | None = None, t_label: str = "t",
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
        Position error [m] per point (plotted on a log scale).
    reached : ndarray, shape (N, 3), optional
        Tip positions reached [m], drawn as a thin line.
    n_poses : int
        Number of poses drawn.
    title : str, optional
        Figure title.
    t_label : str
        Label of the x-axis when ``t`` is given.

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
    xl = "point" if t is None else t_label
    poses = _backbones(fk_backbone, n, n_poses)

    rows = ["L", "theta"] + ([] if planar else ["phi"]) + (["err"] if errors is not None else [])
    fig = plt.figure(figsize=(13, 2.0 + 1.6 * len(rows)))
    gs = fig.add_gridspec(len(rows), 2, width_ratios=(1.15, 1.0), hspace=0.35, wspace=0.18)
    if planar:
        ax = fig.add_subplot(gs[:, 0])
    else:
        ax = fig.add_subplot(gs[:, 0], projection="3d")
    cmap = plt.get_cmap("viridis")
    allpts = [P]
    if planar:
        ax.plot(P[:, 0] * _MM, P[:, 2] * _MM, "k--", lw=1.2, label="desired path")
        if reached is not None:
            R = np.asarray(reached, float).reshape(-1, 3)
            ax.plot(R[:, 0] * _MM, R[:, 2] * _MM, color="tab:red", lw=0.7, label="reached")
        for k, (i, B) in enumerate(poses):
            c = cmap(k / max(len(poses) - 1, 1))
            ax.plot(B[:, 0] * _MM, B[:, 2] * _MM, "-o", color=c, ms=2.0, lw=2.0,
                    label=f"pose at {xl} = {x[i]:.3g}")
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
            ax.plot(*(B.T * _MM), "-o", color=c, ms=1.5, lw=2.0, label=f"pose at {xl} = {x[i]:.3g}")
            allpts.append(B)
        ax.scatter([0], [0], [0], color="k", marker="s")
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
        ax.set_zlabel("z [mm]")
        _equal_3d(ax, np.vstack(allpts + [np.zeros((1, 3))]) * _MM)
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title("robot poses and desired path")

    seg_colors = plt.get_cmap("tab10")
    axes = []
    for r, name in enumerate(rows):
        a = fig.add_subplot(gs[r, 1], sharex=axes[0] if axes else None)
        axes.append(a)
        if name == "L":
            for s in range(nseg):
                a.plot(x, L[:, s] * _MM, color=seg_colors(s), label=f"segment {s + 1}")
                seg = robot.segments[s]
                for b in (seg.L0 + seg.dL_min, seg.L0 + seg.dL_max):
                    a.axhline(b * _MM, color=seg_colors(s), ls=":", lw=0.8)
            a.set_ylabel("L [mm]")
            a.legend(fontsize=7, ncol=min(nseg, 4), loc="best")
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
            e = np.asarray(errors, float).reshape(-1)
            pos = e[e > 0]
            a.semilogy(x, np.where(e > 0, e, np.nan), color="k", lw=0.8)
            if pos.size == 0:
                a.text(0.5, 0.5, "error = 0 everywhere", transform=a.transAxes, ha="center")
            a.set_ylabel("error [m]")
        a.grid(True, lw=0.3)
        if r < len(rows) - 1:
            plt.setp(a.get_xticklabels(), visible=False)
    axes[-1].set_xlabel(xl)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path_png, dpi=dpi)


def plot_tracking(t: np.ndarray, desired: np.ndarray, actual: np.ndarray,
                  path_png: str | os.PathLike, *, estimated: np.ndarray | None = None,
                  title: str | None = None, dpi: int = 120) -> Path:
    """Desired vs followed tip path, in 3D and top view (x-y), in mm.

    Parameters
    ----------
    t : ndarray (N,)
        Time [s] (colours the followed path from start to end).
    desired, actual : ndarray (N, 3)
        Desired and simulated tip positions [m].
    estimated : ndarray (N, 3), optional
        Estimated tip positions [m].
    """
    D = np.asarray(desired, float).reshape(-1, 3) * _MM
    A = np.asarray(actual, float).reshape(-1, 3) * _MM
    fig = plt.figure(figsize=(12, 5.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax3.plot(*D.T, "k--", lw=1.2, label="desired")
    ax3.plot(*A.T, color="tab:blue", lw=1.0, label="simulated")
    if estimated is not None:
        E = np.asarray(estimated, float).reshape(-1, 3) * _MM
        ax3.plot(*E.T, color="tab:orange", lw=0.6, alpha=0.7, label="estimated")
    ax3.scatter(*A[0], color="tab:green", label="start")
    ax3.set_xlabel("x [mm]")
    ax3.set_ylabel("y [mm]")
    ax3.set_zlabel("z [mm]")
    _equal_3d(ax3, np.vstack([D, A]))
    ax3.legend(fontsize=8)
    ax3.set_title("tip path")
    ax = fig.add_subplot(1, 2, 2)
    ax.plot(D[:, 0], D[:, 1], "k--", lw=1.2, label="desired")
    sc = ax.scatter(A[:, 0], A[:, 1], c=np.asarray(t, float), s=2, cmap="viridis", label="simulated")
    fig.colorbar(sc, ax=ax, label="t [s]")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3)
    ax.set_title("top view")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path_png, dpi=dpi)


def plot_error(t: np.ndarray, error: np.ndarray, path_png: str | os.PathLike, *,
               reference: np.ndarray | None = None, title: str | None = None, dpi: int = 120) -> Path:
    """Tip error norm over time [mm]; with ``reference`` (N, 3) also as % of |p_d|."""
    t = np.asarray(t, float)
    e = np.asarray(error, float).reshape(-1)
    nplots = 2 if reference is not None else 1
    fig, axs = plt.subplots(nplots, 1, figsize=(10, 2.8 * nplots), sharex=True, squeeze=False)
    axs[0, 0].plot(t, e * _MM, color="tab:red", lw=0.9)
    axs[0, 0].set_ylabel("|p - p_d| [mm]")
    axs[0, 0].grid(True, lw=0.3)
    if reference is not None:
        ref = np.linalg.norm(np.asarray(reference, float).reshape(-1, 3), axis=1)
        axs[1, 0].plot(t, 100 * e / np.where(ref > 0, ref, np.nan), color="tab:purple", lw=0.9)
        axs[1, 0].set_ylabel("error norm [% of |p_d|]")
        axs[1, 0].grid(True, lw=0.3)
    axs[-1, 0].set_xlabel("t [s]")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path_png, dpi=dpi)


def plot_pressures(t: np.ndarray, commanded: np.ndarray, delivered: np.ndarray,
                   path_png: str | os.PathLike, *, labels: Sequence[str] | None = None,
                   limits: tuple[float, float] | None = None, title: str | None = None,
                   dpi: int = 120) -> Path:
    """Commanded vs delivered pressure per bellow [kPa], one panel per segment.

    Parameters
    ----------
    t : ndarray (N,)
        Time [s].
    commanded, delivered : ndarray (N, 3 * n_segments)
        Pressures [Pa], three bellows per segment.
    labels : sequence of str, optional
        One per column (default ``seg{i} bellow{j}``).
    limits : (p_min, p_max), optional
        Regulator range [Pa], drawn dotted.
    """
    t = np.asarray(t, float)
    U = np.atleast_2d(np.asarray(commanded, float))
    V = np.atleast_2d(np.asarray(delivered, float))
    nch = U.shape[1]
    nseg = max(1, (nch + 2) // 3)
    labels = list(labels) if labels is not None else [f"seg{c // 3 + 1} bellow{c % 3 + 1}" for c in range(nch)]
    fig, axs = plt.subplots(nseg, 1, figsize=(10, 2.4 * nseg + 0.6), sharex=True, squeeze=False)
    colors = plt.get_cmap("tab10")
    for c in range(nch):
        a = axs[min(c // 3, nseg - 1), 0]
        a.plot(t, U[:, c] / 1e3, "--", color=colors(c % 3), lw=0.8, label=f"{labels[c]} commanded")
        a.plot(t, V[:, c] / 1e3, "-", color=colors(c % 3), lw=1.0, label=f"{labels[c]} delivered")
    for s in range(nseg):
        a = axs[s, 0]
        if limits is not None:
            for b in limits:
                a.axhline(b / 1e3, color="gray", ls=":", lw=0.8)
        a.set_ylabel("p [kPa]")
        a.grid(True, lw=0.3)
        a.legend(fontsize=6, ncol=3, loc="upper right")
    axs[-1, 0].set_xlabel("t [s]")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path_png, dpi=dpi)


def plot_states(t: np.ndarray, desired: np.ndarray, simulated: np.ndarray,
                path_png: str | os.PathLike, *, estimated: np.ndarray | None = None,
                labels: Sequence[str] | None = None, title: str | None = None,
                dpi: int = 120) -> Path:
    """State variables over time: desired, simulated and (optionally) estimated.

    Parameters
    ----------
    t : ndarray (N,)
        Time [s].
    desired, simulated, estimated : ndarray (N, nq)
        States in SI (strain [-], curvatures [1/m]).
    labels : sequence of str, optional
        One per state (default ``q1 .. q{nq}``), e.g. ``eps1 [-]``.
    """
    t = np.asarray(t, float)
    Qd = np.atleast_2d(np.asarray(desired, float))
    Qs = np.atleast_2d(np.asarray(simulated, float))
    nq = Qs.shape[1]
    labels = list(labels) if labels is not None else [f"q{i + 1}" for i in range(nq)]
    ncol = 3 if nq % 3 == 0 else 2 if nq % 2 == 0 else 1
    nrow = int(np.ceil(nq / ncol))
    fig, axs = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 2.2 * nrow + 0.6), sharex=True,
                            squeeze=False)
    for i in range(nq):
        a = axs[i // ncol, i % ncol]
        a.plot(t, Qd[:, i], "k--", lw=1.0, label="desired")
        a.plot(t, Qs[:, i], color="tab:blue", lw=1.0, label="simulated")
        if estimated is not None:
            a.plot(t, np.atleast_2d(np.asarray(estimated, float))[:, i], color="tab:orange",
                   lw=0.7, alpha=0.8, label="estimated")
        a.set_ylabel(labels[i])
        a.grid(True, lw=0.3)
        if i == 0:
            a.legend(fontsize=7)
    for j in range(nq, nrow * ncol):
        axs[j // ncol, j % ncol].set_visible(False)
    for a in axs[-1]:
        a.set_xlabel("t [s]")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path_png, dpi=dpi)
