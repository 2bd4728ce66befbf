"""What is known of an identified model: its covariance, and the plants it allows.

Used by the learning design (:func:`softpcc.design.learn.design_learning`)
and the gain tuning (:func:`softpcc.design.tuning.tune.tune_scenario`) as
their mismatch set when the controller's model was identified
(``softpcc identify``'s ``identify.json``): an identified model is uncertain
by its standard errors, not by the +-20 % of a model nobody measured.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softpcc.errors import SoftPCCError
from softpcc.model import dynamics as dyn_mod

__all__ = ["ModelUncertainty", "uncertainty_from_identification", "covariance_draws",
           "draw_overrides"]


@dataclass(frozen=True)
class ModelUncertainty:
    """What is known of the controller's model: an identification's covariance.

    ``names`` are parameter names (``seg<i>.<name>``, :func:`softpcc.model.dynamics.param_vars`),
    ``cov`` their covariance (absolute units), ``delay_se`` the standard error
    of the regulators' delay [s]; the mismatch set is the ends of the
    principal axes of the ``sigmas``-sigma ellipsoid (:func:`design_learning`).
    """

    names: tuple
    cov: np.ndarray
    delay_se: float = 0.0
    sigmas: float = 3.0
    prior: float = 0.2
    """Largest relative step along an axis: the spread known before the identification."""
    source: str = ""


def uncertainty_from_identification(summary, sigmas: float = 3.0) -> ModelUncertainty:
    """The :class:`ModelUncertainty` of an ``identify.json`` (a path or its dict).

    Statics and damping come from separate fits: their covariances are
    independent blocks.
    """
    import json

    src = ""
    if not isinstance(summary, dict):
        src = str(summary)
        try:
            summary = json.loads(Path(summary).read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            raise SoftPCCError(f"{summary}: not an identify.json ({e})") from None
    names, blocks = [], []
    for key in ("statics", "damping"):
        est = summary.get(key)
        if not est:
            continue
        cov = est.get("covariance")
        if cov is None:
            raise SoftPCCError(f"{src or 'identification'}: [{key}] has no covariance "
                               "(identified by an older softpcc: identify again)")
        names += list(est["parameters"])
        blocks.append(np.asarray(cov, float))
    if not names:
        raise SoftPCCError(f"{src or 'identification'}: no estimated parameters")
    cov = np.zeros((len(names), len(names)))
    o = 0
    for b in blocks:
        cov[o:o + len(b), o:o + len(b)] = b
        o += len(b)
    reg = summary.get("regulator") or {}
    dse = float(reg.get("parameters", {}).get("delay", {}).get("se", 0.0)) if reg else 0.0
    return ModelUncertainty(tuple(names), cov, delay_se=dse, sigmas=float(sigmas), source=src)


def covariance_draws(robot, unc: ModelUncertainty) -> list[tuple[str, np.ndarray]]:
    """``(label, p)``: the model's parameters moved to both ends of each principal axis.

    The axes are those of the relative covariance (parameters of different
    units made comparable: ``C_ij / (p_i p_j)``), and the ends are taken
    multiplicatively, ``p exp(+-sigmas sqrt(lambda) v)``: a relative standard
    error means a factor, and a factor keeps a stiffness or an area positive.
    """
    p0 = dyn_mod.param_values(robot)
    idx = [dyn_mod.param_index(robot, nm) for nm in unc.names]
    s = np.abs(p0[idx])
    C = unc.cov / s[:, None] / s[None, :]
    lam, V = np.linalg.eigh(0.5 * (C + C.T))
    out = []
    for a, k in enumerate(np.argsort(-lam), 1):
        if not lam[k] > 0:
            continue
        # an axis the data hardly bound is bounded by what was known before them
        step = min(unc.sigmas * math.sqrt(lam[k]), math.log1p(unc.prior)) * V[:, k]
        for sgn in (1, -1):
            p = p0.copy()
            p[idx] *= np.exp(sgn * step)
            out.append((f"{'+-'[sgn < 0]}{unc.sigmas:g} sigma axis {a}", p))
    return out


def draw_overrides(robot, unc: ModelUncertainty) -> list[tuple[str, dict]]:
    """:func:`covariance_draws` as plant-FMU overrides ``{"seg<i>.<name>": value}``."""
    out = []
    for lab, p in covariance_draws(robot, unc):
        out.append((lab, {nm: float(p[dyn_mod.param_index(robot, nm)]) for nm in unc.names}))
    return out
