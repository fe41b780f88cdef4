"""Kinematics, Jacobians and dynamics against finite differences and first principles."""

import math

import numpy as np
import pytest

from stack import geometry as geo
from stack.errors import ConvergenceError


def random_pose(robot, rng, spread=1.0):
    X = np.array(robot.home_pose, float)
    if robot.planar:
        X += spread * rng.uniform([-0.4, -0.35, -0.2], [0.4, 0.35, 0.2])
    else:
        X += spread * rng.uniform([-0.25, -0.25, -0.2, -0.4, -0.4, -0.6], [0.25, 0.25, 0.3, 0.4, 0.4, 0.6])
    return X


def test_jacobian_matches_finite_differences(any_robot):
    r = any_robot
    rng = np.random.default_rng(1)
    for _ in range(20):
        X = random_pose(r, rng)
        J = r.jacobian(X)
        h = 1e-6
        Jn = np.column_stack([(r.cable_lengths(X + h * e) - r.cable_lengths(X - h * e)) / (2 * h)
                              for e in np.eye(r.dof)])
        np.testing.assert_allclose(J, Jn, atol=1e-7)


def test_twist_jacobian_matches_rigid_motion(acrobot):
    """J maps a base-frame twist (v, omega) to l1_dot: move the platform by that twist and compare."""
    r = acrobot
    rng = np.random.default_rng(2)
    for _ in range(10):
        X = random_pose(r, rng)
        v = rng.normal(size=6)
        T = geo.pose_vector_to_matrix(X)
        h = 1e-6
        def moved(s):
            Rw = geo.axis_angle_matrix(v[3:], s * np.linalg.norm(v[3:]))
            T2 = np.eye(4)
            T2[:3, :3] = Rw @ T[:3, :3]
            T2[:3, 3] = T[:3, 3] + s * v[:3]
            return r.cable_lengths(geo.matrix_to_pose_vector(T2))
        num = (moved(h) - moved(-h)) / (2 * h)
        np.testing.assert_allclose(r.twist_jacobian(X) @ v, num, atol=1e-6)


def test_s_matrix_gives_the_rotation_rate():
    rng = np.random.default_rng(3)
    for _ in range(20):
        phi = rng.uniform(-1.0, 1.0, 3)
        phid = rng.normal(size=3)
        h = 1e-6
        Rdot = (geo.rot_xyz(phi + h * phid) - geo.rot_xyz(phi - h * phid)) / (2 * h)
        W = Rdot @ geo.rot_xyz(phi).T
        w = np.array([W[2, 1], W[0, 2], W[1, 0]])
        np.testing.assert_allclose(geo.s_matrix(phi) @ phid, w, atol=1e-7)
        Sd = (geo.s_matrix(phi + h * phid) - geo.s_matrix(phi - h * phid)) / (2 * h)
        np.testing.assert_allclose(geo.s_matrix_dot(phi, phid), Sd, atol=1e-7)


def test_euler_round_trip_and_theta_u():
    rng = np.random.default_rng(4)
    for _ in range(50):
        phi = rng.uniform([-3, -1.5, -3], [3, 1.5, 3])
        np.testing.assert_allclose(geo.rot_xyz(geo.euler_xyz_from_matrix(geo.rot_xyz(phi))), geo.rot_xyz(phi),
                                   atol=1e-10)
        ax = rng.normal(size=3)
        ang = rng.uniform(0, math.pi - 1e-3)
        R = geo.axis_angle_matrix(ax, ang)
        np.testing.assert_allclose(geo.theta_u(R), ang * ax / np.linalg.norm(ax), atol=1e-8)
    # near pi
    R = geo.axis_angle_matrix([0, 1, 1], math.pi - 1e-9)
    tu = geo.theta_u(R)
    np.testing.assert_allclose(geo.axis_angle_matrix(tu, np.linalg.norm(tu)), R, atol=1e-6)


def test_se3_exp_integrates_a_body_twist():
    v = np.array([0.1, -0.2, 0.3, 0.4, 0.1, -0.5])
    T = np.eye(4)
    for _ in range(1000):
        T = T @ geo.se3_exp(v, 1e-3)
    np.testing.assert_allclose(T, geo.se3_exp(v, 1.0), atol=1e-9)


def test_ik_fk_round_trip(any_robot):
    r = any_robot
    rng = np.random.default_rng(5)
    for _ in range(15):
        X = random_pose(r, rng)
        guess = X + rng.normal(scale=0.02, size=r.dof)
        Xf = r.forward_kinematics(r.cable_lengths(X), guess=guess)
        np.testing.assert_allclose(r.cable_lengths(Xf), r.cable_lengths(X), atol=1e-6)
        np.testing.assert_allclose(Xf, X, atol=1e-5)


def test_fk_reports_non_convergence(pisaro2):
    with pytest.raises(ConvergenceError, match="did not converge"):
        pisaro2.forward_kinematics([0.05, 0.05, 0.05])


def test_elastostatic_round_trip(pisaro2):
    r = pisaro2
    rng = np.random.default_rng(6)
    for _ in range(10):
        X = random_pose(r, rng, 0.8)
        X[2] = 0.0
        tau = r.static_tensions(X)
        l2 = r.free_lengths(X, tau)
        assert np.all(l2 < r.cable_lengths(X))   # stretched cables
        np.testing.assert_allclose(r.elastostatic_pose(l2, guess=X + 0.01), X, atol=1e-6)


def test_wrench_matrix_is_minus_J_transpose(any_robot):
    r = any_robot
    X = random_pose(r, np.random.default_rng(7))
    np.testing.assert_allclose(r.wrench_matrix(X), -r.twist_jacobian(X).T)
    np.testing.assert_allclose(r.wrench_matrix(X, generalized=True), -r.jacobian(X).T)
    # a tension pulls the anchor point towards its exit point
    u = r.unit_vectors(X)
    np.testing.assert_allclose(r.wrench_matrix(X)[: r.dim].T, u)


def test_planar_jacobian_by_hand(pisaro2):
    r = pisaro2
    X = np.array([0.1, -0.05, 0.2])
    c, s = math.cos(0.2), math.sin(0.2)
    i = 1
    b = r.anchor_points[i]
    rb = np.array([c * b[0] - s * b[1], s * b[0] + c * b[1]])
    L = r.exit_points[i] - X[:2] - rb
    u = L / np.linalg.norm(L)
    expected = -np.array([u[0], u[1], rb[0] * u[1] - rb[1] * u[0]])
    np.testing.assert_allclose(r.jacobian(X)[i], expected)


def test_spatial_dynamics_match_newton_euler(acrobot):
    """S^T (I_g omega_dot + omega x I_g omega) = rotational rows of M X_ddot + C X_dot (eq. 11-13)."""
    r = acrobot
    rng = np.random.default_rng(8)
    for _ in range(10):
        X = random_pose(r, rng)
        Xd = rng.normal(size=6)
        Xdd = rng.normal(size=6)
        M, C, G = r.dynamics(X, Xd)
        h = 1e-5

        def omega(t):
            phi = X[3:] + t * Xd[3:] + 0.5 * t * t * Xdd[3:]
            return geo.s_matrix(phi) @ (Xd[3:] + t * Xdd[3:])

        w = omega(0.0)
        wd = (omega(h) - omega(-h)) / (2 * h)
        R = geo.rot_xyz(X[3:])
        Ig = R @ r.inertia @ R.T
        torque = Ig @ wd + np.cross(w, Ig @ w)
        lhs = M @ Xdd + C @ Xd
        np.testing.assert_allclose(lhs[3:], geo.s_matrix(X[3:]).T @ torque, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(lhs[:3], r.mass * Xdd[:3])
        np.testing.assert_allclose(G, [0, 0, r.mass * r.gravity, 0, 0, 0])


def test_mdot_minus_2c_is_skew_symmetric(acrobot):
    r = acrobot
    rng = np.random.default_rng(9)
    for _ in range(10):
        X = random_pose(r, rng)
        Xd = rng.normal(size=6)
        h = 1e-6
        Mdot = (r.dynamics(X + h * Xd, Xd)[0] - r.dynamics(X - h * Xd, Xd)[0]) / (2 * h)
        N = Mdot - 2 * r.dynamics(X, Xd)[1]
        np.testing.assert_allclose(N, -N.T, atol=1e-6)
        assert np.abs(N).max() > 1e-6   # not trivially zero


def test_planar_dynamics(pisaro2):
    M, C, G = pisaro2.dynamics(np.zeros(3), np.ones(3))
    np.testing.assert_allclose(M, np.diag([3.2, 3.2, 0.035]))
    np.testing.assert_allclose(C, 0.0)
    np.testing.assert_allclose(G, [0.0, 3.2 * 9.81, 0.0])


def test_cable_model_and_position_loop(pisaro2):
    from stack.cable import PositionLoopModel, free_length, tension
    np.testing.assert_allclose(tension([1.0, 1.0], [0.99, 1.01], 500.0), [500.0 / 0.99 * 0.01, 0.0])
    np.testing.assert_allclose(free_length(1.0, 5.0, 500.0), 1.0 / 1.01)
    # damping never makes a taut cable push
    assert tension([1.0], [0.999], 500.0, l1_dot=[-10.0], c_s=5.0)[0] == 0.0
    w = pisaro2.winch
    loop = PositionLoopModel(w.B, w.Kp, Fv=0.0)
    assert loop.damping_ratio == pytest.approx(1 / math.sqrt(2))   # eq. (26)
    assert loop.natural_frequency == pytest.approx(math.sqrt(2) * w.Kp)
    assert loop.overshoot() == pytest.approx(0.0432, abs=1e-3)
    assert abs(loop.frequency_response(loop.bandwidth_hz())) == pytest.approx(1 / math.sqrt(2))


def test_planar_cable_lengths_equal_the_array_formula(pisaro2):
    """The plain-float planar path of ``Robot.cable_lengths`` against ``|A_i - (t + R b_i)|`` with numpy, over
    poses across the workspace, and a NaN pose taking the array path (NaN lengths, no exception)."""
    r = pisaro2
    rng = np.random.default_rng(7)
    for _ in range(200):
        X = r.home_pose + rng.uniform([-0.4, -0.4, -1.0], [0.4, 0.4, 1.0])
        ref = np.linalg.norm(r.exit_points - (X[:2] + r.anchor_points @ geo.rot2(X[2]).T), axis=1)
        got = r.cable_lengths(X)
        assert got.shape == (r.n_cables,)
        np.testing.assert_allclose(got, ref, rtol=1e-13, atol=0.0)
        np.testing.assert_allclose(r.cable_lengths(list(X)), ref, rtol=1e-13, atol=0.0)
    with np.errstate(invalid="ignore"):
        assert np.all(np.isnan(r.cable_lengths(np.array([np.nan, 1.0, 0.0]))))
        assert np.all(np.isnan(r.cable_lengths(np.array([0.0, 1.0, np.nan]))))
