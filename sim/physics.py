"""Rigid platform on elastic cables driven by position-controlled winches (begey2019 eq. 13-18).

State: pose X, its rate X_dot, winch free lengths l2 and their rates. The cables are massless springs
(eq. 1, 14) with optional specific damping; a slack cable pulls nothing. Each winch follows its goal
through the cascaded loop of eq. (18) in cable coordinates (``winch="loop"``), or exactly and at once
(``winch="ideal"``: the reduced model of eq. 31, epsilon -> 0). Fixed-step RK4.

This is the model the in-process studies and the control-law tests step as fast as possible; the
simulator service wraps it (and the device emulators) and paces it to wall-clock time.
"""

from __future__ import annotations

import numpy as np

from stack.cable import tension

__all__ = ["CablePlant", "KinematicPlant"]


class CablePlant:
    """Planar or spatial CDPR with elastic cables.

    Parameters
    ----------
    robot : stack.robot.Robot, the TRUE robot (may differ from the controller's model)
    dt : integration step (s)
    winch : "loop" (eq. 18) or "ideal" (l2 = goal)
    X0 : initial pose (default: home); the platform starts at rest, with the static free lengths
    """

    def __init__(self, robot, dt: float = 1e-3, winch: str = "loop", X0=None, l2_0=None):
        if winch not in ("loop", "ideal"):
            raise ValueError("winch must be 'loop' or 'ideal'")
        self.robot = robot
        self.dt = float(dt)
        self.winch = winch
        self.t = 0.0
        self.X = np.array(robot.home_pose if X0 is None else X0, dtype=float)
        self.Xd = np.zeros(robot.dof)
        if l2_0 is None:
            l2_0 = robot.free_lengths(self.X, robot.static_tensions(self.X))
        self.l2 = np.array(l2_0, dtype=float)
        self.l2d = np.zeros(robot.n_cables)
        self.goal = self.l2.copy()
        w = robot.winch
        self.Kp, self.Kv, self.B, self.Fv, self.Fs = w.Kp, w.Kv, w.B, w.Fv, w.Fs
        self.vmax = w.max_cable_speed_mps

    def set_goal(self, l2_goal) -> None:
        """New winch goals (free lengths, m)."""
        g = np.asarray(l2_goal, dtype=float)
        if g.shape != self.l2.shape or not np.all(np.isfinite(g)):
            raise ValueError(f"winch goal must be {self.l2.shape} finite values")
        self.goal = g.copy()

    def tensions(self, X=None, Xd=None, l2=None, l2d=None) -> np.ndarray:
        X = self.X if X is None else X
        Xd = self.Xd if Xd is None else Xd
        l2 = self.l2 if l2 is None else l2
        l2d = self.l2d if l2d is None else l2d
        r = self.robot
        l1 = r.cable_lengths(X)
        l1d = r.jacobian(X) @ Xd
        return tension(l1, l2, r.k_s, l1d, l2d, r.c_s)

    def _deriv(self, X, Xd, l2, l2d):
        r = self.robot
        tau = self.tensions(X, Xd, l2, l2d)
        M, C, G = r.dynamics(X, Xd)
        Xdd = np.linalg.solve(M, r.wrench_matrix(X, generalized=True) @ tau - C @ Xd - G)
        if self.winch == "ideal":
            l2dd = np.zeros_like(l2)
        else:
            drive = self.Kv * (self.Kp * (self.goal - l2) - l2d)
            l2dd = (drive + tau - self.Fv * l2d - self.Fs * np.tanh(l2d / 1e-3)) / self.B
        return Xd, Xdd, l2d, l2dd

    def step(self, n: int = 1) -> None:
        """Advance n steps of dt."""
        h = self.dt
        for _ in range(n):
            if self.winch == "ideal":
                self.l2d = (self.goal - self.l2) / h
                self.l2 = self.goal.copy()
                self.l2d[:] = 0.0
            s = (self.X, self.Xd, self.l2, self.l2d)
            k1 = self._deriv(*s)
            k2 = self._deriv(*(a + 0.5 * h * b for a, b in zip(s, k1)))
            k3 = self._deriv(*(a + 0.5 * h * b for a, b in zip(s, k2)))
            k4 = self._deriv(*(a + h * b for a, b in zip(s, k3)))
            self.X, self.Xd, self.l2, self.l2d = (
                a + h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4))
            self.t += h

    def energy(self) -> float:
        """Kinetic + gravity + elastic energy (J), for conservation checks (ideal winch, no damping)."""
        r = self.robot
        M, _, _ = r.dynamics(self.X, self.Xd)
        kin = 0.5 * self.Xd @ M @ self.Xd
        pot = r.mass * r.gravity * self.X[1 if r.planar else 2]
        stretch = np.maximum(r.cable_lengths(self.X) - self.l2, 0.0)
        return float(kin + pot + np.sum(0.5 * r.k_s / self.l2 * stretch**2))


class KinematicPlant:
    """Platform on non-elastic cables (zake2020): it follows the achieved cable velocities.

    ``p v_p = A_p^+ l_dot`` (A_p: cable rates from the platform twist in the platform frame, of the TRUE
    robot), integrated by the exponential map of eq. (33). The winches track their length goals as a
    first-order lag of time constant ``tau_s`` with a speed limit (a low-level controller's time response).

    :meth:`step` works in the platform frame: with ``l_p,i = R^T (a_i - t) - b_i`` and
    ``u_p,i = l_p,i / |l_p,i|``, ``A_p = -[u_p,i^T, (b_i x u_p,i)^T]`` (= J R_b with R_b = diag(R, R),
    one einsum with the constant ``[I; [b_i]x]``), and the least-squares twist comes from the normal
    equations, ``v_p = (A_p^T A_p)^-1 A_p^T l_dot``, equal to ``A_p^+ l_dot`` when A_p has full column rank
    (a pose inside the workspace; a singular system falls back to the pseudo-inverse). The unit vectors
    of the lengths computed at the end of a step serve the next one. :meth:`step_reference` is the
    pseudo-inverse path through the pose vector, kept for checks.
    """

    def __init__(self, robot, X0, dt: float = 1e-3, tau_s: float = 0.0, vmax: float | None = None):
        from stack import geometry as geo
        self._geo = geo
        self.robot = robot
        self.dt = float(dt)
        self.tau_s = float(tau_s)
        self.vmax = robot.winch.max_cable_speed_mps if vmax is None else float(vmax)
        self.T = geo.pose_vector_to_matrix(np.asarray(X0, float))
        self.l = robot.cable_lengths(self.X)
        self.goal = self.l.copy()
        self.t = 0.0
        self._A = np.asarray(robot.exit_points, float)
        self._B = np.asarray(robot.anchor_points, float)
        n = self._A.shape[0]
        G = np.zeros((n, 6, 3))                              # A_p,i = -G_i u_p,i, G_i = [I; [b_i]x]
        G[:, :3, :] = np.eye(3)
        for i, b in enumerate(self._B):
            G[i, 3:, :] = geo.skew(b)
        self._G = -G
        self._at = None                                      # (T, u_p) of the last length computation

    @property
    def X(self) -> np.ndarray:
        return self._geo.matrix_to_pose_vector(self.T)

    def set_goal(self, l_goal) -> None:
        g = np.asarray(l_goal, dtype=float)
        if g.shape != self.l.shape or not np.all(np.isfinite(g)):
            raise ValueError(f"cable length goal must be {self.l.shape} finite values")
        self.goal = g.copy()

    def _cable_rates(self) -> np.ndarray:
        err = self.goal - self.l
        l_dot = err / self.dt if self.tau_s <= 0.0 else err / max(self.tau_s, self.dt)
        peak = float(np.max(np.abs(l_dot)))
        if peak > self.vmax:
            l_dot *= self.vmax / peak
        return l_dot

    def _platform_cables(self, T) -> tuple[np.ndarray, np.ndarray]:
        """Unit vectors u_p (n, 3) in the platform frame and lengths l1 (n,) at the pose matrix T."""
        Lp = (self._A - T[:3, 3]) @ T[:3, :3] - self._B
        l1 = np.sqrt(np.einsum("ij,ij->i", Lp, Lp))
        return Lp / l1[:, None], l1

    def step(self, n: int = 1) -> None:
        """Advance n steps of dt (normal equations in the platform frame; see the class docstring)."""
        geo = self._geo
        for _ in range(n):
            l_dot = self._cable_rates()
            T = self.T
            at = self._at
            u_p = at[1] if at is not None and at[0] is T else self._platform_cables(T)[0]
            A_p = np.einsum("nkj,nj->nk", self._G, u_p)
            At = A_p.T
            try:
                v_p = np.linalg.solve(At @ A_p, At @ l_dot)
            except np.linalg.LinAlgError:
                v_p = np.linalg.pinv(A_p) @ l_dot
            T = T @ geo.se3_exp(v_p, self.dt)
            u_p, self.l = self._platform_cables(T)
            self.T, self._at = T, (T, u_p)
            self.t += self.dt

    def step_reference(self, n: int = 1) -> None:
        """Advance n steps of dt with the pseudo-inverse of A_p (through the pose vector X)."""
        geo = self._geo
        for _ in range(n):
            l_dot = self._cable_rates()
            X = self.X
            R = self.T[:3, :3]
            Rb = np.zeros((6, 6))
            Rb[:3, :3] = Rb[3:, 3:] = R
            A_p = self.robot.twist_jacobian(X) @ Rb
            v_p = np.linalg.pinv(A_p) @ l_dot
            self.T = self.T @ geo.se3_exp(v_p, self.dt)
            self.l = self.robot.cable_lengths(self.X)
            self.t += self.dt
