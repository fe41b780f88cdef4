"""SIGKILL of the IMU and of the control service while DVS runs, and their restart (as systemd would).

- IMU killed: the velocity goes stale and the service's liveliness goes; control holds with a cause
  naming it; restarted, the velocity flows again and DVS runs after an explicit arm.
- Control killed: nobody sends goals any more; the winch service holds the goals it last applied
  (``[services.winch].goal_timeout_ms``) and the robot stays where it is; restarted, the control
  service comes up disarmed, holding at the winches' present positions, and DVS runs after an arm.

Each test prints its figures: liveliness loss after the kill, hold delay, goal and winch motion. The
stacks use the tolerant input ages of stackutil (the kills are detected by liveliness and by inputs
stopping, not by ages near their limits; the deployment limits would make the restarts' DVS starts fail
on a loaded machine now and then).
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np

from .test_faults import ALIVE_BOUND_S, HOLD_BOUND_S, MAX_GOAL_MOVE_M, _ms, rig

MAX_SWAY_M = 30e-3
"""Bound on the platform's sway (peak to peak) once the goals freeze during a slow square: the cable modes'
damping ratio is about 0.02 (c_s = 2 N s), so a motion's excitation takes seconds to die out."""


def _kill(r, name: str) -> int:
    proc = r.stack.procs[name]
    r.killed.add(name)
    t = time.time_ns()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=5.0)
    return t


def test_imu_killed_and_restarted(tmp_path):
    with rig(tmp_path, tolerant=True) as r:
        r.start_dvs()
        t_kill = _kill(r, "imu")
        h = r.wait_hold_goal(t_kill)
        assert r.watcher.wait("imu", False, 10.0), "imu token still there"
        alive_s = (r.watcher.changed_ns("imu") - t_kill) * 1e-9
        first = r.hold_cause_after(t_kill)
        # the first cause may be another input a loaded machine let go stale at the same moment; the lost
        # service is named as soon as its liveliness loss is seen, holding or not
        got = r.status.wait(lambda it: next((x for x in reversed(it) if x[0] > t_kill and x[1] == "hold" and (
            "imu" in x[3] or "velocity" in x[3])), None), 10.0)
        assert got, f"the hold never named the imu (first cause {first!r})"
        cause = got[3] if first == got[3] else f"{first}, then {got[3]}"
        dev = r.check_goals_after_hold(h)
        hold_ms = _ms(r.goals.snapshot()[h][1] - t_kill)
        print(f"\nimu SIGKILL: hold {hold_ms:.1f} ms after the kill, cause {cause!r}; liveliness loss seen "
              f"{1e3 * alive_s:.1f} ms after the kill; goals after the hold {1e3 * dev['from_last_goal']:.3f} mm "
              f"from the last goal, drift {1e3 * dev['drift']:.3f} mm")
        assert hold_ms * 1e-3 < HOLD_BOUND_S + r.robot.config["control"]["max_velocity_age_ms"] * 1e-3
        assert 0 < alive_s < ALIVE_BOUND_S
        t_restart = time.time_ns()
        p = r.restart("imu")
        assert r.watcher.wait("imu", True, 30.0), "the restarted imu service did not come up"
        st = r.status.wait(lambda it: it and it[-1][0] > t_restart + 300_000_000 and it[-1], 10.0)
        assert st[1] == "hold" and not st[2], st           # fresh data does not resume by itself
        r.start_dvs()                                       # an explicit arm: DVS runs again
        print(f"imu restart: alive again {1e-9 * (r.watcher.changed_ns('imu') - t_restart):.2f} s after the "
              f"restart; DVS running again after arm")
        r.cmd.put(mode="", action="stop", args={})
        assert r.status.wait(lambda it: it and it[-1][1] == "hold", 5.0)
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=10.0) == 0


def test_control_killed_winches_hold_and_a_restarted_control_resumes_after_arm(tmp_path):
    with rig(tmp_path, tolerant=True) as r:
        r.start_dvs()
        t_kill = _kill(r, "control")
        assert r.watcher.wait("control", False, 10.0), "control token still there"
        alive_s = (r.watcher.changed_ns("control") - t_kill) * 1e-9
        last_goal = [g for g in r.goals.snapshot() if g[0] <= t_kill + 50_000_000][-1]
        timeout_s = float(r.robot.config["services"]["winch"]["goal_timeout_ms"]) * 1e-3
        # the winches: from the goal timeout on, they hold what they last applied
        t0 = t_kill + int((timeout_s + 0.2) * 1e9)
        move = r.winch_move_after(t0, span_s=1.0)
        P = np.array([p for _, st, p in r.wstate.snapshot() if t0 <= st <= t0 + 10**9])
        off = float(np.abs(P - last_goal[2]).max())
        assert r.truth.wait(lambda it: it and it[-1][0] > t0 + 10**9, 10.0)
        X = np.array([x for st, x in r.truth.snapshot() if t0 <= st <= t0 + 10**9])
        platform = float(np.ptp(X[:, :2], axis=0).max())
        print(f"\ncontrol SIGKILL: liveliness loss seen {1e3 * alive_s:.1f} ms after the kill; winches moved "
              f"{1e3 * move:.3f} mm (peak to peak) over 1 s after the goal timeout, {1e3 * off:.2f} mm from the last "
              f"goal; platform swayed {1e3 * platform:.1f} mm peak to peak (its cable modes)")
        assert 0 < alive_s < ALIVE_BOUND_S
        assert move < MAX_GOAL_MOVE_M
        # the platform sways on its lightly damped cable modes (nobody damps them once DVS is gone) but the
        # winches do not move: it swings about where it was
        assert platform < MAX_SWAY_M
        # restarted: disarmed and holding where the winches are, no step
        t_restart = time.time_ns()
        k0 = len(r.goals)
        p = r.restart("control")
        assert r.watcher.wait("control", True, 30.0), "the restarted control service did not come up"
        assert r.goals.wait(lambda it: len(it) > k0 + 20, 20.0), "no goals from the restarted control"
        new = r.goals.snapshot()[k0:]
        assert all(g[3] == "hold" for g in new)
        P_now = [p_ for _, st, p_ in r.wstate.snapshot() if st <= new[0][1]][-1]
        step = float(np.abs(new[0][2] - P_now).max())
        drift = max(float(np.abs(g[2] - new[0][2]).max()) for g in new)
        st = r.status.wait(lambda it: it and it[-1][0] > t_restart and it[-1], 10.0)
        assert st[1] == "hold" and not st[2], st
        t1 = new[-1][1]
        move2 = r.winch_move_after(t1, span_s=0.5)
        print(f"control restart: first goals {_ms(new[0][1] - t_restart):.0f} ms after the restart, "
              f"{1e3 * step:.3f} mm from the winch positions, drift {1e3 * drift:.3f} mm; winches moved "
              f"{1e3 * move2:.3f} mm over 0.5 s")
        assert step < MAX_GOAL_MOVE_M and drift < MAX_GOAL_MOVE_M and move2 < MAX_GOAL_MOVE_M
        r.start_dvs()
        print("control restart: DVS running again after arm")
        r.cmd.put(mode="", action="stop", args={})
        assert r.status.wait(lambda it: it and it[-1][1] == "hold", 5.0)
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=10.0) == 0
