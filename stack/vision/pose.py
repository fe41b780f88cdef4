"""Planar end-effector pose of PiSaRo2 from the 4 ordered LED centroids.

Frames
------
- LED frame L: origin at the end-effector origin, X_L along the local px axis, Y_L along the local pz
  axis, Z_L = X_L x Y_L, which for a planar pose is world -y, i.e. toward the camera. The LEDs lie
  at ``(px, pz, 0)`` in L (model order of :mod:`stack.vision.leds`).
- ``cv2.SOLVEPNP_IPPE_SQUARE`` requires the object points ``(-a, a, 0), (a, a, 0), (a, -a, 0),
  (-a, -a, 0)``; these are LEDs ``1, 0, 3, 2`` (:data:`IPPE_ORDER`).
- ``T_wl = T_wc T_cl`` with ``T_wc`` the inverse of the camera extrinsics. For a planar pose
  ``R_wl = [[c, -s, 0], [0, 0, -1], [s, c, 0]]``, so ``x = t_wl[0]``, ``z = t_wl[2]`` and
  ``theta = atan2(R_20 - R_01, R_00 + R_21)`` (the in-plane rotation, robust to small tilts).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stack.errors import NonFiniteInput
from stack.vision.camera import CameraModel
from stack.vision.leds import led_points_local

#: LED indices in the corner order required by SOLVEPNP_IPPE_SQUARE.
IPPE_ORDER = (1, 0, 3, 2)


def square_object_points(side_m: float) -> np.ndarray:
    """Corners of a square of side ``side_m`` (m) in the order SOLVEPNP_IPPE_SQUARE requires.

    Also the corner order of cv2.aruco markers (top-left, top-right, bottom-right, bottom-left,
    with the square frame's y up and z out of the square toward the viewer). Shape (4, 3).
    """
    a = 0.5 * float(side_m)
    return np.array([[-a, a, 0.0], [a, a, 0.0], [a, -a, 0.0], [-a, -a, 0.0]])


def homogeneous(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a rotation (3x3) and a translation (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t).reshape(3)
    return T


@dataclass(frozen=True)
class PlanarPose:
    """End-effector pose from one frame.

    Attributes
    ----------
    X : ndarray, shape (3,)
        Planar pose ``(x m, z m, theta rad)``.
    R_wl, t_wl : ndarray, shapes (3, 3) and (3,)
        LED (end-effector) frame in the world frame (m); ``T_wl`` is the 4x4 form.
    R_cl, t_cl : ndarray, shapes (3, 3) and (3,)
        LED frame in the camera frame (m), the PnP solution; ``T_cl`` is the 4x4 form.
    """

    X: np.ndarray
    R_wl: np.ndarray
    t_wl: np.ndarray
    R_cl: np.ndarray
    t_cl: np.ndarray

    @property
    def T_wl(self) -> np.ndarray:
        """LED frame in the world frame, 4x4 homogeneous."""
        return homogeneous(self.R_wl, self.t_wl)

    @property
    def T_cl(self) -> np.ndarray:
        """LED frame in the camera frame, 4x4 homogeneous."""
        return homogeneous(self.R_cl, self.t_cl)

    @property
    def out_of_plane_m(self) -> float:
        """World y of the end-effector origin (m): 0 for a perfect planar fit."""
        return float(self.t_wl[1])

    @property
    def tilt_rad(self) -> float:
        """Angle between the LED-frame normal and world -y (rad): 0 for a perfect planar fit."""
        return math.acos(max(-1.0, min(1.0, -float(self.R_wl[1, 2]))))


class LedPoseEstimator:
    """PnP on the 4 ordered LED centroids, then projection onto the robot's plane.

    Parameters
    ----------
    camera : CameraModel
        Intrinsics, distortion and extrinsics of the eye-to-hand camera.
    led_side_m : float
        Side of the LED square (m).
    method : {"ippe_square", "iterative"}
        ``"ippe_square"``: ``cv2.undistortPoints`` then ``cv2.solvePnP(SOLVEPNP_IPPE_SQUARE)`` on
        normalised coordinates (the fast path). ``"iterative"``: ``cv2.solvePnP(SOLVEPNP_ITERATIVE)``
        with K and distortion (the benchmark baseline).

    Notes
    -----
    Solver cost on the 4 LED points on the project's 2-core machine (medians, same exact-point
    accuracy): ``SOLVEPNP_IPPE_SQUARE`` on normalised points about 10 us (+ 1.4 us for
    ``undistortPoints``), with K and distortion passed instead about 12 us, ``SOLVEPNP_IPPE`` about
    22 us, ``SOLVEPNP_ITERATIVE`` warm-started from the previous pose (``useExtrinsicGuess``) about
    25 us, ``SOLVEPNP_ITERATIVE`` cold about 60 us. IPPE_SQUARE is closed-form, so a warm start has
    nothing to gain, and one 6-DOF Gauss-Newton step in plain Python floats (4 residual pairs, a 6x6
    normal system solved by Cholesky) took about 30 us, three times the whole IPPE_SQUARE call.
    """

    def __init__(self, camera: CameraModel, led_side_m: float, method: str = "ippe_square"):
        import cv2

        if method not in ("ippe_square", "iterative"):
            raise ValueError(f"method must be 'ippe_square' or 'iterative', not {method!r}")
        if not led_side_m > 0:
            raise ValueError("led_side_m must be positive (m)")
        self.camera = camera
        self.led_side_m = float(led_side_m)
        self.method = method
        self._flag = cv2.SOLVEPNP_IPPE_SQUARE if method == "ippe_square" else cv2.SOLVEPNP_ITERATIVE
        self._obj = square_object_points(led_side_m)
        self._ippe_idx = np.array(IPPE_ORDER, dtype=np.intp)
        loc = led_points_local(led_side_m)
        self._obj_model = np.zeros((4, 3))
        self._obj_model[:, :2] = loc
        self._K = camera.K
        self._dist = camera.dist
        self._eye = np.eye(3)
        T_wc = camera.T_wc
        self._R_wc = T_wc[:3, :3].copy()
        self._t_wc = T_wc[:3, 3].copy()

    def solve_camera(self, points_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotation ``R_cl`` (3x3) and translation ``t_cl`` (3,) (m) of the LED frame in the camera.

        Parameters
        ----------
        points_px : array_like, shape (4, 2)
            Distorted pixel centroids in LED model order.

        Raises
        ------
        NonFiniteInput
            If a centroid is NaN or infinite, or the solver returns a non-finite pose.
        """
        import cv2

        pts = np.asarray(points_px, dtype=np.float64).reshape(4, 2)
        if not cv2.checkRange(pts)[0]:                    # False on NaN or infinity
            raise NonFiniteInput("LED centroids must be finite")
        if self.method == "ippe_square":
            # IPPE's square frame has the axes of L: only the point order changes.
            norm = cv2.undistortPoints(pts[self._ippe_idx], self._K, self._dist)
            ok, rvec, tvec = cv2.solvePnP(self._obj, norm, self._eye, None, flags=self._flag)
        else:
            ok, rvec, tvec = cv2.solvePnP(self._obj_model, pts, self._K, self._dist, flags=self._flag)
        if not ok or not (cv2.checkRange(rvec)[0] and cv2.checkRange(tvec)[0]):
            raise NonFiniteInput("solvePnP found no finite pose")
        R_cl = cv2.Rodrigues(rvec)[0]
        t_cl = tvec.reshape(3)
        return R_cl, t_cl

    def estimate(self, points_px: np.ndarray) -> PlanarPose:
        """Planar pose ``X = (x, z, theta)`` from the 4 ordered LED centroids (px)."""
        R_cl, t_cl = self.solve_camera(points_px)
        R_wl = self._R_wc @ R_cl
        t_wl = self._R_wc @ t_cl + self._t_wc
        (r00, r01, _), _, (r20, r21, _) = R_wl.tolist()
        theta = math.atan2(r20 - r01, r00 + r21)
        X = np.array([t_wl[0], t_wl[2], theta])
        return PlanarPose(X=X, R_wl=R_wl, t_wl=t_wl, R_cl=R_cl, t_cl=t_cl)
