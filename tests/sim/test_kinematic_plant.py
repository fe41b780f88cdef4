"""sim.physics.KinematicPlant: the normal-equation step equals the pseudo-inverse reference step."""

import numpy as np
import pytest

from sim.experiments import acrobot_setup
from sim.physics import KinematicPlant
from stack import geometry as geo


@pytest.mark.parametrize("tau_s", [0.0, 0.01])
def test_step_equals_the_pseudo_inverse_reference(acrobot, tau_s):
    X0 = acrobot_setup(acrobot)[4]
    fast = KinematicPlant(acrobot, X0, dt=1e-3, tau_s=tau_s)
    ref = KinematicPlant(acrobot, X0, dt=1e-3, tau_s=tau_s)
    rng = np.random.default_rng(5)
    g0 = fast.goal.copy()
    for k in range(60):
        goal = g0 + rng.normal(0.0, 5e-3, g0.shape)     # large steps: the speed limit clamps some
        fast.set_goal(goal)
        ref.set_goal(goal)
        fast.step(5)
        ref.step_reference(5)
        np.testing.assert_allclose(fast.T, ref.T, rtol=0, atol=1e-10)
        np.testing.assert_allclose(fast.l, ref.l, rtol=0, atol=1e-10)
        assert fast.t == pytest.approx(ref.t)
    assert np.abs(fast.X - X0).max() > 1e-3             # it moved
    np.testing.assert_allclose(fast.l, acrobot.cable_lengths(fast.X), atol=1e-12)


def test_step_follows_the_cable_rates(acrobot):
    """One step moves the cables by l_dot dt to first order (the cable rates of the achieved twist)."""
    X0 = acrobot_setup(acrobot)[4]
    plant = KinematicPlant(acrobot, X0, dt=1e-3)
    l0 = plant.l.copy()
    dl = 1e-5 * acrobot.jacobian(X0) @ np.array([1.0, -0.5, 0.3, 0.02, -0.01, 0.03])   # a feasible motion
    plant.set_goal(l0 + dl)
    plant.step()
    np.testing.assert_allclose(plant.l - l0, dl, atol=1e-9)


def test_an_externally_set_pose_is_used(acrobot):
    X0 = acrobot_setup(acrobot)[4]
    a = KinematicPlant(acrobot, X0)
    b = KinematicPlant(acrobot, X0)
    a.step(3)
    moved = X0 + np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.02])
    for p in (a, b):
        p.T = geo.pose_vector_to_matrix(moved)
        p.l = acrobot.cable_lengths(moved)
        p.set_goal(p.l + 1e-4)
    a.step(2)
    b.step_reference(2)
    np.testing.assert_allclose(a.T, b.T, atol=1e-10)


def test_se3_exp_equals_its_reference():
    rng = np.random.default_rng(1)
    for _ in range(500):
        v = rng.normal(0.0, 1.0, 6) * 10.0 ** rng.uniform(-12, 1)
        dt = rng.uniform(0.0, 0.1)
        np.testing.assert_allclose(geo.se3_exp(v, dt), geo._se3_exp_reference(v, dt), rtol=0, atol=1e-14)
    np.testing.assert_array_equal(geo.se3_exp([0, 0, 0, 0, 0, 0], 1.0), np.eye(4))
    T = geo.se3_exp([0.0, 0.0, 0.0, 0.0, 0.0, np.pi / 2], 1.0)        # quarter turn about z
    np.testing.assert_allclose(T[:3, :3], geo.rot_z(np.pi / 2), atol=1e-15)
