"""2.5D visual servoing features and their interaction matrix (zake2020 II-B, eq. 9-15, 34).

Features (papers/NOTES.md, after Chaumette & Malis 2000)::

    s = (c*t_c, x_o, y_o, (theta u)_z)    with  c*M_c = c*M_o (cM_o)^-1
    s* = (0, 0, 0, x_o*, y_o*, 0)

where ``(x_o, y_o)`` are the normalised image coordinates of the object's centre point and
``theta u`` the axis-angle vector of ``c*R_c``. ``s_dot = L_s v_c`` for the camera twist ``v_c = (v, w)``
expressed in the current camera frame, with (eq. 9-12, erratum of eq. 12 applied)::

    L_s = [[c*R_c, 0], [L_v / Z, L_vw]]
    L_w = I + (theta/2) [u]x + (1 - sinc(theta) / sinc^2(theta/2)) [u]x^2

``Z`` is the depth of the object centre point in the camera frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError
from .geometry import homogeneous, inv_homogeneous, matrix_to_pose_vector, rot_xyz, skew, theta_u

__all__ = ["features", "desired_features", "interaction_matrix", "L_omega", "adjoint", "AdaptiveGain",
           "centre_point", "TagSetup", "tag_setup"]


def centre_point(cMo) -> np.ndarray:
    """Normalised image coordinates (x, y) of the object frame origin."""
    t = np.asarray(cMo, float)[:3, 3]
    return t[:2] / t[2]


def features(cMo, cdMo, o=None) -> np.ndarray:
    """Current feature vector s (6,) from the measured object pose and centre point.

    Parameters
    ----------
    cMo : (4, 4) object pose in the current camera frame
    cdMo : (4, 4) object pose in the desired camera frame
    o : (2,) measured normalised image coordinates of the centre; default: from cMo
    """
    cdMc = np.asarray(cdMo, float) @ inv_homogeneous(np.asarray(cMo, float))
    xo = centre_point(cMo) if o is None else np.asarray(o, float)
    tu = theta_u(cdMc[:3, :3])
    return np.array([cdMc[0, 3], cdMc[1, 3], cdMc[2, 3], xo[0], xo[1], tu[2]])


def desired_features(cdMo) -> np.ndarray:
    """s* = (0, 0, 0, x_o*, y_o*, 0)."""
    xo = centre_point(cdMo)
    return np.array([0.0, 0.0, 0.0, xo[0], xo[1], 0.0])


def _sinc(x: float) -> float:
    return 1.0 if abs(x) < 1e-8 else math.sin(x) / x


def L_omega(R) -> np.ndarray:
    """Interaction matrix of theta u (from c*R_c) w.r.t. the camera angular velocity (eq. 12, corrected)."""
    tu = theta_u(R)
    th = float(np.linalg.norm(tu))
    if th < 1e-12:
        return np.eye(3)
    U = skew(tu / th)
    return np.eye(3) + 0.5 * th * U + (1.0 - _sinc(th) / _sinc(0.5 * th) ** 2) * (U @ U)


def interaction_matrix(cMo, cdMo, o=None, Z=None) -> np.ndarray:
    """L_s (6x6) of eq. (9)-(12) at the current measurement."""
    cMo = np.asarray(cMo, float)
    cdMc = np.asarray(cdMo, float) @ inv_homogeneous(cMo)
    x, y = centre_point(cMo) if o is None else np.asarray(o, float)
    Z = float(cMo[2, 3]) if Z is None else float(Z)
    L = np.zeros((6, 6))
    L[:3, :3] = cdMc[:3, :3]
    iz = 1.0 / Z
    L[3] = [-iz, 0.0, x * iz, x * y, -(1.0 + x * x), y]
    L[4] = [0.0, -iz, y * iz, 1.0 + y * y, -x * y, -x]
    L[5, 3:] = L_omega(cdMc[:3, :3])[2]
    return L


def adjoint(pTc) -> np.ndarray:
    """A_d of eq. (15): platform twist (platform frame) = A_d @ camera twist (camera frame)."""
    R = np.asarray(pTc, float)[:3, :3]
    t = np.asarray(pTc, float)[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[:3, 3:] = skew(t) @ R
    A[3:, 3:] = R
    return A


class AdaptiveGain:
    """zake2020 eq. (34) with the erratum of papers/NOTES.md (as ViSP's vpAdaptiveGain)::

        lambda(x) = (lambda_0 - lambda_inf) exp(-(slope_0 / (lambda_0 - lambda_inf)) x) + lambda_inf

    with ``x = ||e||_2`` (the paper's choice).
    """

    def __init__(self, lambda_0: float, lambda_inf: float, slope_0: float):
        if not lambda_0 > lambda_inf > 0.0:
            raise ValueError("need lambda_0 > lambda_inf > 0")
        self.l0, self.linf, self.slope = float(lambda_0), float(lambda_inf), float(slope_0)

    def __call__(self, x: float) -> float:
        d = self.l0 - self.linf
        return d * math.exp(-(self.slope / d) * x) + self.linf


@dataclass(frozen=True)
class TagSetup:
    """The eye-in-hand servo task of a robot description (zake2020 VI-D).

    pTc : camera pose in the platform frame (hand-eye); bTo : the tag in the base frame;
    cdMo : the tag in the desired camera frame; cMo_init : the tag seen from the initial pose;
    X_init : the initial platform pose (x, y, z, XYZ angles) that cMo_init implies.
    """

    pTc: np.ndarray
    bTo: np.ndarray
    cdMo: np.ndarray
    cMo_init: np.ndarray
    X_init: np.ndarray


def _pose(v) -> np.ndarray:
    v = np.asarray(v, float)
    return homogeneous(rot_xyz(np.radians(v[3:])), v[:3])


def tag_setup(robot) -> TagSetup:
    """The servo task from ``[camera]`` (hand_eye_m, hand_eye_rxyz_deg, tag_pose_m_deg) and
    ``[control.vs25d]`` (desired_tag_pose_m_deg, initial_tag_pose_m_deg); ConfigError names what is missing."""
    cam = robot.config.get("camera") or {}
    vs = (robot.config.get("control") or {}).get("vs25d") or {}
    src = getattr(robot, "source", "<robot>")
    for table, key, have in (("camera", "hand_eye_m", cam), ("camera", "hand_eye_rxyz_deg", cam),
                             ("camera", "tag_pose_m_deg", cam), ("control.vs25d", "desired_tag_pose_m_deg", vs),
                             ("control.vs25d", "initial_tag_pose_m_deg", vs)):
        if have.get(key) is None:
            raise ConfigError(src, f"{table}.{key}", "a value (the eye-in-hand servo task needs it)")
    pTc = homogeneous(rot_xyz(np.radians(cam["hand_eye_rxyz_deg"])), cam["hand_eye_m"])
    bTo = _pose(cam["tag_pose_m_deg"])
    cdMo = _pose(vs["desired_tag_pose_m_deg"])
    cMo_init = _pose(vs["initial_tag_pose_m_deg"])
    bTp_init = bTo @ inv_homogeneous(cMo_init) @ inv_homogeneous(pTc)
    return TagSetup(pTc, bTo, cdMo, cMo_init, matrix_to_pose_vector(bTp_init))
