"""Common types of the control laws.

A control law is a block: explicit state, ``reset()``, and ``step(t, measurements) -> Command`` that
does no I/O. The same object runs in the control service, in the in-process simulation and in tests.
Every law rejects non-finite inputs with :class:`stack.errors.NonFiniteInput` and never emits a
non-finite command.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..errors import NonFiniteInput

__all__ = ["Measurements", "Command", "ControlLaw", "require", "checked_command"]


@dataclass(frozen=True)
class Measurements:
    """What a law may use at one tick (SI units; None when not available).

    X : pose (dof,) from vision;  Xdot : its rate (dof,) from the velocity estimator;
    l2 : present winch free lengths (n,) (m), from the winch encoders;
    cMo : (4, 4) pose of the observed object (AprilTag) in the camera frame;
    o : (2,) normalised image coordinates of the object's centre point;
    teleop : (dof,) normalised velocity command in [-1, 1] (teleoperation).
    """

    X: np.ndarray | None = None
    Xdot: np.ndarray | None = None
    l2: np.ndarray | None = None
    cMo: np.ndarray | None = None
    o: np.ndarray | None = None
    teleop: np.ndarray | None = None


@dataclass(frozen=True)
class Command:
    """Output of a law: winch goals and what was decided on the way.

    l2_goal : winch goals as free lengths (n,) (m); for non-elastic robots, the commanded cable lengths;
    l_dot : commanded cable velocities (n,) (m/s), when the law is velocity-based;
    tau : planned tensions (n,) (N), when the law plans them;
    clamped : True when a set-point was clamped (tension bounds, slack, speed or workspace);
    flags : short names of what was clamped or refused;
    info : extra figures for the status message (errors, gains, ...).
    """

    l2_goal: np.ndarray
    l_dot: np.ndarray | None = None
    tau: np.ndarray | None = None
    clamped: bool = False
    flags: tuple[str, ...] = ()
    info: dict = field(default_factory=dict)


class ControlLaw(Protocol):
    name: str

    def reset(self) -> None: ...

    def step(self, t: float, m: Measurements) -> Command: ...


def require(name: str, value, shape: tuple | None = None) -> np.ndarray:
    """Return ``value`` as a float array, raising NonFiniteInput when missing, misshaped or non-finite."""
    if value is None:
        raise NonFiniteInput(f"{name} is required but missing")
    a = np.asarray(value, dtype=float)
    if shape is not None and a.shape != shape:
        raise NonFiniteInput(f"{name} must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise NonFiniteInput(f"{name} contains NaN or infinity: {a}")
    return a


def checked_command(cmd: Command) -> Command:
    """Guard: a command with a non-finite goal is a bug; refuse to emit it."""
    arrays = [cmd.l2_goal] + [a for a in (cmd.l_dot, cmd.tau) if a is not None]
    if not all(np.isfinite(a).all() for a in arrays):
        raise NonFiniteInput(f"control law produced a non-finite command: {cmd}")
    return cmd
