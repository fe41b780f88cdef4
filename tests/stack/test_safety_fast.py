"""The per-tick safety checks and the square's sampling on plain floats against their numpy formulas
(begey2019 eq. 1 and 14 for the tension estimate), on random goals and tensions including clamps, NaN, inf
and non-positive values."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from stack import robot as robot_mod, safety  # noqa: E402
from stack.trajectory import Square, min_jerk  # noqa: E402


def _step_oracle(prev, goal, max_speed, dt):
    step = max_speed * max(dt, 0.0)
    out = prev + np.clip(goal - prev, -step, step)
    return out, bool(np.any(np.abs(out - goal) > 1e-12))


def _goal_oracle(g, n):
    if g.shape != (n,):
        return f"goal of shape {g.shape}, expected ({n},)"
    if not np.all(np.isfinite(g)):
        return "non-finite goal"
    if np.any(g <= 0.0):
        return "non-positive cable length"
    return None


def _tension_oracle(tau, l2, k_s, limits):
    if not np.all(np.isfinite(tau)):
        return "non-finite tension estimate"
    i = int(np.argmax(tau))
    if tau[i] > limits.max_estimated_tension:
        return (f"cable {i} tension estimated from its elongation {tau[i]:.0f} N > "
                f"{limits.max_estimated_tension:.0f} N")
    slack = -tau * l2 / k_s
    j = int(np.argmax(slack))
    if slack[j] > limits.max_slack_m:
        return f"cable {j} slack by {1e3 * slack[j]:.0f} mm (estimated from its elongation)"
    return None


@pytest.mark.parametrize("n", [3, 8])
def test_limit_goal_step_matches_numpy(n):
    rng = np.random.default_rng(n)
    clamped_seen = free_seen = 0
    for k in range(2000):
        prev = 1.0 + rng.normal(0, 0.1, n)
        goal = prev + rng.normal(0, float(rng.choice([1e-5, 2e-3])), n)
        if k % 97 == 0:
            goal[rng.integers(n)] = np.nan
        dt = float(rng.choice([0.002, 0.01, 0.0, -0.001]))
        got, clamped = safety.limit_goal_step(prev, goal, 0.1, dt)
        want, want_clamped = _step_oracle(prev, goal, 0.1, dt)
        np.testing.assert_array_equal(got, want)       # bit for bit, NaN where the goal had one
        assert clamped is want_clamped
        clamped_seen += clamped
        free_seen += not clamped
    assert clamped_seen > 100 and free_seen > 100      # both branches were exercised
    for speed, dt in ((np.nan, 0.01), (0.1, np.nan), (-0.1, 0.01)):   # a bad step never lets a goal through
        got, clamped = safety.limit_goal_step(np.ones(n), np.full(n, 2.0), speed, dt)
        want, want_clamped = _step_oracle(np.ones(n), np.full(n, 2.0), speed, dt)
        np.testing.assert_array_equal(got, want)
        assert clamped is want_clamped
        # refused (a NaN goal) or within one step of the previous goal: never the far goal itself
        assert safety.goal_cause(got, n) is not None or np.all(np.abs(got - 1.0) <= 1e-3 + 1e-12)
    g, c = safety.limit_goal_step(None, [1.0, 2.0, 3.0], 0.1, 0.01)
    assert c is False and g.tolist() == [1.0, 2.0, 3.0]


def test_limit_goal_step_keeps_numpy_rules_for_other_shapes():
    with pytest.raises(ValueError):                     # a size change is not silently truncated
        safety.limit_goal_step(np.ones(3), np.ones(4), 0.1, 0.01)
    out, clamped = safety.limit_goal_step(np.ones(3), 2.0, 0.1, 0.01)   # scalar goal broadcasts as before
    assert clamped and out.tolist() == [1.001] * 3


@pytest.mark.parametrize("goal", [[1.0, 1.1, 1.2], [1.0, np.nan, 1.2], [1.0, np.inf, 1.0], [1.0, 0.0, 1.2],
                                  [1.0, -0.5, np.nan], [1.0, 1.0], [[1.0, 1.0, 1.0]], []])
def test_goal_cause_matches_numpy(goal):
    g = np.asarray(goal, float)
    assert safety.goal_cause(goal, 3) == _goal_oracle(g, 3)


def test_tension_estimate_cause_matches_numpy():
    r = robot_mod.load(ROOT / "configs" / "pisaro2.toml")
    limits = safety.Limits.from_robot(r)
    rng = np.random.default_rng(5)
    causes = set()
    for k in range(3000):
        tau = rng.normal(20.0, 25.0, 3) * rng.choice([1.0, 4.0, 40.0])
        if k % 101 == 0:
            tau[rng.integers(3)] = np.inf if k % 2 else np.nan
        if k % 53 == 0:
            tau[:] = tau.max()                              # ties: the first cable is named, as np.argmax
        l2 = rng.uniform(0.3, 1.5, 3)
        got = safety.tension_estimate_cause(tau, l2, r, limits)
        assert got == _tension_oracle(tau, l2, r.k_s, limits)
        causes.add(None if got is None else got.split(" ")[0] + (" slack" if "slack" in got else ""))
    assert {None, "non-finite", "cable", "cable slack"} <= causes


def test_pose_error_cause_matches_numpy():
    r = robot_mod.load(ROOT / "configs" / "pisaro2.toml")
    limits = safety.Limits.from_robot(r)
    rng = np.random.default_rng(9)
    held = 0
    for k in range(2000):
        e = rng.normal(0.0, limits.max_pose_error * 0.8, 3)
        err = float(np.linalg.norm(e[:2]))
        want = (f"pose error {1e3 * err:.0f} mm > {1e3 * limits.max_pose_error:.0f} mm"
                if err > limits.max_pose_error else None)
        got = safety.pose_error_cause(e, limits, 2)
        if abs(err - limits.max_pose_error) > 1e-12:        # away from the last bit of the threshold
            assert got == want
        held += got is not None
    assert 100 < held < 1900
    assert safety.pose_error_cause([np.nan, 0.0, 0.0], limits, 2) == "non-finite pose error"   # doubt holds
    assert safety.pose_error_cause([np.inf, 0.0, 0.0], limits, 2) == "non-finite pose error"


def test_estimated_tensions_match_numpy():
    r = robot_mod.load(ROOT / "configs" / "pisaro2.toml")
    rng = np.random.default_rng(11)
    for _ in range(500):
        X = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(-0.3, 0.3)])
        l2 = r.cable_lengths(X) * rng.uniform(0.98, 1.01, 3)
        want = r.k_s / l2 * (r.cable_lengths(X) - l2)
        np.testing.assert_array_equal(safety.estimated_tensions(r, X, l2), want)
    with pytest.raises(ValueError):                           # a wrong size is an error, as before
        safety.estimated_tensions(r, np.zeros(3), np.ones(4))
    limits = safety.Limits.from_robot(r)
    for zero in (0.0, -0.0):                                   # a zero free length: a hold, not an exception
        tau = safety.estimated_tensions(r, np.zeros(3), np.array([1.0, zero, 1.0]))
        assert not np.all(np.isfinite(tau))
        assert safety.tension_estimate_cause(tau, [1.0, zero, 1.0], r, limits) == "non-finite tension estimate"


def _square_oracle(sq, t):
    c = np.asarray(sq.center, float)
    X, Xd, Xdd = c.copy(), np.zeros_like(c), np.zeros_like(c)
    T = sq.side_time
    tt = min(max(t - sq.start_s, 0.0), 4.0 * T)
    k = min(int(tt // T), 3)
    s, ds, dds = min_jerk((tt - k * T) / T)
    p0, p1 = sq.corners[k], sq.corners[k + 1]
    d = p1 - p0
    X[:2] = c[:2] + p0 + s * d
    Xd[:2] = ds / T * d
    Xdd[:2] = dds / (T * T) * d
    return X, Xd, Xdd


@pytest.mark.parametrize("center", [(0.1, 0.52, 0.02), (0.0, 0.0, 0.0, 0.1, 0.2, 0.3)])
def test_square_sample_matches_the_array_formula(center):
    sq = Square(center=center, side_m=0.21, speed_mps=0.11, start_s=0.5)
    for t in np.concatenate([np.linspace(-1.0, 0.6 + sq.duration, 3001), [0.5, 0.5 + sq.side_time]]):
        for got, want in zip(sq.sample(float(t)), _square_oracle(sq, float(t))):
            np.testing.assert_array_equal(got, want)
