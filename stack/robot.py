"""Robot descriptions and their kinematic and dynamic models (any number of cables, planar or spatial).

Symbols follow begey2019 (l1, l2, J, S, J~, M, C, G, k_s) and zake2020 (A, W). See :mod:`stack.geometry`
for the pose conventions:

* planar: ``X = (x, z, theta)``, twist ``(v_x, v_z, omega)``;
* spatial: ``X = (x, y, z, phi_x, phi_y, phi_z)`` (XYZ Euler), twist ``(v, omega)`` in the base frame,
  ``v`` the velocity of the platform frame origin (assumed at the centre of gravity).

Cable i runs from its exit point ``A_i`` on the base to its anchor point ``B_i`` on the platform. With
``l_i = a_i - t - R b_i`` (pointing from the platform to the base), ``l1_i = |l_i|`` and ``u_i = l_i / l1_i``:

* ``l1_dot = J t_dot`` with rows ``J_i = -[u_i^T, ((R b_i) x u_i)^T]`` (begey2019 eq. 3-5, zake2020's A);
* ``l1_dot = J~ X_dot`` with ``J~ = J S'`` (eq. 9-10);
* the wrench applied by tensions ``tau >= 0`` is ``W tau`` with ``W = -J^T`` (eq. 4, zake2020 eq. 30):
  its columns ``[u_i; (R b_i) x u_i]`` pull the platform towards the exit points;
* dynamics ``M(X) X_ddot + C(X, X_dot) X_dot + G = -J~^T tau`` (eq. 13).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from . import geometry as geo
from .config import ROBOT_SCHEMA, load_toml, validate
from .errors import ConfigError, ConvergenceError

__all__ = ["Robot", "WinchParams", "load", "from_dict"]


@dataclass(frozen=True)
class WinchParams:
    """Winch actuator data in cable coordinates (begey2019 eq. 16-18, 26)."""

    ids: tuple[int, ...]
    radius_m: float
    Kp: float                 # outer position loop gain (1/s)
    B: float                  # equivalent mass in cable coordinates (kg)
    Fv: float                 # viscous friction (N s/m)
    Fs: float                 # dry friction (N)
    velocity_p_gain: int
    velocity_i_gain: int
    bandwidth_Hz: float
    overshoot: float
    stall_torque_Nm: float
    no_load_speed_rpm: float
    rotor_inertia_kg_m2: float
    pulses_per_rev: int
    model: str = "XM430-W210-R"

    @property
    def Kv(self) -> float:
        """Velocity gain of eq. (26): ``K_v = 2 B K_p``."""
        return 2.0 * self.B * self.Kp

    @property
    def max_cable_speed_mps(self) -> float:
        """No-load cable speed ``r * omega_max``."""
        return self.radius_m * self.no_load_speed_rpm * 2.0 * math.pi / 60.0

    @property
    def max_tension_N(self) -> float:
        """Cable tension at stall torque, ``T_stall / r``."""
        return self.stall_torque_Nm / self.radius_m


@dataclass(frozen=True, eq=False)
class Robot:
    """A cable-driven parallel robot: geometry, inertia, cables and winches.

    Build it with :func:`load` from a TOML file. Arrays are read-only.
    """

    name: str
    kind: str                       # "planar" | "spatial"
    exit_points: np.ndarray         # A_i, (n, d), base frame (m)
    anchor_points: np.ndarray       # B_i, (n, d), platform frame (m)
    mass: float                     # kg
    inertia: np.ndarray             # planar (1, 1); spatial (3, 3), platform frame (kg m^2)
    gravity: float                  # m/s^2
    k_s: np.ndarray                 # specific stiffness (N), (n,)
    c_s: float                      # specific damping (N s)
    elastic: bool
    tau_min: float
    tau_max: float
    winch: WinchParams
    home_pose: np.ndarray
    config: dict = field(repr=False, default_factory=dict)
    source: str = "<dict>"

    # ----------------------------------------------------------------- sizes
    @property
    def planar(self) -> bool:
        return self.kind == "planar"

    @property
    def dof(self) -> int:
        """Degrees of freedom: 3 planar, 6 spatial."""
        return 3 if self.planar else 6

    @property
    def n_cables(self) -> int:
        return int(self.exit_points.shape[0])

    @property
    def dim(self) -> int:
        """Dimension of points: 2 planar, 3 spatial."""
        return 2 if self.planar else 3

    # ----------------------------------------------------------------- kinematics
    def rotation(self, X) -> np.ndarray:
        """Platform orientation R (2x2 planar, 3x3 spatial) at pose X."""
        return geo.rot2(X[2]) if self.planar else geo.rot_xyz(X[3:6])

    def position(self, X) -> np.ndarray:
        return np.asarray(X[:2] if self.planar else X[:3], dtype=float)

    def anchor_world(self, X) -> np.ndarray:
        """Anchor points ``t + R b_i`` in the base frame, (n, d)."""
        return self.position(X) + self.anchor_points @ self.rotation(X).T

    def cable_vectors(self, X) -> np.ndarray:
        """``l_i = a_i - t - R b_i`` (n, d), from the platform to the base."""
        return self.exit_points - self.anchor_world(X)

    def cable_lengths(self, X) -> np.ndarray:
        """Inverse kinematics: distances ``l1 = |A_i B_i|`` (m), shape (n,).

        Planar robots take a plain-float path (the control tick calls this several times: numpy's
        per-call cost on 3-vectors is most of it); it equals the array formula to rounding."""
        if self.planar:
            x, z, th = float(X[0]), float(X[1]), float(X[2])
            if math.isfinite(x) and math.isfinite(z) and math.isfinite(th):
                c, s = math.cos(th), math.sin(th)
                return np.array([math.hypot(ax - (x + (bx * c - bz * s)), az - (z + (bx * s + bz * c)))
                                 for ax, az, bx, bz in self._planar_points])
        return np.linalg.norm(self.cable_vectors(X), axis=1)

    @cached_property
    def _planar_points(self) -> tuple[tuple[float, float, float, float], ...]:
        """``(A_x, A_z, B_x, B_z)`` per cable, as floats (the planar path of :meth:`cable_lengths`)."""
        return tuple((float(a[0]), float(a[1]), float(b[0]), float(b[1]))
                     for a, b in zip(self.exit_points, self.anchor_points))

    def unit_vectors(self, X) -> np.ndarray:
        """Cable unit vectors u_i (n, d), pointing from the platform to the exit points."""
        L = self.cable_vectors(X)
        return L / np.linalg.norm(L, axis=1)[:, None]

    def _rb_u(self, X):
        R = self.rotation(X)
        rb = self.anchor_points @ R.T
        L = self.exit_points - self.position(X) - rb
        l1 = np.linalg.norm(L, axis=1)
        u = L / l1[:, None]
        return rb, u, l1

    def twist_jacobian(self, X) -> np.ndarray:
        """J of eq. (3): ``l1_dot = J [v; omega]``, shape (n, dof)."""
        rb, u, _ = self._rb_u(X)
        if self.planar:
            m = rb[:, 0] * u[:, 1] - rb[:, 1] * u[:, 0]
            return -np.column_stack([u, m])
        J = np.empty((u.shape[0], 6))                 # -[u, rb x u], the cross product written out
        np.negative(u, out=J[:, :3])
        J[:, 3] = rb[:, 2] * u[:, 1] - rb[:, 1] * u[:, 2]
        J[:, 4] = rb[:, 0] * u[:, 2] - rb[:, 2] * u[:, 0]
        J[:, 5] = rb[:, 1] * u[:, 0] - rb[:, 0] * u[:, 1]
        return J

    def s_prime(self, X) -> np.ndarray:
        """S' of eq. (7): ``[v; omega] = S' X_dot``."""
        if self.planar:
            return np.eye(3)
        Sp = np.eye(6)
        Sp[3:, 3:] = geo.s_matrix(X[3:6])
        return Sp

    def jacobian(self, X) -> np.ndarray:
        """J~ = J S' of eq. (9)-(10): maps X_dot to l1_dot, shape (n, dof)."""
        J = self.twist_jacobian(X)
        return J if self.planar else J @ self.s_prime(X)

    def wrench_matrix(self, X, generalized: bool = False) -> np.ndarray:
        """Wrench matrix, shape (dof, n).

        ``generalized=False``: ``W = -J^T`` (zake2020 eq. 30), wrench = (force, moment) in the base frame.
        ``generalized=True``: ``-J~^T`` (begey2019 eq. 13, 22), generalized forces conjugate to X.
        """
        return -(self.jacobian(X) if generalized else self.twist_jacobian(X)).T

    def gravity_wrench(self) -> np.ndarray:
        """w_g: the gravity wrench on the platform (base frame, at the centre of gravity)."""
        w = np.zeros(self.dof)
        w[1 if self.planar else 2] = -self.mass * self.gravity
        return w

    # ----------------------------------------------------------------- dynamics
    def dynamics(self, X, Xdot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """M(X), C(X, X_dot) and G of begey2019 eq. (13), including the S(phi) terms.

        ``M X_ddot + C X_dot + G = -J~^T tau``, with ``G = [-m g; 0]`` (g the gravity vector).
        """
        n = self.dof
        M = np.zeros((n, n))
        C = np.zeros((n, n))
        G = -self.gravity_wrench()
        if self.planar:
            M[0, 0] = M[1, 1] = self.mass
            M[2, 2] = self.inertia[0, 0]
            return M, C, G
        phi, phid = np.asarray(X[3:6], float), np.asarray(Xdot[3:6], float)
        R = geo.rot_xyz(phi)
        Ig = R @ self.inertia @ R.T
        S = geo.s_matrix(phi)
        Sd = geo.s_matrix_dot(phi, phid)
        w = S @ phid
        M[:3, :3] = self.mass * np.eye(3)
        M[3:, 3:] = S.T @ Ig @ S
        C[3:, 3:] = S.T @ Ig @ Sd + S.T @ geo.skew(w) @ Ig @ S
        return M, C, G

    # ----------------------------------------------------------------- statics and cables
    def stiffness(self, l2) -> np.ndarray:
        """Axial stiffness ``k = k_s / l2`` of eq. (1) (N/m)."""
        return self.k_s / np.asarray(l2, dtype=float)

    def free_lengths(self, X, tau) -> np.ndarray:
        """Free lengths l2 that give tensions tau at pose X: ``l2 = l1 / (1 + tau / k_s)`` (eq. 23)."""
        return self.cable_lengths(X) / (1.0 + np.asarray(tau, float) / self.k_s)

    def static_tensions(self, X, tau_min: float | None = None, tau_max: float | None = None) -> np.ndarray:
        """Tensions that hold the platform still at X against gravity (raises InfeasibleWrench)."""
        from .tension import distribute
        return distribute(self.wrench_matrix(X), -self.gravity_wrench(),
                          self.tau_min if tau_min is None else tau_min,
                          self.tau_max if tau_max is None else tau_max)

    def forward_kinematics(self, l, guess=None, tol: float = 1e-18, max_iter: int = 60) -> np.ndarray:
        """Pose X whose cable lengths l1(X) equal ``l`` (Gauss-Newton / least squares).

        Raises ConvergenceError when the residual does not fall below ``sqrt(tol)`` (m).
        """
        l = np.asarray(l, dtype=float)
        X = np.array(self.home_pose if guess is None else guess, dtype=float)
        for _ in range(max_iter):
            r = self.cable_lengths(X) - l
            if float(r @ r) < tol:
                return X
            J = self.jacobian(X)
            dX = np.linalg.lstsq(J, -r, rcond=None)[0]
            step = float(np.max(np.abs(dX)))
            if step > 0.2:  # damp large steps
                dX *= 0.2 / step
            X = X + dX
        r = self.cable_lengths(X) - l
        raise ConvergenceError(f"forward kinematics did not converge: residual {np.linalg.norm(r):.3g} m "
                               f"after {max_iter} iterations")

    def elastostatic_pose(self, l2, guess=None, tol: float = 1e-16, max_iter: int = 100) -> np.ndarray:
        """Pose where elastic cables of free lengths l2 hold the platform still (eq. 14-15, X_dot = 0)."""
        l2 = np.asarray(l2, dtype=float)
        X = np.array(self.home_pose if guess is None else guess, dtype=float)
        G = -self.gravity_wrench()
        for _ in range(max_iter):
            F = self._static_residual(X, l2, G)
            if float(F @ F) < tol:
                return X
            # numerical Jacobian of the residual
            Jn = np.empty((self.dof, self.dof))
            h = 1e-7
            for j in range(self.dof):
                Xp = X.copy()
                Xp[j] += h
                Jn[:, j] = (self._static_residual(Xp, l2, G) - F) / h
            dX = np.linalg.lstsq(Jn, -F, rcond=None)[0]
            step = float(np.max(np.abs(dX)))
            if step > 0.05:
                dX *= 0.05 / step
            X = X + dX
        raise ConvergenceError("elasto-static pose did not converge: residual "
                               f"{np.linalg.norm(self._static_residual(X, l2, G)):.3g}")

    def _static_residual(self, X, l2, G):
        l1 = self.cable_lengths(X)
        tau = np.maximum(self.k_s / l2 * (l1 - l2), 0.0)
        return self.wrench_matrix(X) @ tau - G

    # ----------------------------------------------------------------- variants
    def perturbed(self, exit_offsets=None, anchor_offsets=None, stiffness_scale=None,
                  mass_scale: float = 1.0) -> "Robot":
        """A copy with model errors (used for the simulated 'true' robot and for robustness studies)."""
        ex = self.exit_points + (0.0 if exit_offsets is None else np.asarray(exit_offsets, float))
        an = self.anchor_points + (0.0 if anchor_offsets is None else np.asarray(anchor_offsets, float))
        ks = self.k_s * (1.0 if stiffness_scale is None else np.asarray(stiffness_scale, float))
        return replace(self, exit_points=_ro(ex), anchor_points=_ro(an), k_s=_ro(ks),
                       mass=self.mass * mass_scale)


def _ro(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def from_dict(data: dict, source: str = "<dict>") -> Robot:
    """Validate a robot description (the parsed TOML) and build the Robot."""
    kind = data.get("robot", {}).get("kind") if isinstance(data.get("robot"), dict) else None
    dims = {"d": 2, "dof": 3} if kind == "planar" else {"d": 3, "dof": 6} if kind == "spatial" else {}
    cfg = validate(data, ROBOT_SCHEMA, source, dims=dims)
    planar = cfg["robot"]["kind"] == "planar"
    cab = cfg["cables"]
    A, Bp = cab["exit_points_m"], cab["anchor_points_m"]
    n = A.shape[0]
    if n < (3 if planar else 6):
        raise ConfigError(source, "cables.exit_points_m", f"at least {3 if planar else 6} cables, got {n}")
    for pts, key in ((A, "cables.exit_points_m"), (Bp, "cables.anchor_points_m")):
        dmin, (i, j) = _min_pair_distance(pts)
        if dmin < 1e-6:
            raise ConfigError(source, key, f"distinct points, but points {i} and {j} coincide")
    ks = cab["specific_stiffness_N"]
    ks = np.full(n, ks) if np.ndim(ks) == 0 else ks
    if cab["tension_min_N"] >= cab["tension_max_N"]:
        raise ConfigError(source, "cables.tension_min_N", "a value below cables.tension_max_N, got "
                          f"{cab['tension_min_N']} >= {cab['tension_max_N']}")
    inertia = cfg["platform"]["inertia_kg_m2"]
    if planar:
        if np.ndim(inertia) != 0 or inertia <= 0:
            raise ConfigError(source, "platform.inertia_kg_m2", f"a number > 0 for a planar robot, got {inertia}")
        I = np.array([[float(inertia)]])
    else:
        I = np.diag(inertia) if np.ndim(inertia) == 1 and np.shape(inertia) == (3,) else np.asarray(inertia)
        if I.shape != (3, 3) or not np.allclose(I, I.T) or np.any(np.linalg.eigvalsh(I) <= 0):
            raise ConfigError(source, "platform.inertia_kg_m2",
                              "a positive diagonal (3,) or a symmetric positive definite (3, 3) matrix")
    w = cfg["winch"]
    if len(w["ids"]) != n:
        raise ConfigError(source, "winch.ids", f"one id per cable ({n}), got {len(w['ids'])}")
    if len(set(w["ids"])) != n or any(not 0 <= i <= 252 for i in w["ids"]):
        raise ConfigError(source, "winch.ids", f"distinct ids in 0..252, got {w['ids']}")
    winch = WinchParams(ids=tuple(w["ids"]), radius_m=w["radius_m"], Kp=w["position_gain_Kp"],
                        B=w["equivalent_mass_kg"], Fv=w["viscous_friction_Ns_per_m"], Fs=w["dry_friction_N"],
                        velocity_p_gain=w["velocity_p_gain"], velocity_i_gain=w["velocity_i_gain"],
                        bandwidth_Hz=w["bandwidth_Hz"], overshoot=w["overshoot"],
                        stall_torque_Nm=w["stall_torque_Nm"], no_load_speed_rpm=w["no_load_speed_rpm"],
                        rotor_inertia_kg_m2=w["rotor_inertia_kg_m2"], pulses_per_rev=w["pulses_per_rev"],
                        model=w["model"])
    robot = Robot(name=cfg["robot"]["name"], kind=cfg["robot"]["kind"], exit_points=_ro(A),
                  anchor_points=_ro(Bp), mass=cfg["platform"]["mass_kg"], inertia=_ro(I),
                  gravity=cfg["platform"]["gravity_mps2"], k_s=_ro(ks), c_s=cab["specific_damping_Ns"],
                  elastic=cab["elastic"], tau_min=cab["tension_min_N"], tau_max=cab["tension_max_N"],
                  winch=winch, home_pose=_ro(cfg["robot"]["home_pose"]), config=cfg, source=source)
    l1 = robot.cable_lengths(robot.home_pose)
    if np.any(l1 < 1e-3):
        raise ConfigError(source, "robot.home_pose", "a pose where no cable has zero length")
    return robot


def _min_pair_distance(P):
    best, pair = math.inf, (0, 0)
    for i in range(len(P)):
        for j in range(i + 1, len(P)):
            d = float(np.linalg.norm(P[i] - P[j]))
            if d < best:
                best, pair = d, (i, j)
    return best, pair


def load(path: str | Path) -> Robot:
    """Load and validate a robot description TOML file (e.g. ``configs/pisaro2.toml``)."""
    return from_dict(load_toml(path), str(path))
