"""Safety supervisor: pure checks, tested alone, used by the control service.

Every check returns a cause (a short text) or None. Whatever the cause, the control service's answer
is the same: hold the winches where they are, publish the cause, and stay there until an explicit
re-arm. Nothing here does I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InfeasibleWrench

__all__ = ["Limits", "freshness_cause", "limit_goal_step", "goal_cause", "pose_error_cause",
           "workspace_cause", "trajectory_cause", "ramp_velocity", "estimated_tensions", "tension_estimate_cause",
           "TensionWatch"]


@dataclass(frozen=True)
class Limits:
    """Limits from the config (SI units): ``[control]`` ages and ``[control.limits]``.

    Set-points are the pose references the laws follow (trajectories, the teleoperation reference);
    winch goals are limited separately, per cable, by the winch speed.
    """

    max_age_s: dict                 # input name -> maximum age (s)
    max_cable_speed_mps: float      # winch goal rate limit
    tau_min: float
    tau_max: float
    max_pose_error: float = math.inf   # position error beyond which the law is not trusted (m)
    max_velocity: tuple = ()        # set-point velocity per DOF (m/s, rad/s); () = no limit
    max_acceleration: tuple = ()    # set-point acceleration per DOF (m/s^2, rad/s^2); () = no limit
    tension_estimate: bool = False  # check the tensions estimated from the cables' elongation
    max_estimated_tension: float = math.inf   # N
    max_slack_m: float = math.inf   # a cable shorter than its free length by more than this is slack (m)
    tension_ticks: int = 3          # consecutive ticks beyond a tension bound before holding

    @classmethod
    def from_robot(cls, robot, speed_fraction: float = 1.0):
        c = robot.config["control"]
        lim = {k: v for k, v in (c.get("limits") or {}).items() if v is not None}
        elastic = bool((robot.config.get("cables") or {}).get("elastic", False))
        return cls(max_age_s={"pose": c["max_pose_age_ms"] * 1e-3, "velocity": c["max_velocity_age_ms"] * 1e-3,
                              "winch": c["max_winch_age_ms"] * 1e-3},
                   max_cable_speed_mps=speed_fraction * robot.winch.max_cable_speed_mps,
                   tau_min=robot.tau_min, tau_max=robot.tau_max,
                   max_pose_error=float(lim.get("max_pose_error_m", 0.05)),
                   max_velocity=tuple(float(v) for v in lim.get("max_velocity", ())),
                   max_acceleration=tuple(float(v) for v in lim.get("max_acceleration", ())),
                   tension_estimate=elastic and bool(lim.get("tension_estimate", True)),
                   max_estimated_tension=float(lim.get("max_estimated_tension_N", 1.25 * robot.tau_max)),
                   max_slack_m=float(lim.get("max_slack_m", 0.01)),
                   tension_ticks=int(lim.get("tension_ticks", 3)))


def freshness_cause(ages: dict, limits: Limits, required) -> str | None:
    """First required input that is missing or older than its limit."""
    for name in required:
        age = ages.get(name)
        lim = limits.max_age_s.get(name, math.inf)
        if age is None:
            return f"no {name} yet"
        if not math.isfinite(age) or age > lim:
            return f"stale {name} ({1e3 * age:.0f} ms > {1e3 * lim:.0f} ms)"
    return None


def limit_goal_step(prev, goal, max_speed: float, dt: float):
    """Clamp each cable's goal change to ``max_speed * dt``; returns (goal, clamped).

    Per tick on 3 or 8 cables: plain floats (a NaN passes through unclamped, as with ``np.clip``, for
    :func:`goal_cause` to refuse)."""
    goal = np.asarray(goal, float)
    if prev is None:
        return goal, False
    prev = np.asarray(prev, float)
    step = max_speed * max(dt, 0.0)
    if prev.shape != goal.shape or goal.ndim != 1 or not step >= 0.0:
        # numpy's rules for other shapes (broadcasting, errors) and for a NaN or negative step (a NaN goal,
        # which goal_cause refuses)
        d = np.clip(goal - prev, -step, step)
        out = prev + d
        return out, bool(np.any(np.abs(out - goal) > 1e-12))
    out, clamped = [], False
    for g, p in zip(goal.tolist(), prev.tolist()):
        d = g - p
        if d > step:
            d = step
        elif d < -step:
            d = -step
        o = p + d
        out.append(o)
        if abs(o - g) > 1e-12:
            clamped = True
    return np.array(out), clamped


def goal_cause(goal, n: int) -> str | None:
    """A goal that must never be sent: wrong size or non-finite."""
    g = np.asarray(goal, float)
    if g.shape != (n,):
        return f"goal of shape {g.shape}, expected ({n},)"
    vals = g.tolist()
    if not all(map(math.isfinite, vals)):
        return "non-finite goal"
    if any(v <= 0.0 for v in vals):
        return "non-positive cable length"
    return None


def pose_error_cause(e, limits: Limits, dim: int) -> str | None:
    """Tracking error too large: the law's model no longer matches the robot."""
    err = math.sqrt(sum(x * x for x in np.asarray(e, float)[:dim].tolist()))   # plain floats, per tick
    if not math.isfinite(err):
        return "non-finite pose error"
    if err > limits.max_pose_error:
        return f"pose error {1e3 * err:.0f} mm > {1e3 * limits.max_pose_error:.0f} mm"
    return None


def workspace_cause(robot, X) -> str | None:
    """The pose is outside the static-feasible workspace (no tensions within bounds hold it)."""
    try:
        robot.static_tensions(X)
    except InfeasibleWrench as e:
        return f"outside the static-feasible workspace (distance {e.distance:.3g})"
    return None


def trajectory_cause(samples, limits: Limits) -> str | None:
    """A planned set-point trajectory beyond the velocity or acceleration limits (checked before motion).

    ``samples`` yields ``(t, X, Xdot, Xddot)``; the first sample beyond a velocity limit is named, else the
    first beyond an acceleration limit.
    """
    samples = list(samples)
    for what, k, lims in (("velocity", 2, limits.max_velocity), ("acceleration", 3, limits.max_acceleration)):
        if not lims:
            continue
        for smp in samples:
            for i, (v, lim) in enumerate(zip(np.asarray(smp[k], float), lims)):
                if not math.isfinite(v) or abs(v) > lim:
                    return f"set-point {what} {abs(v):.3g} > limit {lim:g} on axis {i} at t = {smp[0]:.2f} s"
    return None


def ramp_velocity(v_prev, v_cmd, limits: Limits, dt: float):
    """A velocity set-point (teleoperation) clipped to the velocity limits and reached at most at the
    acceleration limits: returns (velocity, limited). A stop is ramped down the same way."""
    v = np.asarray(v_cmd, float).copy()
    limited = False
    if limits.max_velocity:
        vm = np.asarray(limits.max_velocity, float)
        c = np.clip(v, -vm, vm)
        limited = bool(np.any(c != v))
        v = c
    if limits.max_acceleration and v_prev is not None:
        step = np.asarray(limits.max_acceleration, float) * max(dt, 0.0)
        p = np.asarray(v_prev, float)
        c = p + np.clip(v - p, -step, step)
        limited = limited or bool(np.any(np.abs(c - v) > 1e-12))
        v = c
    return v, limited


def estimated_tensions(robot, X, l2) -> np.ndarray:
    """Tensions from the cables' elongation (begey2019 eq. 1 and 14, signed): ``k_s / l2 (l1(X) - l2)``
    with the measured pose X (camera) and the free lengths l2 (winch encoders). A negative value is a
    slack cable (``l1 < l2``), by ``-tau l2 / k_s`` metres."""
    l2 = np.asarray(l2, float)
    l1 = robot.cable_lengths(X)
    n = l1.shape[0]
    if l2.shape != (n,) or not all(l2.tolist()):
        # numpy's broadcasting (and its errors) for other shapes; a zero free length gives inf or NaN (the
        # estimate's check then holds) instead of a ZeroDivisionError
        with np.errstate(divide="ignore", invalid="ignore"):
            return robot.k_s / l2 * (l1 - l2)
    return np.array([k / b * (a - b) for k, a, b in zip(_per_cable(robot.k_s, n), l1.tolist(), l2.tolist())])


def tension_estimate_cause(tau_est, l2, robot, limits: Limits) -> str | None:
    """A cable whose estimated tension is beyond the bound or that is slack by more than the margin."""
    tau = np.asarray(tau_est, float).ravel().tolist()     # plain floats: 3 or 8 cables, every tick
    if not all(map(math.isfinite, tau)):
        return "non-finite tension estimate"
    i = max(range(len(tau)), key=tau.__getitem__)         # the first largest, as np.argmax
    if tau[i] > limits.max_estimated_tension:
        return (f"cable {i} tension estimated from its elongation {tau[i]:.0f} N > "
                f"{limits.max_estimated_tension:.0f} N")
    slack = [-t * l / k for t, l, k in zip(tau, _per_cable(l2, len(tau)), _per_cable(robot.k_s, len(tau)))]
    j = max(range(len(slack)), key=slack.__getitem__)
    if slack[j] > limits.max_slack_m:
        return f"cable {j} slack by {1e3 * slack[j]:.0f} mm (estimated from its elongation)"
    return None


def _per_cable(x, n: int) -> list[float]:
    """``x`` (n values, or one for all) as n plain floats; ``np.broadcast_to`` only when it is not n values."""
    a = np.asarray(x, float)
    if a.shape != (n,):
        a = np.broadcast_to(a, (n,))
    return a.tolist()


class TensionWatch:
    """:func:`tension_estimate_cause` over consecutive ticks: one noisy pose must not hold the robot,
    ``limits.tension_ticks`` in a row do. ``update`` returns the cause once it is confirmed."""

    def __init__(self, robot, limits: Limits):
        self.robot, self.limits = robot, limits
        self.count = 0
        self.last = np.zeros(robot.n_cables)

    def reset(self) -> None:
        self.count = 0

    def update(self, X, l2) -> str | None:
        if not self.limits.tension_estimate or X is None or l2 is None:
            self.count = 0
            return None
        self.last = estimated_tensions(self.robot, X, l2)
        cause = tension_estimate_cause(self.last, l2, self.robot, self.limits)
        self.count = self.count + 1 if cause else 0
        return cause if self.count >= self.limits.tension_ticks else None
