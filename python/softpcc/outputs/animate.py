"""An animation of a robot's backbone: frames drawn with matplotlib, written as GIF or MP4.

Knows no robot: the caller passes the backbone points of each frame
(:func:`softpcc.loop.replay.animate_run` computes them from a run's recorded
states with :mod:`softpcc.model.kinematics`).  GIF through Pillow (always
there, a matplotlib dependency); MP4 through ffmpeg where it is on ``PATH``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from softpcc.errors import SoftPCCError

__all__ = ["write_animation", "ffmpeg_available"]

_MM = 1e3
FRAME_DPI = 100
LEGEND_PT = 9


def ffmpeg_available() -> bool:
    """Whether ``ffmpeg`` is on ``PATH`` (needed for MP4)."""
    return shutil.which("ffmpeg") is not None


def _frame_figure(planar: bool):
    from matplotlib.figure import Figure

    # 100 dpi: 960 x 480 px (spatial), text of 9 pt = 12.5 px, readable in a browser or a slide
    fig = Figure(figsize=(6.4, 5.6) if planar else (9.6, 4.8), dpi=FRAME_DPI, layout="constrained")
    planes = [(0, 2)] if planar else [(0, 1), (0, 2)]
    axes = fig.subplots(1, len(planes), squeeze=False)[0]
    return fig, list(zip(axes, planes))


def write_animation(path: str | os.PathLike, times: np.ndarray, backbones: np.ndarray,
                    desired: np.ndarray, reached: np.ndarray, *, planar: bool = False,
                    fps: float = 15.0, title: str | None = None) -> Path:
    """Write an animation of the backbone over a run.

    Parameters
    ----------
    path : path-like
        ``*.gif`` or ``*.mp4`` (written atomically).
    times : ndarray (F,)
        Time of each frame [s].
    backbones : ndarray (F, K, 3)
        Backbone points of each frame [m], base to tip.
    desired, reached : ndarray (N, 3)
        The desired and the reached tip path over the whole run [m]; each
        frame draws both up to its time (the desired path also ahead, faint).
    planar : bool
        Draw the bending plane x-z only (else top view x-y and side view x-z).
    fps : float
        Frames per second.

    Returns
    -------
    Path
    """
    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in ("gif", "mp4"):
        raise SoftPCCError(f"{path}: animation format {fmt!r}: allowed gif, mp4")
    if fmt == "mp4" and not ffmpeg_available():
        raise SoftPCCError(f"{path}: MP4 needs ffmpeg on PATH (apt-get install ffmpeg); "
                           f"use --format gif")
    if not fps > 0:
        raise SoftPCCError(f"animation fps = {fps!r}: allowed > 0")
    B = np.asarray(backbones, float) * _MM
    D = np.asarray(desired, float).reshape(-1, 3) * _MM
    A = np.asarray(reached, float).reshape(-1, 3) * _MM
    times = np.asarray(times, float)
    if B.ndim != 3 or B.shape[0] != times.size or B.shape[0] < 1:
        raise SoftPCCError(f"animation: {B.shape[0] if B.ndim == 3 else 0} backbones for "
                           f"{times.size} frame times")
    images = _render(times, B, D, A, planar, title)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        if fmt == "gif":
            images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                           duration=int(round(1000 / fps)), loop=0, disposal=2)
        else:
            _write_mp4(images, tmp, fps)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _render(times, B, D, A, planar: bool, title: str | None) -> list:
    """One Pillow image per frame (the figure is drawn once, its artists updated)."""
    from PIL import Image

    from softpcc.outputs import progress

    fig, lines, head, t_path = frame_artists(times, B, D, A, planar, title)
    images = []
    bar = progress.Bar(f"drawing {len(times)} animation frames", len(times))
    for f, t in enumerate(times):
        upto = max(int(np.searchsorted(t_path, t, side="right")), 1)
        for a, b, des, rea, bb in lines:
            des.set_data(D[:upto, a], D[:upto, b])
            rea.set_data(A[:upto, a], A[:upto, b])
            bb.set_data(B[f, :, a], B[f, :, b])
        head.set_text(f"{title + ' — ' if title else ''}t = {t:5.2f} s")
        fig.canvas.draw()
        buf = np.asarray(fig.canvas.buffer_rgba())
        images.append(Image.fromarray(buf[:, :, :3].copy()))
        bar(f + 1)
    bar.close()
    return images


def frame_artists(times, B, D, A, planar: bool, title: str | None):
    """The animation's figure and the artists each frame updates.

    Returns ``(figure, [(a, b, desired so far, reached tip, backbone) per view],
    title text, the desired path's times)``.  The reached tip is drawn above
    the desired path (a good run keeps them on top of each other: the desired
    dashed and thin over a wide translucent reached line would hide it).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig, axes = _frame_figure(planar)
    FigureCanvasAgg(fig)
    pts = np.vstack([B.reshape(-1, 3), D, A, np.zeros((1, 3))])
    n_path = D.shape[0]
    t_path = np.linspace(times[0], times[-1], n_path) if n_path > 1 else times[:1]
    lines = []
    for ax, (a, b) in axes:
        lo, hi = pts[:, [a, b]].min(axis=0), pts[:, [a, b]].max(axis=0)
        c, r = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1.0) * 1.08
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
        ax.set_aspect("equal")
        ax.grid(True, lw=0.3)
        ax.set_xlabel(f"{'xyz'[a]} [mm]")
        ax.set_ylabel(f"{'xyz'[b]} [mm]")
        ax.set_title("bending plane (x–z)" if planar else
                     ("top view (x–y)" if b == 1 else "side view (x–z)"))
        ax.plot(D[:, a], D[:, b], color="0.75", ls="--", lw=0.8, label="desired path", zorder=1)
        des, = ax.plot([], [], "k--", lw=1.0, label="desired (so far)", zorder=2)
        rea, = ax.plot([], [], color="tab:red", lw=1.6, label="reached tip", zorder=3)
        bb, = ax.plot([], [], "-o", color="tab:blue", lw=3.0, ms=2.5, label="backbone", zorder=4)
        ax.plot([0], [0], "ks", ms=6)
        lines.append((a, b, des, rea, bb))
    h, lab = axes[0][0].get_legend_handles_labels()
    fig.legend(h, lab, loc="outside lower center", ncol=len(h), fontsize=LEGEND_PT, frameon=False)
    head = fig.suptitle("")
    return fig, lines, head, t_path


def _write_mp4(images: list, out: Path, fps: float) -> None:
    """Frames through ffmpeg (H.264, yuv420p: plays everywhere)."""
    with tempfile.TemporaryDirectory(prefix="softpcc_anim_") as d:
        for i, im in enumerate(images):
            im.save(Path(d) / f"f{i:05d}.png")
        w, h = images[0].size
        cmd = ["ffmpeg", "-loglevel", "error", "-y", "-framerate", f"{fps:g}",
               "-i", str(Path(d) / "f%05d.png"), "-vf", f"scale={w - w % 2}:{h - h % 2}",
               "-pix_fmt", "yuv420p", "-f", "mp4", str(out)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            first = (proc.stderr.strip().splitlines() or ["?"])[0]
            raise SoftPCCError(f"ffmpeg failed writing {out.name}: {first}")
