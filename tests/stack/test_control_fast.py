"""The plain-float hot paths of the control laws equal their numpy reference paths."""

import copy

import numpy as np
import pytest

from stack.control import DVS, Measurements
from stack.control.planar3 import Planar3
from stack.errors import NonFiniteInput
from stack.trajectory import Square


def _same_command(a, b, tol=1e-9):
    for name in ("l2_goal", "tau"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=tol, atol=tol, err_msg=name)
    assert a.clamped == b.clamped and a.flags == b.flags
    assert a.l_dot is None and b.l_dot is None
    assert set(a.info) == set(b.info) == {"e", "wrench"}
    for k in a.info:
        np.testing.assert_allclose(a.info[k], b.info[k], rtol=tol, atol=tol, err_msg=k)


def _pair(robot, traj, **kw):
    fast = DVS.from_config(robot, traj, **kw)
    ref = DVS.from_config(robot, traj, **kw)
    assert fast._fast is not None
    return fast, ref


@pytest.mark.parametrize("lag", [0.0, 0.03])
def test_dvs_fast_path_equals_the_reference_on_random_states(pisaro2, lag):
    r = pisaro2
    X0 = np.asarray(r.home_pose, float)
    sq = Square(center=tuple(X0 + np.array([0.105, 0.105, 0.0])), side_m=0.21, speed_mps=0.11, start_s=0.3)
    fast, ref = _pair(r, sq, winch_lag_s=lag)
    taken = []
    fast_step = fast._step_planar3
    fast._step_planar3 = lambda t, m: taken.append(fast_step(t, m)) or taken[-1]
    rng = np.random.default_rng(7)
    t = 0.0
    for k in range(400):
        t += rng.uniform(0.0, 0.03)                       # irregular ticks, some beyond max_dt
        Xs, Xsd, _ = sq.sample(t)
        X = Xs + rng.normal(0.0, [0.01, 0.01, 0.02])
        Xd = Xsd + rng.normal(0.0, 0.05, 3)
        m = Measurements(X=X, Xdot=Xd)
        a, b = fast.step(t, m), ref.step_reference(t, m)
        _same_command(a, b)
        np.testing.assert_allclose(fast.integral, ref.integral, rtol=1e-9, atol=1e-12)
        assert fast._clamped_prev == ref._clamped_prev and fast._t_prev == ref._t_prev
    assert len(taken) == 400 and all(c is not None for c in taken)      # the float path ran each tick


def test_dvs_fast_path_defers_to_the_reference_when_clamped(pisaro2):
    """Tensions out of bounds: the numpy path clamps (closest feasible) and freezes the integral."""
    far = Square(center=(0.0, -0.4, 0.0), side_m=0.01, speed_mps=0.01)
    fast, ref = _pair(pisaro2, far, integral_limit=[0.01] * 3)
    for k in range(5):
        m = Measurements(X=np.zeros(3), Xdot=np.zeros(3))
        a, b = fast.step(0.01 * k, m), ref.step_reference(0.01 * k, m)
        assert a.clamped and a.flags == ("tension",)
        _same_command(a, b)
        assert np.all(fast.integral == 0.0)
    # back in the workspace: both leave the clamped state the same way
    near = Square(center=(0.0, 0.0, 0.0))
    fast.trajectory = ref.trajectory = near
    for k in range(5, 10):
        m = Measurements(X=np.zeros(3), Xdot=np.zeros(3))
        _same_command(fast.step(0.01 * k, m), ref.step_reference(0.01 * k, m))
        np.testing.assert_array_equal(fast.integral, ref.integral)


def test_dvs_fast_path_accepts_lists_and_rejects_what_the_reference_rejects(pisaro2):
    sq = Square(center=(0.0, 0.0, 0.0))
    fast, ref = _pair(pisaro2, sq)
    _same_command(fast.step(0.0, Measurements(X=[0.001, 0.0, 0.0], Xdot=[0, 0, 0])),
                  ref.step_reference(0.0, Measurements(X=np.array([0.001, 0.0, 0.0]), Xdot=np.zeros(3))))
    for bad in (Measurements(X=np.array([0.0, np.nan, 0.0]), Xdot=np.zeros(3)),
                Measurements(X=np.zeros(3)),
                Measurements(X=np.zeros(2), Xdot=np.zeros(3))):
        state = copy.deepcopy((fast.integral, fast._t_prev))
        with pytest.raises(NonFiniteInput):
            fast.step(1.0, bad)
        np.testing.assert_array_equal(fast.integral, state[0])
        assert fast._t_prev == state[1]


def test_planar3_models_equal_the_robot_models(pisaro2):
    r = pisaro2
    p3 = Planar3(r)
    rng = np.random.default_rng(3)
    for _ in range(200):
        X = np.asarray(r.home_pose) + rng.uniform([-0.4, -0.3, -0.2], [0.4, 0.3, 0.2])
        Xd = rng.normal(0.0, 0.3, 3)
        l1, cols = p3.cables(X.tolist())
        np.testing.assert_allclose(l1, r.cable_lengths(X), rtol=1e-12)
        np.testing.assert_allclose(np.array(cols).T, r.wrench_matrix(X, generalized=True), atol=1e-12)
        np.testing.assert_allclose(p3.rates(X.tolist(), Xd.tolist()), r.jacobian(X) @ Xd, atol=1e-12)
        a = rng.normal(0.0, 2.0, 3)
        M, C, G = r.dynamics(X, Xd)
        np.testing.assert_allclose(p3.wrench(a.tolist()), M @ a + C @ Xd + G, rtol=1e-12)
        W = r.wrench_matrix(X, generalized=True)
        f = rng.normal(0.0, 20.0, 3)
        np.testing.assert_allclose(p3.solve(cols, f.tolist()), np.linalg.solve(W, f), rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError):
        Planar3(_spatial_stub())


def test_planar3_solve_refuses_a_singular_wrench_matrix():
    cols = [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (1.0, 1.0, 0.0)]           # rank 2
    assert Planar3.solve(cols, [1.0, 1.0, 0.0]) is None
    nearly = [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (1.0, 1.0, 1e-12)]       # cond ~ 1e12
    assert Planar3.solve(nearly, [1.0, 1.0, 0.0]) is None
    assert Planar3.solve([(2.0, 0.0, 0.0), (0.0, 4.0, 0.0), (0.0, 0.0, 8.0)], [2.0, 4.0, 8.0]) == [1.0, 1.0, 1.0]


def _spatial_stub():
    class Stub:
        planar = False
        n_cables = 8
    return Stub()
