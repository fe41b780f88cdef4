"""Rotations, pose parametrisations and rigid-body helpers.

Conventions (used across the project)
-------------------------------------
Planar robots move in a vertical plane of the world with coordinates (x, z), z up, gravity -z. The pose is
``X = (x, z, theta)``; the rotation ``R(theta) = [[c, -s], [s, c]]`` maps platform coordinates ``(px, pz)``
to world coordinates, so a positive theta turns the platform counterclockwise when x points right and z up.
Moments are the planar cross product ``r x f = r_x f_z - r_z f_x``. The planar S(phi) of begey2019 eq. (8)
is 1.

Spatial robots use ``X = (x, y, z, phi_x, phi_y, phi_z)``: the position of the platform frame origin in the
base frame and the XYZ Euler angles (rad) of ``R = Rx(phi_x) Ry(phi_y) Rz(phi_z)`` (ViSP's vpRxyzVector).
Then ``omega = S(phi) phi_dot`` (begey2019 eq. 8) with ``S = [e_x, Rx e_y, Rx Ry e_z]``, omega in the base
frame.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "skew", "rot_x", "rot_y", "rot_z", "rot_xyz", "euler_xyz_from_matrix", "s_matrix", "s_matrix_dot",
    "rot2", "axis_angle", "axis_angle_matrix", "theta_u", "homogeneous", "inv_homogeneous",
    "se3_exp", "pose_vector_to_matrix", "matrix_to_pose_vector",
]


def skew(w) -> np.ndarray:
    """Skew-symmetric matrix ``[w]x`` with ``[w]x v = w x v``."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot2(theta: float) -> np.ndarray:
    """Planar rotation matrix R(theta) (2x2)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def rot_xyz(phi) -> np.ndarray:
    """``R = Rx(phi_x) Ry(phi_y) Rz(phi_z)`` from XYZ Euler angles (rad)."""
    a, b, g = phi
    ca, sa, cb, sb, cg, sg = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(g), math.sin(g)
    return np.array([
        [cb * cg, -cb * sg, sb],
        [ca * sg + sa * sb * cg, ca * cg - sa * sb * sg, -sa * cb],
        [sa * sg - ca * sb * cg, sa * cg + ca * sb * sg, ca * cb],
    ])


def euler_xyz_from_matrix(R) -> np.ndarray:
    """Inverse of :func:`rot_xyz` (phi_y in [-pi/2, pi/2])."""
    sb = max(-1.0, min(1.0, float(R[0, 2])))
    b = math.asin(sb)
    if abs(sb) < 1.0 - 1e-12:
        a = math.atan2(-R[1, 2], R[2, 2])
        g = math.atan2(-R[0, 1], R[0, 0])
    else:  # gimbal lock: put everything on phi_x
        a = math.atan2(R[2, 1], R[1, 1])
        g = 0.0
    return np.array([a, b, g])


def s_matrix(phi) -> np.ndarray:
    """S(phi) of begey2019 eq. (8) for XYZ Euler angles: ``omega = S(phi) phi_dot`` (base frame)."""
    a, b = phi[0], phi[1]
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    return np.array([[1.0, 0.0, sb], [0.0, ca, -sa * cb], [0.0, sa, ca * cb]])


def s_matrix_dot(phi, phi_dot) -> np.ndarray:
    """Time derivative of :func:`s_matrix` along ``phi_dot``."""
    a, b = phi[0], phi[1]
    ad, bd = phi_dot[0], phi_dot[1]
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    return np.array([
        [0.0, 0.0, cb * bd],
        [0.0, -sa * ad, -ca * cb * ad + sa * sb * bd],
        [0.0, ca * ad, -sa * cb * ad - ca * sb * bd],
    ])


def axis_angle_matrix(axis, angle: float) -> np.ndarray:
    """Rotation of ``angle`` (rad) about ``axis`` (normalised here), Rodrigues' formula."""
    u = np.asarray(axis, dtype=float)
    n = np.linalg.norm(u)
    if n == 0.0:
        return np.eye(3)
    u = u / n
    K = skew(u)
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def theta_u(R) -> np.ndarray:
    """Axis-angle vector ``theta * u`` of a rotation matrix (theta in [0, pi])."""
    R = np.asarray(R, dtype=float)
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    c = max(-1.0, min(1.0, 0.5 * (r00 + r11 + r22 - 1.0)))
    theta = math.acos(c)
    w0, w1, w2 = r21 - r12, r02 - r20, r10 - r01
    s = math.sin(theta)
    if s > 1e-6:
        k = theta / (2.0 * s)
        return np.array([k * w0, k * w1, k * w2])
    if theta < 1e-3:  # small angle: theta u ~ vee(R - R^T)/2
        return np.array([0.5 * w0, 0.5 * w1, 0.5 * w2])
    # theta close to pi: axis from the symmetric part
    w = np.array([w0, w1, w2])
    M = 0.5 * (R + np.eye(3))
    i = int(np.argmax(np.diag(M)))
    u = M[:, i] / math.sqrt(max(M[i, i], 1e-15))
    if w @ u < 0.0:
        u = -u
    return theta * u / np.linalg.norm(u)


def axis_angle(R) -> tuple[np.ndarray, float]:
    """Unit axis and angle (rad) of a rotation matrix."""
    tu = theta_u(R)
    th = float(np.linalg.norm(tu))
    if th == 0.0:
        return np.array([0.0, 0.0, 1.0]), 0.0
    return tu / th, th


def homogeneous(R, t) -> np.ndarray:
    """4x4 homogeneous transform from a rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def inv_homogeneous(T) -> np.ndarray:
    """Inverse of a 4x4 rigid transform."""
    R = T[:3, :3]
    t = T[:3, 3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ t
    return Ti


def se3_exp(v, dt: float) -> np.ndarray:
    """``exp([v] dt)`` for a twist ``v = (v, w)`` expressed in the moving frame (zake2020 eq. 33).

    ``T_{i+1} = T_i @ se3_exp(v, dt)`` integrates a constant body-frame twist over ``dt``. With
    ``K = [w dt]x`` and ``th = |w dt|``: ``R = I + A K + B K^2``, ``V = I + B K + C K^2``,
    ``A = sin(th) / th``, ``B = (1 - cos(th)) / th^2``, ``C = (1 - A) / th^2`` (first order below
    th = 1e-9), ``T = [R, V v dt; 0, 1]``. Computed on floats (a 6-vector: numpy per-call overhead
    would dominate).
    """
    vx, vy, vz, wx, wy, wz = np.asarray(v, dtype=float).tolist()
    dt = float(dt)
    px, py, pz = vx * dt, vy * dt, vz * dt
    wx, wy, wz = wx * dt, wy * dt, wz * dt
    th = math.sqrt(wx * wx + wy * wy + wz * wz)
    if th < 1e-9:
        ra, rb, va, vb = 1.0, 0.0, 0.5, 0.0
    else:
        A = math.sin(th) / th
        B = (1.0 - math.cos(th)) / th**2
        ra, rb, va, vb = A, B, B, (1.0 - A) / th**2
    # K^2 = w w^T - |w|^2 I, its entries as (K @ K) sums them
    k00, k11, k22 = -wz * wz - wy * wy, -wz * wz - wx * wx, -wy * wy - wx * wx
    k01, k02, k12 = wy * wx, wz * wx, wz * wy
    R = ((1.0 + rb * k00, -ra * wz + rb * k01, ra * wy + rb * k02),
         (ra * wz + rb * k01, 1.0 + rb * k11, -ra * wx + rb * k12),
         (-ra * wy + rb * k02, ra * wx + rb * k12, 1.0 + rb * k22))
    V = ((1.0 + vb * k00, -va * wz + vb * k01, va * wy + vb * k02),
         (va * wz + vb * k01, 1.0 + vb * k11, -va * wx + vb * k12),
         (-va * wy + vb * k02, va * wx + vb * k12, 1.0 + vb * k22))
    t = [r0 * px + r1 * py + r2 * pz for r0, r1, r2 in V]
    return np.array([[R[0][0], R[0][1], R[0][2], t[0]],
                     [R[1][0], R[1][1], R[1][2], t[1]],
                     [R[2][0], R[2][1], R[2][2], t[2]],
                     [0.0, 0.0, 0.0, 1.0]])


def _se3_exp_reference(v, dt: float) -> np.ndarray:
    """:func:`se3_exp` on numpy arrays (the same formulas), kept for checks."""
    v = np.asarray(v, dtype=float)
    rho, w = v[:3] * dt, v[3:] * dt
    th = float(np.linalg.norm(w))
    K = skew(w)
    if th < 1e-9:
        R = np.eye(3) + K
        V = np.eye(3) + 0.5 * K
    else:
        A = math.sin(th) / th
        B = (1.0 - math.cos(th)) / th**2
        Cc = (1.0 - A) / th**2
        R = np.eye(3) + A * K + B * (K @ K)
        V = np.eye(3) + B * K + Cc * (K @ K)
    return homogeneous(R, V @ rho)


def pose_vector_to_matrix(p) -> np.ndarray:
    """(x, y, z, phi_x, phi_y, phi_z) with XYZ Euler angles (rad) -> 4x4."""
    return homogeneous(rot_xyz(p[3:6]), p[:3])


def matrix_to_pose_vector(T) -> np.ndarray:
    """4x4 -> (x, y, z, phi_x, phi_y, phi_z) with XYZ Euler angles (rad)."""
    return np.concatenate([T[:3, 3], euler_xyz_from_matrix(T[:3, :3])])
