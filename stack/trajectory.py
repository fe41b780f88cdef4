"""Reference trajectories: the square of begey2019 and the straight feature lines of zake2020.

Trajectories are pure functions of time; ``sample(t)`` returns the reference and its derivatives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Square", "FeatureLine", "trajectory_time", "min_jerk"]


def min_jerk(tau: float) -> tuple[float, float, float]:
    """Quintic ``s = 10 tau^3 - 15 tau^4 + 6 tau^5`` on [0, 1] and its first two derivatives (in tau).

    Zero velocity and acceleration at both ends, so pieces join twice differentiably.
    """
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0, 0.0
    t2, t3 = tau * tau, tau * tau * tau
    s = t3 * (10.0 - 15.0 * tau + 6.0 * t2)
    ds = 30.0 * t2 * (1.0 - 2.0 * tau + t2)
    dds = 60.0 * tau * (1.0 - 3.0 * tau + 2.0 * t2)
    return s, ds, dds


@dataclass(frozen=True)
class Square:
    """The 21 cm x 21 cm square of begey2019 V-C, twice differentiable.

    Each side is a minimum-jerk (quintic) segment of duration ``side / speed``, so the average speed is
    ``speed`` and the robot comes to rest at each corner with a short burst of acceleration around it
    (peak 5.77 side / T^2), which excites the cable modes as in the paper. The orientation part stays at
    ``center[2:]``. The path starts and ends at the lower-left corner and runs counterclockwise.

    Parameters
    ----------
    center : pose X of the square's centre (planar: (x, z, theta))
    side_m : side (m)
    speed_mps : average speed (m/s)
    start_s : time at which the motion starts (before it, the reference rests at the first corner)
    """

    center: tuple
    side_m: float = 0.21
    speed_mps: float = 0.11
    start_s: float = 0.0

    @property
    def side_time(self) -> float:
        return self.side_m / self.speed_mps

    @property
    def duration(self) -> float:
        """Time of the four sides (s), excluding ``start_s``."""
        return 4.0 * self.side_time

    @property
    def corners(self) -> np.ndarray:
        return np.array(self._corners())

    def _corners(self) -> tuple[tuple[float, float], ...]:
        """The square's corners relative to its centre, in the order visited, back to the first."""
        a = 0.5 * self.side_m
        return ((-a, -a), (a, -a), (a, a), (-a, a), (-a, -a))

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(X*, X*_dot, X*_ddot) at time t (s).

        Sampled every control tick: plain floats (the same operations in the same order as the array
        formula ``X[:2] = c[:2] + p0 + s d``, so the same values to the bit)."""
        X = [float(v) for v in self.center]
        Xd = [0.0] * len(X)
        Xdd = [0.0] * len(X)
        T = self.side_time
        tt = min(max(t - self.start_s, 0.0), 4.0 * T)
        k = min(int(tt // T), 3)
        s, ds, dds = min_jerk((tt - k * T) / T)
        corners = self._corners()
        p0, p1 = corners[k], corners[k + 1]
        for i in (0, 1):
            d = p1[i] - p0[i]
            X[i] = X[i] + p0[i] + s * d
            Xd[i] = ds / T * d
            Xdd[i] = dds / (T * T) * d
        return np.array(X), np.array(Xd), np.array(Xdd)

    def sample_many(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        out = [self.sample(float(ti)) for ti in np.atleast_1d(t)]
        return tuple(np.array(v) for v in zip(*out))


def trajectory_time(e_full, v) -> float:
    """zake2020 eq. (22): ``t_full = max_n |e_n| / v_n``."""
    return float(np.max(np.abs(np.asarray(e_full, float)) / np.asarray(v, float)))


@dataclass(frozen=True)
class FeatureLine:
    """Straight-line feature trajectory of zake2020 eq. (21)-(25), Algorithm 1 (with the sign erratum fixed).

    ``s*(t) = s_init + c t`` for ``t < t_full`` and ``s_fin`` afterwards, with ``c = (s_fin - s_init) /
    t_full`` (papers/NOTES.md: the printed ``c = e_full / t_full`` moves away from the goal).
    """

    s_init: np.ndarray
    s_fin: np.ndarray
    t_full: float

    def __post_init__(self):
        if not (self.t_full > 0.0 and math.isfinite(self.t_full)):
            raise ValueError(f"t_full must be a positive finite time, got {self.t_full}")

    @property
    def velocity(self) -> np.ndarray:
        return (np.asarray(self.s_fin, float) - np.asarray(self.s_init, float)) / self.t_full

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(s*(t), s*_dot(t)) per eq. (24)-(25)."""
        if t >= self.t_full:
            return np.asarray(self.s_fin, float).copy(), np.zeros(len(self.s_fin))
        c = self.velocity
        return np.asarray(self.s_init, float) + max(t, 0.0) * c, c
