"""Least squares for identification: Levenberg-Marquardt, standard errors, identifiability.

:func:`gauss_newton` solves ``min |r(x)|^2`` from exact Jacobians and returns an
:class:`Estimate`: the values, their standard errors ``sqrt(diag(s^2 (J^T
J)^-1))`` (``s^2 = |r|^2 / (m - p)``) and covariance (with residual groups
also covering the model's misfit: :func:`misfit_covariance`), and the directions
the data cannot identify (singular values of ``J`` with each column scaled by
its parameter's value below :data:`RANK_TOL` of the largest; they are held at
their start values by a truncated SVD step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from softpcc.errors import SoftPCCError

RANK_TOL = 1e-7
"""Relative singular value below which a direction counts as not identifiable."""


@dataclass
class Estimate:
    """One least-squares fit.

    Attributes
    ----------
    names : list of str
    values, start, se : (p,) estimates, start values, standard errors
    rms_residual : float
        RMS of the residuals (their unit: ``residual_unit``).
    residual_unit : str
    singular_values : (p,) of the Jacobian with columns scaled by the values
    not_identifiable : list of dict
        Per unidentifiable direction: its relative singular value and the
        parameters that dominate it (loadings).
    iterations : int
    residuals : (m,) at the optimum
    cov : (p, p) covariance of the estimates (absolute units; the square of ``se``
        on its diagonal), ``s^2 (J^T J)^-1`` on the identifiable part
    """

    names: list
    values: np.ndarray
    start: np.ndarray
    se: np.ndarray
    rms_residual: float
    residual_unit: str
    singular_values: np.ndarray
    not_identifiable: list
    iterations: int
    residuals: np.ndarray = field(repr=False, default=None)
    _weak: dict = field(repr=False, default_factory=dict)
    cov: np.ndarray = field(repr=False, default=None)
    cov_noise: np.ndarray = field(repr=False, default=None)
    """``s^2 (J^T J)^-1`` alone (independent residuals); ``cov`` covers the misfit too
    where the fit was given groups (:func:`misfit_covariance`)."""
    _weak_sv: float | None = field(repr=False, default=None)

    def to_dict(self) -> dict:
        return {
            "parameters": {nm: {"value": float(v), "se": float(s), "start": float(s0),
                                "relative_se": float(s / abs(v)) if v else math.inf}
                           for nm, v, s, s0 in zip(self.names, self.values, self.se, self.start)},
            "rms_residual": self.rms_residual, "residual_unit": self.residual_unit,
            "singular_values_scaled": [float(x) for x in self.singular_values],
            "condition_number": float(self.singular_values[0] / max(self.singular_values[-1], 1e-300)),
            "not_identifiable": self.not_identifiable,
            "weakest_direction": self.weakest_direction(), "iterations": self.iterations,
            "covariance": None if self.cov is None else np.asarray(self.cov, float).tolist(),
            "covariance_kind": ("noise and misfit (grouped jackknife, the larger per direction)"
                                if self.cov_noise is not None and self.cov is not self.cov_noise
                                else "noise: s^2 (J^T J)^-1"),
            "se_noise_only": None if self.cov_noise is None else
            [float(x) for x in np.sqrt(np.maximum(np.diag(self.cov_noise), 0.0))],
        }

    def weakest_direction(self) -> dict:
        """The least determined combination of (relative) parameters: its singular value and loadings."""
        if self.residuals is None or not len(self.names):
            return {}
        sv = self.singular_values[-1] if self._weak_sv is None else self._weak_sv
        return {"relative_singular_value": float(sv), "direction": self._weak}


def profiled_weakest(cov: np.ndarray, scale: np.ndarray, k: int, names: list,
                     singular_values: np.ndarray) -> tuple[dict, float]:
    """The weakest direction of the first ``k`` parameters with the others (nuisance) profiled out.

    A fit that estimates nuisance variables beside the parameters (the damping's
    multiple-shooting nodes) has its full Jacobian's weakest direction among
    them; what matters is the parameters' own.  Their marginal covariance
    (the ``k x k`` block of ``cov``) is ``s^2`` times the inverse of the Schur
    complement of the nuisance block in ``J^T J``: the Gram matrix of the
    parameters' Jacobian with the nuisance projected out.  So, in the relative
    scale ``scale``, that Jacobian's smallest singular value is
    ``s / sqrt(lambda_max)`` of the block, and the full Jacobian's largest
    ``s / sqrt(lambda_min)`` of the whole (its smallest non-zero eigenvalue):
    their ratio needs no ``s``.

    Parameters
    ----------
    cov : (p, p) covariance of a fit (absolute units), :attr:`Estimate.cov`
    scale : (p,) the fit's relative scale (``gauss_newton``'s ``scale``)
    k : int
    names : list of the ``k`` parameters' names
    singular_values : (p,) the fit's relative singular values (for its rank)

    Returns
    -------
    direction : dict
        Parameter name -> loading (|loading| > 0.05, largest first, sign so
        that the largest is positive).
    relative_singular_value : float
        That singular value over the full Jacobian's largest.
    """
    S = np.where(np.abs(scale) > 0, np.abs(scale), 1.0)
    C = np.asarray(cov, float) / np.outer(S, S)
    rank = int(np.sum(np.asarray(singular_values) > RANK_TOL * singular_values[0]))
    lam_full = np.sort(np.linalg.eigvalsh(C))[len(C) - rank]  # the largest singular value's
    lam, V = np.linalg.eigh(C[:k, :k])
    v = V[:, -1] * np.sign(V[np.argmax(np.abs(V[:, -1])), -1])
    sv = math.sqrt(lam_full / lam[-1]) if lam[-1] > 0 else 0.0
    return {names[j]: round(float(v[j]), 4) for j in np.argsort(-np.abs(v)) if abs(v[j]) > 0.05}, sv


def gauss_newton(fun, x0: np.ndarray, names: list, unit: str, max_iter: int = 40,
                 tol: float = 1e-10, scale: np.ndarray | None = None,
                 groups: np.ndarray | None = None, what: str | None = None) -> Estimate:
    """Levenberg-Marquardt on ``fun(x) -> (r, J)``; standard errors and identifiability at the end.

    Steps are taken in relative parameters ``x = x0 (1 + z)`` (``scale``
    overrides ``|x0|``); directions whose scaled singular value is below
    :data:`RANK_TOL` of the largest are not moved (truncated SVD).
    ``groups`` (one label per residual: e.g. the quasi-static set it
    belongs to) makes the covariance cover the model's misfit too
    (:func:`misfit_covariance`).
    ``what`` (e.g. "fitting the damping") announces the fit on stderr
    (:func:`softpcc.outputs.progress.step`): the identification's fits take
    seconds to tens of seconds.
    """
    if what is not None:
        from softpcc.outputs import progress

        with progress.step(what):
            return gauss_newton(fun, x0, names, unit, max_iter, tol, scale, groups)
    x = np.array(x0, float)
    S = np.abs(x0) if scale is None else np.asarray(scale, float)
    S = np.where(S > 0, S, 1.0)
    r, J = fun(x)
    cost = float(r @ r)
    lam = 1e-6
    it = 0
    for it in range(1, max_iter + 1):
        Js = J * S
        U, sv, Vt = np.linalg.svd(Js, full_matrices=False)
        keep = sv > RANK_TOL * sv[0]
        g = U[:, keep].T @ r
        while True:
            dz = -Vt[keep].T @ (sv[keep] * g / (sv[keep] ** 2 + lam * sv[0] ** 2))
            xn = x + S * dz
            try:
                rn, Jn = fun(xn)
                cn = float(rn @ rn)
            except SoftPCCError:
                cn = math.inf
            if cn <= cost:
                break
            lam *= 10.0
            if lam > 1e6:
                break
        if not cn <= cost:
            break
        rel = abs(cost - cn) / max(cost, 1e-300)
        x, r, J, cost = xn, rn, Jn, cn
        lam = max(lam / 10.0, 1e-12)
        if rel < tol or np.max(np.abs(dz)) < 1e-12:
            break
    return _finish(x, np.array(x0, float), r, J, names, unit, it, S, groups)


def misfit_covariance(J: np.ndarray, r: np.ndarray, groups: np.ndarray, keep_dirs: np.ndarray) -> np.ndarray:
    """Covariance of the (scaled) estimate that covers the model's misfit: the grouped jackknife.

    ``s^2 (J^T J)^-1`` holds if the residuals were independent noise.  Where
    the model cannot fit the robot (the PCC model on a rod), they are mostly
    structural: correlated within a group (the coordinates of one set) and
    varying over the workspace, so the effective parameters depend on which
    sets were measured.  The jackknife measures exactly that: each group ``g``
    left out in turn moves the linearised estimate by ``d_g = -(A - J_g^T
    J_g)^+ J_g^T r_g`` (``A = J^T J`` on the identifiable directions
    ``keep_dirs``), and ``cov = (G - 1)/G sum_g (d_g - mean d)(d_g - mean d)^T``.
    For independent noise it tends to ``s^2 A^-1``; for a structural misfit
    it is as large as the spread the misfit causes.
    """
    labels = np.unique(groups)
    G = len(labels)
    A = J.T @ J
    V = keep_dirs
    Ak = V @ A @ V.T  # on the identifiable subspace
    D = []
    for g in labels:
        Jg, rg = J[groups == g], r[groups == g]
        Mk = Ak - V @ Jg.T @ Jg @ V.T
        D.append(-V.T @ np.linalg.lstsq(Mk, V @ (Jg.T @ rg), rcond=None)[0])
    D = np.array(D)
    Dc = D - D.mean(axis=0)
    return (G - 1) / G * Dc.T @ Dc


def _finish(x, x0, r, J, names, unit, it, S, groups=None) -> Estimate:
    m, p = J.shape
    Js = J * S
    U, sv, Vt = np.linalg.svd(Js, full_matrices=False)
    keep = sv > RANK_TOL * sv[0]
    s2 = float(r @ r) / max(m - int(keep.sum()), 1)
    # covariance of the identifiable part (pseudo-inverse): scaled back
    cov_z = (Vt[keep].T / sv[keep] ** 2) @ Vt[keep] * s2
    se = np.sqrt(np.maximum(np.diag(cov_z), 0.0)) * S
    notid = []
    for k in np.flatnonzero(~keep):
        v = Vt[k]
        order = np.argsort(-np.abs(v))
        load = {names[j]: round(float(v[j]), 4) for j in order if abs(v[j]) > 0.1}
        notid.append({"relative_singular_value": float(sv[k] / sv[0]), "direction": load})
        se[np.abs(v) > 0.1] = math.inf
    rms = float(np.sqrt(np.mean(r ** 2))) if m else math.nan
    v = Vt[-1] * np.sign(Vt[-1][np.argmax(np.abs(Vt[-1]))])
    weak = {names[j]: round(float(v[j]), 4) for j in np.argsort(-np.abs(v)) if abs(v[j]) > 0.05}
    cov_noise = cov_z * S[:, None] * S[None, :]
    cov = cov_noise
    if groups is not None and len(np.unique(groups)) > int(keep.sum()) + 1:
        # the larger of the two in every direction (noise-only and misfit jackknife)
        Dz = misfit_covariance(Js, r, np.asarray(groups), Vt[keep]) - cov_z
        lam, W = np.linalg.eigh(0.5 * (Dz + Dz.T))
        cz = cov_z + (W * np.maximum(lam, 0.0)) @ W.T
        se = np.where(np.isfinite(se), np.sqrt(np.maximum(np.diag(cz), 0.0)) * S, se)
        cov = cz * S[:, None] * S[None, :]
    est = Estimate(list(names), x, x0, se, rms, unit, sv / sv[0], notid, it, r, weak, cov)
    est.cov_noise = cov_noise
    return est
