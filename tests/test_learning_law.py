"""The learning law's own numbers (:func:`softpcc.loop.learning.update`) on a plant with a known inverse.

A first-order plant per channel, ``L q + L_d q' = u(t - d)`` (the model's
static and damping inverse exactly, the dead time ``d`` the law's lead):
the law's update is then the plant's exact inverse, and what is left after
the trials is what the law itself leaves: the end of the trial (issue 22:
on the rod the last 0.1 s of E1 kept 1.2-1.5 mm while the rest of the last
turn was at 0.2-0.3 mm) and the Q filter's floor on a large correction.
"""

import numpy as np

from softpcc.loop.learning import LearningLaw, update

H, K, LEAD = 0.004, 1001, 35
L_S, L_D = 2.0e4, 1.0e4  # Pa per unit q, Pa per unit q/s: tau = 0.5 s, the slow bending mode's order


def _plant(du: np.ndarray, delay: int) -> np.ndarray:
    """``q`` of ``L_S q + L_D q' = du(t - delay h)`` from rest (exact step of the linear ODE)."""
    a = np.exp(-H * L_S / L_D)
    u = np.concatenate([np.zeros(delay), du[:K - delay, 0]])
    q = np.zeros(K)
    for k in range(K - 1):
        q[k + 1] = a * q[k] + (1 - a) * u[k] / L_S
    return q[:, None]


def _learn(law: LearningLaw, ref: np.ndarray, trials: int, delay: int) -> np.ndarray:
    Ls = np.full((K, 1, 1), L_S)
    Ld = np.array([[L_D]])
    du = np.zeros((K, 1))
    for _ in range(trials):
        e = ref - _plant(du, delay)
        du = update(du, e, (Ls, Ld), law)
    return ref - _plant(du, delay)


def _reference() -> np.ndarray:
    t = np.arange(K) * H
    # a circle's coordinate at E1's 0.95 Hz, started smoothly (the plant starts at rest)
    return (0.5 * (1 - np.cos(np.pi * np.minimum(t / 1.0, 1.0))) * np.sin(2 * np.pi * 0.95 * t))[:, None]


def test_the_end_of_the_trial_is_learnt():
    """The last ``lead`` of the trial is learnt like the rest (the update's tail held, not stepped to zero).

    Before: the shifted error was zero past the trial's end and its rate
    taken across that step; the zero-phase Q filter spread the step's huge
    rate term back over the last ~0.1 s, which were learnt wrongly every
    trial (here, after 12 trials, 0.10 of the reference's amplitude left
    in the last 0.1 s against 0.020 elsewhere, the Q filter's floor; now
    0.036).
    """
    law = LearningLaw(0.5, LEAD, 2.77, H)
    e = _learn(law, _reference(), 12, LEAD)[:, 0]
    t = np.arange(K) * H
    end = np.sqrt(np.mean(e[t >= 3.9] ** 2))
    middle = np.sqrt(np.mean(e[(t >= 1.0) & (t < 3.9)] ** 2))
    assert middle < 0.03, middle
    assert end < 0.05 and end < 2.5 * middle, (end, middle)


def test_q_on_the_update_only_has_no_floor_on_a_large_correction():
    """``Q[du + gamma L e]`` keeps ``(1 - |Q|) du`` of error; ``du + Q[gamma L e]`` does not.

    The fixed point of the first law at 0.95 Hz, ``|Q| = 0.986`` for a
    2.77 Hz cut-off, leaves ``(1 - Q) / (gamma Q)`` = 2.9 % of the
    reference with gamma 0.5: the floor a poor model (a large correction)
    puts on the learning.  With ``q_increment`` the error falls
    geometrically, ``(1 - gamma Q)^j``.
    """
    ref = _reference()
    t = np.arange(K) * H
    mid = (t >= 1.0) & (t < 3.5)
    amp = np.sqrt(np.mean(ref[mid] ** 2))
    full = _learn(LearningLaw(0.5, LEAD, 2.77, H), ref, 30, LEAD)
    inc = _learn(LearningLaw(0.5, LEAD, 2.77, H, q_increment=True), ref, 30, LEAD)
    floor = np.sqrt(np.mean(full[mid] ** 2)) / amp
    left = np.sqrt(np.mean(inc[mid] ** 2)) / amp
    q = 1.0 / (1.0 + (0.95 / 2.77) ** 4)
    assert abs(floor - (1 - q) / (0.5 * q)) < 0.3 * (1 - q) / (0.5 * q), floor
    assert left < 0.1 * floor, (left, floor)
