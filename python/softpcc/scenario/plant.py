"""The plant a closed loop meets: ``[plant]``'s factors and its seeded draw, as numbers.

:func:`plant_factors` turns a :class:`~softpcc.scenario.schema.PlantSpec`
into the factors (actual / nominal) on every segment parameter and on the
regulators.  The draw of ``[plant.uncertainty]`` is reproducible: the same
seed gives the same factors whatever else the scenario says, because every
group's variates are always drawn, in the fixed order of
:data:`~softpcc.scenario.schema.UNCERTAINTY_GROUPS` (a zero spread only
multiplies them by zero), so changing one group's spread leaves the others'
draws alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from softpcc.scenario.schema import UNCERTAINTY_GROUPS, PlantSpec

__all__ = ["PlantFactors", "plant_factors", "REGULATOR_GROUPS"]

REGULATOR_GROUPS = ("delay", "lag", "gain")
"""Uncertainty groups drawn once for the robot's regulators (the others per segment)."""


@dataclass(frozen=True)
class PlantFactors:
    """Factors actual / nominal of one plant.

    Attributes
    ----------
    segments : tuple of dict
        Per segment, parameter name (``mass``, ``a4`` …) -> factor: the
        ``[plant.scale]`` factor times the drawn one; names at 1 are left out.
    delay_offset : float
        Added to the nominal regulator delay before ``delay_factor`` [s].
    delay_factor, lag_factor, gain : float
        Regulator delay and lag factors and the delivered/commanded pressure gain.
    draw : dict
        The drawn factors alone: group -> list (one per segment) or float.
    """

    segments: tuple[dict, ...]
    delay_offset: float
    delay_factor: float
    lag_factor: float
    gain: float
    draw: dict

    def regulator(self, delay: float, tau: float) -> tuple[float, float]:
        """The actual regulator ``(delay, tau)`` [s] from the nominal ones."""
        return (delay + self.delay_offset) * self.delay_factor, tau * self.lag_factor


def _variates(rng: np.random.Generator, distribution: str, size: int) -> np.ndarray:
    if distribution == "uniform":
        return rng.uniform(-1.0, 1.0, size)
    return rng.standard_normal(size)


def plant_factors(spec: PlantSpec, n_segments: int) -> PlantFactors:
    """The factors of ``[plant.scale]``, ``[plant.regulator]`` and the ``[plant.uncertainty]`` draw.

    Parameters
    ----------
    spec : PlantSpec
    n_segments : int

    Returns
    -------
    PlantFactors
        Deterministic in ``spec`` (the draw uses ``numpy.random.default_rng(seed)``).
    """
    unc = spec.uncertainty
    spreads = dict(unc.spreads)
    rng = np.random.default_rng(unc.seed)
    draw: dict = {}
    for group in UNCERTAINTY_GROUPS:
        size = 1 if group in REGULATOR_GROUPS else n_segments
        f = 1.0 + spreads.get(group, 0.0) * _variates(rng, unc.distribution, size)
        draw[group] = float(f[0]) if group in REGULATOR_GROUPS else [float(x) for x in f]
    segs = []
    for i in range(n_segments):
        fac = dict(spec.scale[i]) if i < len(spec.scale) else {}
        for group, names in UNCERTAINTY_GROUPS.items():
            if group in REGULATOR_GROUPS:
                continue
            for name in names:
                fac[name] = fac.get(name, 1.0) * draw[group][i]
        segs.append({k: v for k, v in sorted(fac.items()) if v != 1.0})
    return PlantFactors(segments=tuple(segs), delay_offset=spec.delay_offset,
                        delay_factor=draw["delay"], lag_factor=spec.lag_scale * draw["lag"],
                        gain=spec.gain * draw["gain"], draw=draw)


ROBOT_NE_MODEL = {
    "plant.model": "sections", "plant.sections": 5,
    "plant.uncertainty.seed": 1, "plant.uncertainty.distribution": "uniform",
    "plant.uncertainty.all": 0.2, "plant.uncertainty.length": 0.0,
    "plant.uncertainty.delay": 0.0, "plant.uncertainty.lag": 0.0, "plant.uncertainty.gain": 0.0,
    "plant.regulator.delay_offset": 0.02,
}
"""README's "robot != model" plant as scenario overrides: the sections plant (n = 5), a seeded
+-20 % uniform draw of every segment's mass, stiffness, damping and bellows, and regulators
20 ms slower than the controller assumes."""
