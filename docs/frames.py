"""Draw docs/figures/frames.png: the frame conventions, from the model's own equations.

Run: ``PYTHONPATH=python python docs/frames.py``.  Where each bellow sits is read
from the pressure map ``H`` (:meth:`softpcc.model.dynamics.Dynamics.input_matrix`:
column ``j`` is ``A L0 (1, -r_b cos psi_j, -r_b sin psi_j)``), the bent shapes are
static equilibria (:meth:`~softpcc.model.dynamics.Dynamics.equilibrium`) drawn by
the kinematics (:func:`softpcc.model.kinematics.kinematics`).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from softpcc.model import dynamics as dyn_mod  # noqa: E402
from softpcc.model.kinematics import kinematics  # noqa: E402
from softpcc.outputs.results import save_figure  # noqa: E402
from softpcc.scenario import load_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
COLORS = ("tab:red", "tab:green", "tab:blue")


def bellow_positions(robot):
    """(3, 2) bellow axes on segment 1's cross-section [m], in its base frame, from H."""
    H = dyn_mod.dynamics(robot).input_matrix()
    return np.stack([-H[1, :3] / H[0, :3], -H[2, :3] / H[0, :3]], axis=1)


def shape(robot, u):
    """World backbone points (K, 3) of the static equilibrium under pressures ``u`` [Pa]."""
    dyn = dyn_mod.dynamics(robot)
    q = dyn.equilibrium(np.asarray(u, float))
    L0 = np.repeat([s.L0 for s in robot.segments], robot.n_ik)
    return kinematics(robot).points(q[:dyn.n] * L0)


def _section(ax, robot):
    B = bellow_positions(robot) * 1e3
    r = robot.segments[0].radius * 1e3 if hasattr(robot.segments[0], "radius") else 1.2 * np.abs(B).max()
    ax.add_patch(plt.Circle((0, 0), max(r, 1.25 * np.abs(B).max()), fill=False, lw=1.0, color="0.4"))
    for j, (x, y) in enumerate(B):
        ax.add_patch(plt.Circle((x, y), 0.18 * np.abs(B).max(), color=COLORS[j], alpha=0.8))
        ang = np.degrees(np.arctan2(y, x)) + 0.0  # no "-0"
        ang = 0.0 if abs(ang) < 1e-9 else ang
        ax.annotate(f"bellow {j + 1}\nseg1.p{j + 1}\n({ang:+.0f} deg)", (x, y), xytext=(1.9 * x, 1.9 * y),
                    ha="center", va="center", fontsize=7.5)
    R = 1.3 * np.abs(B).max()
    ax.annotate("", (R, 0), (0, 0), arrowprops=dict(arrowstyle="->", lw=1.2))
    ax.annotate("", (0, R), (0, 0), arrowprops=dict(arrowstyle="->", lw=1.2))
    ax.text(R * 1.05, -0.12 * R, "X", fontsize=9)
    ax.text(-0.15 * R, R * 1.02, "Y", fontsize=9)
    ax.plot(0, 0, "k+", ms=8)
    ax.set_aspect("equal")
    lim = 2.5 * np.abs(B).max()
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_xlabel("X in the segment's base frame [mm]")
    ax.set_ylabel("Y [mm]")
    ax.set_title("cross-section, seen from the tip\n(Z towards the viewer)", fontsize=9)


def _top(ax, up, down):
    """World X-Y: where the tip goes when each bellow alone is pressurised."""
    for robot, mk, name in ((up, "o", "upright"), (down, "s", "hanging")):
        p = 0.5 * robot.p_max
        for j in range(3):
            u = np.zeros(3 * robot.n_segments)
            u[j] = p
            tip = shape(robot, u)[-1] * 1e3
            ax.annotate("", tip[:2], (0, 0), arrowprops=dict(arrowstyle="->", color=COLORS[j],
                                                             lw=1.0, ls="-" if name == "upright" else ":"))
            ax.plot(*tip[:2], mk, color=COLORS[j], mfc=COLORS[j] if name == "upright" else "none", ms=7,
                    label=f"{name}, seg1.p{j + 1} = {p / 1e3:g} kPa")
    ax.plot(0, 0, "k+", ms=9)
    ax.set_aspect("equal")
    ax.set_xlabel("world X [mm]")
    ax.set_ylabel("world Y [mm]")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=6.5, loc="lower left", ncol=1)
    ax.set_title("tip seen from above (world frame):\none bellow pressurised bends away from it", fontsize=9)
    lim = 1.25 * ax.get_xlim()[1]
    ax.set_xlim(-lim * 1.6, lim * 1.6)
    ax.set_ylim(-lim * 1.6, lim * 1.6)


def _side(ax, up, down):
    """World X-Z: the upright and the hanging robot, at rest and with bellow 1 pressurised."""
    for robot, name in ((up, "upright (base = \"up\")"), (down, "hanging (base = \"down\")")):
        p = 0.5 * robot.p_max
        rest = shape(robot, np.zeros(3 * robot.n_segments)) * 1e3
        u = np.zeros(3 * robot.n_segments)
        u[0] = p
        P = shape(robot, u) * 1e3
        ax.plot(rest[:, 0], rest[:, 2], "k--", lw=0.8)
        ax.plot(P[:, 0], P[:, 2], color=COLORS[0], lw=2.0)
        ax.plot(P[-1, 0], P[-1, 2], "o", color=COLORS[0], ms=4)
        ax.annotate(f"{name}\nseg1.p1 = {p / 1e3:g} kPa", (P[-1, 0], P[-1, 2]), xytext=(8, 0),
                    textcoords="offset points", fontsize=7.5, va="center")
    ax.plot(0, 0, "ks", ms=7)
    ax.annotate("base = world origin", (0, 0), xytext=(8, -3), textcoords="offset points", fontsize=7.5)
    ax.set_aspect("equal")
    ax.set_xlabel("world X [mm]")
    ax.set_ylabel("world Z [mm] (gravity along -Z)")
    ax.grid(True, lw=0.3)
    ax.set_xlim(-110, 80)
    ax.set_title("side view: x, y, z and cam.seg<i>.end.* are world\ncoordinates [m] (dashed: at rest)",
                 fontsize=9)


def main(out=ROOT / "docs" / "figures" / "frames.png"):
    up = load_scenario(ROOT / "scenarios" / "e1_circle.toml").robot()
    down = load_scenario(ROOT / "scenarios" / "e3_spiral_hanging.toml").robot()
    fig, axs = plt.subplots(1, 3, figsize=(14, 4.8))
    _section(axs[0], up)
    _top(axs[1], up, down)
    _side(axs[2], up, down)
    fig.tight_layout()
    save_figure(fig, out)
    return out


if __name__ == "__main__":
    print(main())
