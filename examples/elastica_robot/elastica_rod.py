"""A soft pneumatic segment as a PyElastica Cosserat rod, packaged as an FMI 3.0 co-simulation FMU.

This is the "robot no one here wrote" of softpcc's issue 22: a model of one
segment that shares no equation with softpcc's PCC plant.  The rod is
PyElastica's (discrete Cosserat rod, linear elastic, position-Verlet
integrator); the three bellows are *distributed actuation*: their pressures
set the rod's rest strain and rest curvature along the whole segment,

    rest_sigma_3 = A_b (p1 + p2 + p3) / EA                       (extension)
    rest_kappa   = A_b r_b sum_j p_j (sin psi_j, -cos psi_j) / EI  (bending, d1 and d2)

(the rest curvature scaled by n / (n - 1) on the rod's n elements: see ``_build``).
The bellows are viscoelastic: the rest curvature and extension the pressures set
are reached through first-order lags (``lag_bending``, ``lag_axial`` [s]; a
standard-linear-solid bellows wall), so that the segment's response to pressure
is that of an overdamped bending mode, while the rod itself is only lightly
damped (``damping``, a uniform rate on every velocity): a heavy damping on the
rod's velocities would act as a drag that bends the moving rod out of shape.

with bellow ``j`` at angle ``psi_j = -(j - 1) 120 deg`` on the cross-section
(bellow 1 on the material d1 = base +X side), ``A_b`` the bellow area and
``r_b`` the bellows' offset from the backbone: the moment of the bellows'
axial forces ``A_b p_j d3`` about the backbone, divided by the bending
stiffness.  Pressurising bellow 1 bends the segment towards -X.

The FMU's variables are named as softpcc's plant's signals
(``fmus/VARIABLES.md``): inputs ``seg1.p1 .. seg1.p3`` [Pa] (the delivered
pressures), outputs ``tip.x|y|z`` [m], ``tip.R11 .. tip.R33`` (world from
tip: the last element's frame),
``tip.wx|wy|wz`` [rad/s] (world frame) and ``seg1.end.x|y|z`` [m] (the camera's
marker, the last node).  It has no PCC states (``q.*``): a loop around it runs
from its sensors.

The parameters (``rod.json`` in the FMU's resources, written by
``build.py``; each one also an FMU parameter that may be set before
initialisation) are the rod's own: see ``README.md`` beside this file.  The
rod starts straight from its base and settles, heavily damped, to rest under
gravity and the pressures set at initialisation; the first ``doStep`` then
starts from that rest.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from pythonfmu3 import Fmi3Causality, Fmi3Slave, Fmi3Variability, Float64
from pythonfmu3.unit import Unit

PARAMETERS = (
    # name, unit, description
    ("L0", "m", "rest length of the segment"),
    ("mass", "kg", "mass of the segment (uniform over its length)"),
    ("radius", "m", "radius of the rod's solid disc cross-section (its rotational inertia)"),
    ("EA", "N", "axial stiffness"),
    ("EI", "N.m2", "bending stiffness (both axes)"),
    ("GA", "N", "shear stiffness (both axes)"),
    ("GJ", "N.m2", "torsional stiffness"),
    ("bellow_area", "m2", "effective area of one bellow"),
    ("bellow_offset", "m", "distance of the bellow axes from the backbone"),
    ("damping", "1/s", "uniform linear damping rate of every node's and element's velocity"),
    ("lag_bending", "s", "time constant of the bellows' rest curvature following the pressures"),
    ("lag_axial", "s", "time constant of the bellows' rest extension following the pressures"),
    ("gravity", "m/s2", "gravity magnitude along world -Z"),
    ("elements", "1", "number of rod elements"),
    ("dt_max", "s", "largest time step of the rod's integrator (each doStep takes equal steps)"),
    ("settle_time", "s", "time the rod settles (damping settle_damping) during initialisation"),
    ("settle_damping", "1/s", "damping rate while settling"),
)
"""The rod's parameters: ``seg1.<name>`` for segment quantities, the rest global."""

GLOBAL = ("damping", "gravity", "elements", "dt_max", "settle_time", "settle_damping",
          "lag_bending", "lag_axial")

UNITS = {"m": dict(m=1), "kg": dict(kg=1), "N": dict(kg=1, m=1, s=-2),
         "N.m2": dict(kg=1, m=3, s=-2), "m2": dict(m=2), "1/s": dict(s=-1),
         "m/s2": dict(m=1, s=-2), "s": dict(s=1), "Pa": dict(kg=1, m=-1, s=-2),
         "rad/s": dict(rad=1, s=-1)}


def _parameter_name(name: str) -> str:
    return name if name in GLOBAL else f"seg1.{name}"


class ElasticaRod(Fmi3Slave):
    """One pneumatic segment as a PyElastica Cosserat rod (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.author = "softpcc examples (issue 22)"
        self.description = ("PyElastica Cosserat rod segment, bellows as distributed actuation "
                            "(pressure -> rest strain and rest curvature)")
        cfg = json.loads((Path(self.resources) / "rod.json").read_text())
        self.base_direction = np.asarray(cfg["base_direction"], float)
        self.base_normal = np.asarray(cfg["base_normal"], float)
        self.par = {name: float(cfg["parameters"][name]) for name, _u, _d in PARAMETERS}
        self.p = np.zeros(3)
        self.out = {}
        self.register_units([Unit(u, **dims) for u, dims in UNITS.items()])
        self._register()
        self._sim = None
        self._clock = 0.0  # the FMU's time (the rod's own clock restarts after settling)
        self._outputs_at_rest()

    # --- the interface ---------------------------------------------------
    def _register(self) -> None:
        self.register_variable(Float64(
            "time", unit="s", description="Simulation time [s]",
            causality=Fmi3Causality.independent, variability=Fmi3Variability.continuous,
            getter=lambda: float(self._clock)), nested=False)
        for name, unit, desc in PARAMETERS:
            self.register_variable(Float64(
                _parameter_name(name), start=self.par[name], unit=None if unit == "1" else unit,
                description=desc, causality=Fmi3Causality.parameter,
                variability=Fmi3Variability.fixed,
                getter=lambda n=name: self.par[n], setter=lambda v, n=name: self._set_par(n, v)),
                nested=False)
        for j in range(3):
            self.register_variable(Float64(
                f"seg1.p{j + 1}", start=0.0, unit="Pa",
                description=f"Gauge pressure of bellow {j + 1} of segment 1 [Pa] (from the regulator)",
                causality=Fmi3Causality.input, variability=Fmi3Variability.continuous,
                getter=lambda j=j: float(self.p[j]), setter=lambda v, j=j: self._set_p(j, v)),
                nested=False)
        outputs = [(f"tip.{c}", "m", f"Tip position, world {c} [m] (the rod's last node)")
                   for c in "xyz"]
        outputs += [(f"tip.R{i}{j}", "1", f"Tip rotation matrix (world from tip), entry ({i},{j})")
                    for i in (1, 2, 3) for j in (1, 2, 3)]
        outputs += [(f"tip.w{c}", "rad/s", f"Tip angular velocity, world {c} [rad/s]") for c in "xyz"]
        outputs += [(f"seg1.end.{c}", "m", f"End of segment 1, world {c} [m] (camera marker)")
                    for c in "xyz"]
        for name, unit, desc in outputs:
            self.register_variable(Float64(
                name, unit=None if unit == "1" else unit, description=desc,
                causality=Fmi3Causality.output, variability=Fmi3Variability.continuous,
                getter=lambda n=name: self.out[n]), nested=False)

    def _set_par(self, name: str, value: float) -> None:
        if self._sim is not None:
            raise RuntimeError(f"parameter {_parameter_name(name)} is fixed after initialisation")
        self.par[name] = float(value)

    def _set_p(self, j: int, value: float) -> None:
        self.p[j] = float(value)

    # --- the rod ---------------------------------------------------------
    def _build(self) -> None:
        import elastica as ea

        P = self.par
        n_el = int(round(P["elements"]))
        if n_el < 2 or not all(P[k] > 0 for k in ("L0", "mass", "radius", "EA", "EI", "GA", "GJ")):
            raise ValueError("rod parameters: elements >= 2 and positive L0, mass, radius, "
                             "EA, EI, GA, GJ needed")

        class Sim(ea.BaseSystemCollection, ea.Constraints, ea.Forcing, ea.Damping):
            pass

        density = P["mass"] / P["L0"] / (math.pi * P["radius"] ** 2)
        rod = ea.CosseratRod.straight_rod(n_el, np.zeros(3), self.base_direction, self.base_normal,
                                          P["L0"], P["radius"], density, youngs_modulus=1.0,
                                          shear_modulus=1.0)
        # the stiffness matrices directly: a bellows segment's axial, bending and
        # shear stiffness do not follow from one modulus and a solid section
        rod.bend_matrix[0, 0, :] = P["EI"]
        rod.bend_matrix[1, 1, :] = P["EI"]
        rod.bend_matrix[2, 2, :] = P["GJ"]
        rod.shear_matrix[0, 0, :] = P["GA"]
        rod.shear_matrix[1, 1, :] = P["GA"]
        rod.shear_matrix[2, 2, :] = P["EA"]
        sim = Sim()
        sim.append(rod)
        sim.constrain(rod).using(ea.OneEndFixedBC, constrained_position_idx=(0,),
                                 constrained_director_idx=(0,))
        if P["gravity"]:
            sim.add_forcing_to(rod).using(ea.GravityForces,
                                          acc_gravity=np.array([0.0, 0.0, -P["gravity"]]))
        self._damper = {"rate": P["settle_damping"]}
        sim.dampen(rod).using(_damper_class(ea), self._damper)
        sim.finalize()
        self._rod, self._sim = rod, sim
        self._stepper = ea.PositionVerlet()
        self._time = np.float64(0.0)
        self._ell = P["L0"] / n_el
        psi = -np.arange(3) * 2.0 * math.pi / 3.0
        # pressures -> (rest curvature d1, d2; rest extension), one matrix.  The
        # rod's curvature lives on its n - 1 interior Voronoi domains (the clamp
        # holds the first element's frame): scaled by n / (n - 1), the rest
        # curvature turns the last element by the bellows' whole angle kappa_0 L0
        ab, rb = P["bellow_area"], P["bellow_offset"]
        k = ab * rb / P["EI"] * n_el / (n_el - 1)
        self._act = np.array([k * np.sin(psi), -k * np.cos(psi), np.full(3, ab / P["EA"])])
        self._rest = np.zeros(3)  # the lagged rest curvature (d1, d2) and extension
        self._lags = np.maximum(np.array([P["lag_bending"], P["lag_bending"], P["lag_axial"]]),
                                1e-12)

    def _advance(self, duration: float, lagged: bool = True) -> None:
        """Integrate the rod over ``duration`` in equal steps no longer than ``dt_max``.

        The rest curvature and extension (``self._rest``) follow the pressures'
        targets through their lags, exactly for the pressures held over the
        step (``lagged`` false: set to the targets at once, as when settling).
        """
        if duration <= 0.0:
            return
        target = self._act @ self.p
        n = max(1, int(math.ceil(duration / self.par["dt_max"] - 1e-9)))
        dt = np.float64(duration / n)
        self._damper["dt"] = float(dt)
        decay = np.exp(-float(dt) / self._lags) if lagged else np.zeros(3)
        rest, rod = self._rest, self._rod
        step, sim, t = self._stepper.step, self._sim, self._time
        for _ in range(n):
            rest[:] = target + (rest - target) * decay
            rod.rest_kappa[0, :] = rest[0]
            rod.rest_kappa[1, :] = rest[1]
            rod.rest_sigma[2, :] = rest[2]
            t = step(sim, t, dt)
        self._time = t

    def _outputs_at_rest(self) -> None:
        """The straight rod's outputs (before initialisation)."""
        L0 = self.par["L0"]
        tip = self.base_direction * L0
        d3, d1 = self.base_direction, self.base_normal
        R = np.stack([d1, np.cross(d3, d1), d3], axis=1)
        self._write_outputs(tip, R, np.zeros(3))

    def _write_outputs(self, tip, R, w) -> None:
        o = self.out
        for c, v in zip("xyz", tip):
            o[f"tip.{c}"] = float(v)
            o[f"seg1.end.{c}"] = float(v)
        for i in range(3):
            for j in range(3):
                o[f"tip.R{i + 1}{j + 1}"] = float(R[i, j])
        for c, v in zip("xyz", w):
            o[f"tip.w{c}"] = float(v)

    def _read_outputs(self) -> None:
        rod = self._rod
        Q = rod.director_collection  # rows d1, d2, d3 of each element (material from world)
        R_tip = Q[:, :, -1].T  # world from the last element's frame
        w = R_tip @ rod.omega_collection[:, -1]  # material -> world
        if not (np.isfinite(R_tip).all() and np.isfinite(rod.position_collection[:, -1]).all()):
            raise FloatingPointError("the rod diverged (non-finite state)")
        self._write_outputs(rod.position_collection[:, -1], R_tip, w)

    # --- FMI ---------------------------------------------------------------
    def exit_initialization_mode(self):
        self._build()
        self._advance(self.par["settle_time"], lagged=False)
        self._damper["rate"] = self.par["damping"]
        self._time = np.float64(0.0)
        self._read_outputs()

    def do_step(self, current_time: float, step_size: float) -> bool:
        try:
            self._advance(step_size)
            self._read_outputs()
            self._clock = current_time + step_size
        except (FloatingPointError, ValueError) as exc:
            self.log(f"doStep at t = {current_time:g} s failed: {exc}")
            return False
        return True


def _damper_class(ea):
    """A uniform linear damper whose rate can change during the run (settling, then the rod's).

    Velocities decay as ``exp(-rate t)``, exactly over each step (as
    PyElastica's ``AnalyticalLinearDamper``, whose rate is fixed at creation).
    """

    class RateDamper(ea.DamperBase):
        def __init__(self, holder, **kwargs):
            super().__init__(**kwargs)
            self.holder = holder  # {"rate": 1/s, "dt": s}, set by ElasticaRod

        def dampen_rates(self, system, time):
            # called once per position-Verlet step (after its dynamic step)
            f = math.exp(-self.holder["rate"] * self.holder.get("dt", 0.0))
            system.velocity_collection[:] *= f
            system.omega_collection[:] *= f

    return RateDamper
