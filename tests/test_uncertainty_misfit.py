"""Honest uncertainty (issue 22.5): a covariance that covers the model's misfit.

An identified PCC model of a robot it cannot describe exactly has residuals
that are mostly structural: correlated within a set, varying over the
workspace.  ``s^2 (J^T J)^-1`` then understates how much the (effective)
parameters depend on which sets were measured; the grouped jackknife of
:func:`softpcc.design.identify.lsq.misfit_covariance` measures it.  The truth
here is a Monte-Carlo one: the spread of the estimates over repeated
experiments (new random sets each time) of a straight line fitted to a curve.
"""

from __future__ import annotations

import numpy as np

from softpcc.design.identify.lsq import gauss_newton


def _experiment(rng, G=16, per=3, noise=0.002):
    x = np.repeat(rng.uniform(0.0, 1.0, G), per) + np.tile(np.linspace(0, 0.02, per), G)
    y = 1.0 + 2.0 * x + 1.5 * x ** 2 + rng.normal(0.0, noise, x.size)  # the model has no x^2
    groups = np.repeat(np.arange(G), per)

    def fun(th):
        return th[0] + th[1] * x - y, np.stack([np.ones_like(x), x], axis=1)

    return gauss_newton(fun, np.array([1.0, 2.0]), ["a", "b"], "m", groups=groups)


def test_misfit_covariance_covers_the_spread_of_effective_parameters():
    rng = np.random.default_rng(7)
    est = [_experiment(rng) for _ in range(300)]
    b = np.array([e.values[1] for e in est])
    se = np.array([e.se[1] for e in est])
    se_noise = np.array([np.sqrt(e.cov_noise[1, 1]) for e in est])
    truth = b.std()
    # the noise-only formula is overconfident by about sqrt(3) (three residuals per set
    # share their misfit); the misfit covariance is right to within the jackknife's bias
    assert np.median(se_noise) / truth < 0.7, (np.median(se_noise), truth)
    assert 0.8 < np.median(se) / truth < 1.4, (np.median(se), truth)
    # coverage of the mean effective slope by +-2 se: near 95 % only with the misfit covariance
    cover = np.mean(np.abs(b - b.mean()) <= 2 * se)
    cover_noise = np.mean(np.abs(b - b.mean()) <= 2 * se_noise)
    assert cover > 0.9 and cover_noise < 0.85, (cover, cover_noise)
    # the covariance is never below the noise-only one (the larger in every direction)
    for e in est[:20]:
        assert np.all(np.linalg.eigvalsh(e.cov - e.cov_noise) >= -1e-15)


def test_without_misfit_the_covariance_is_the_noise_one():
    """Independent noise, a model that fits: both covariances agree (within the jackknife's noise)."""
    rng = np.random.default_rng(3)
    ratios = []
    for _ in range(120):
        x = rng.uniform(0.0, 1.0, 48)
        y = 1.0 + 2.0 * x + rng.normal(0.0, 0.01, x.size)
        e = gauss_newton(lambda th: (th[0] + th[1] * x - y, np.stack([np.ones_like(x), x], axis=1)),
                         np.array([1.0, 2.0]), ["a", "b"], "m", groups=np.arange(48) // 3)
        ratios.append(e.se[1] / np.sqrt(e.cov_noise[1, 1]))
    assert 1.0 <= np.median(ratios) < 1.35, np.median(ratios)
