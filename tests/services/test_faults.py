"""Fault tolerance of the running stack (PiSaRo2 in the simulator): every fault ends in a hold, never a jump.

Each test starts one stack (`services.launcher.Stack`, private ports and run dir), arms the control and
starts a slow DVS square, then injects a fault: a killed camera process, frozen / dropped frames or an
occluded LED (the simulator's fault switch, sim/faults.py), an e-stop, a killed and restarted winch
service. It checks that the control holds with a cause naming the fault, that no winch goal moves more
than `MAX_GOAL_MOVE_M` from the last goal before the hold, and prints the measured delays.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np

from services.common import zenoh_config_for
from services.launcher import Stack
from sim.faults import SIM_FAULT, fault_key
from stack import messages as M
from stack import robot as robot_mod
from stack import transport

from ..conftest import ROOT
from .stackutil import private_config

MAX_GOAL_MOVE_M = 1e-3
"""Largest change of any winch goal after a hold, from the goal the hold freezes (m)."""

HOLD_AT_PRESENT_POSITIONS = False
"""The control freezes the goals at the present winch positions (services/control.py, README "Safety
behaviour"), not at its last goal: the goal then steps by the winches' position error under load. With
True the 1 mm check is against the winch positions read at the hold and the step from the last goal is
bounded by `MAX_SERVO_ERROR_M`; with False (hold at the last goal) by `MAX_GOAL_MOVE_M`."""

MAX_SERVO_ERROR_M = 30e-3
"""Bound on the step of the goal at a hold when it freezes at the present positions (m): the gap between
the DVS goals and the winch positions (the position error of the loaded servos plus the stretch the law
commands), measured 0.7 to 14 mm on a slow square."""

HOLD_BOUND_S = 1.0
"""Generous bound on the hold delay (the design target is two control periods, 20 ms, after the
input goes stale; the loaded test machine gets a wide margin)."""

ALIVE_BOUND_S = 2.0
"""Generous bound on the liveliness loss of a killed service (design target 100 ms)."""

SLOW_SQUARE = {"side_m": 0.03, "speed_mps": 0.02, "settle_s": 0.2}
"""A slow DVS square (3 cm at 2 cm/s) from the present pose."""


class Log:
    """A list filled by a subscriber callback, with waits on predicates over it."""

    def __init__(self):
        self.items: list = []
        self.cond = threading.Condition()

    def append(self, item) -> None:
        with self.cond:
            self.items.append(item)
            self.cond.notify_all()

    def snapshot(self) -> list:
        with self.cond:
            return list(self.items)

    def wait(self, predicate, timeout_s: float):
        """Block until ``predicate(items)`` returns something truthy; return it (None on timeout)."""
        out = None

        def check():
            nonlocal out
            out = predicate(self.items)
            return bool(out)
        with self.cond:
            self.cond.wait_for(check, timeout_s)
        return out

    def __len__(self):
        with self.cond:
            return len(self.items)


class Rig:
    """A running stack, a session of the test and recorders of the keys the checks need."""

    def __init__(self, tmp_path, tolerant: bool = False, replace: dict | None = None):
        # default: the deployment input ages
        self.cfg = private_config(tmp_path, tolerant=tolerant, replace=replace)
        self.robot = robot_mod.load(self.cfg)
        self.name = self.robot.name
        self.lines: list[str] = []
        self.stack = Stack(self.cfg, sim=True, log=self.lines.append)
        self.extra: list[subprocess.Popen] = []
        self.killed: set[str] = set()      # services the test kills (their exit status is -9)
        self._closers = []

    def _on_goal(self, r) -> None:
        """One subscription per key in the test process: the goal's fields and its provenance."""
        m = r.msg
        self.goals.append((r.recv_ns, int(m.stamp_ns), np.array(m.l2), m.mode))
        self.goal_sources.append((r.recv_ns, int(m.stamp_ns), m.mode, m.source_ns))

    def _on_state(self, r) -> None:
        m = r.msg
        self.wstate.append((r.recv_ns, int(m.stamp_ns), np.array(m.position_m)))
        self.sources.append((int(m.stamp_ns), m.goal_source_ns, m.written_ns))
        self.wgoals.append((int(m.stamp_ns), None if m.goal_m is None else np.array(m.goal_m)))

    def start(self):
        self.stack.start(wait_alive_s=60.0)
        cm = transport.open_session(zenoh_config_for(self.robot, "monitor"))
        self.session = s = cm.__enter__()
        self._closers.append(lambda: cm.__exit__(None, None, None))
        n, dims = self.name, {"n": self.robot.n_cables, "dof": self.robot.dof}
        self.goals, self.poses, self.status, self.wstate, self.health, self.alive_log, self.truth = (
            Log() for _ in range(7))
        self.sources = Log()        # winch state: (stamp_ns, goal_source_ns, written_ns)
        self.wgoals = Log()         # winch state: (stamp_ns, goal_m)
        self.goal_sources = Log()   # winch goal: (recv_ns, stamp_ns, mode, source_ns)
        self.subs = [
            transport.Latest(s, M.winch_goal(n), M.WINCH_GOAL, dims=dims, on_message=self._on_goal),
            transport.Latest(s, M.pose(n), M.POSE, dims=dims, on_message=lambda r: self.poses.append(
                (r.recv_ns, int(r.msg.stamp_ns), bool(r.msg.valid), r.msg.reason))),
            transport.Latest(s, M.control_status(n), M.CONTROL_STATUS, dims=dims, on_message=lambda r: self.status.append(
                (r.recv_ns, r.msg.mode, bool(r.msg.armed), r.msg.hold_cause))),
            transport.Latest(s, M.winch_state(n), M.WINCH_STATE, dims=dims, on_message=self._on_state),
            transport.Latest(s, M.sim_truth(n), M.TRUTH, dims=dims, on_message=lambda r: self.truth.append(
                (int(r.msg.stamp_ns), np.array(r.msg.X)))),
            transport.Latest(s, M.all_status(n), M.SERVICE_STATUS, on_message=lambda r: self.health.append(
                (r.recv_ns, r.msg.service, r.msg.state, dict(r.msg.counters), int(r.msg.rejected)))),
        ]
        self.watcher = transport.AliveWatcher(s, n, on_change=lambda svc, up: self.alive_log.append(
            (time.time_ns(), svc, up)))
        self.cmd = transport.Publisher(s, M.mode_cmd(n), M.MODE_COMMAND, drop=False)
        self.estop = transport.Publisher(s, M.estop(n), M.ESTOP, drop=False)
        self.fault = transport.Publisher(s, fault_key(n), SIM_FAULT, dims={}, drop=False)
        for pub in (self.cmd, self.estop, self.fault):
            assert pub.wait_matched(10.0)
        assert self.status.wait(lambda it: len(it) > 0, 30.0), "no control status"
        return self

    def close(self):
        for p in self.extra:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=5.0)
        for x in getattr(self, "subs", []) + [getattr(self, "watcher", None)]:
            if x is not None:
                x.close()
        for pub in (getattr(self, k, None) for k in ("cmd", "estop", "fault")):
            if pub is not None:
                pub.close()
        for c in self._closers:
            c()
        return self.stack.stop()

    # ------------------------------------------------------------------ helpers
    def restart(self, name: str) -> subprocess.Popen:
        """Start service ``name`` again as its own program, as systemd would; its log joins the rig's."""
        env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
        p = subprocess.Popen([sys.executable, "-m", f"services.{name}", "--config", str(self.cfg), "--sim"],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                             start_new_session=True)
        self.extra.append(p)
        threading.Thread(target=lambda: [self.lines.append(f"[{name}2] " + ln.rstrip()) for ln in p.stdout],
                         daemon=True).start()
        return p

    def last_status(self):
        items = self.status.snapshot()
        return items[-1] if items else None

    def start_dvs(self, args=None, attempts: int = 8):
        """Arm and start a slow DVS square; wait until its goals really move. Returns the start time.

        A start, or the motion, may end in a hold on a loaded machine (a pose a few ms older than
        ``max_pose_age_ms``): then it is tried again, ``attempts`` times at most.
        """
        args = dict(SLOW_SQUARE, **(args or {}))
        causes = []
        for _ in range(attempts):
            t0 = time.time_ns()
            k0 = len(self.goals)
            self.cmd.put(mode="", action="arm", args={})
            self.cmd.put(mode="dvs", action="start", args=args)
            if not self.status.wait(lambda it: it and it[-1][0] > t0 and it[-1][1] == "dvs", 3.0):
                causes.append(self.last_status()[3])
                continue
            g0 = self.goals.snapshot()[-1][2]
            moved = self.goals.wait(lambda it: len(it) > k0 and (it[-1][3] == "hold" or (
                np.abs(it[-1][2] - g0).max() > 0.5e-3)) and it[-1], 10.0)
            if moved and moved[3] == "position":
                return t0
            causes.append(self.last_status()[3])
        raise AssertionError(f"DVS did not run: {causes}\n" + "\n".join(self.lines[-30:]))

    def wait_hold_goal(self, t_fault_ns: int, timeout_s: float = 10.0):
        """Index of the first 'hold' winch goal stamped after ``t_fault_ns``."""
        def find(it):
            for i in range(len(it) - 1, -1, -1):
                if it[i][1] < t_fault_ns:
                    break
            for j in range(max(0, i), len(it)):
                if it[j][1] >= t_fault_ns and it[j][3] == "hold":
                    return j + 1            # truthy
            return None
        j = self.goals.wait(find, timeout_s)
        assert j, "control did not hold:\n" + "\n".join(self.lines[-30:])
        return j - 1

    def hold_cause_after(self, t_ns: int, timeout_s: float = 5.0) -> str:
        got = self.status.wait(lambda it: next((s for s in reversed(it) if s[0] > t_ns and s[1] == "hold"), None),
                               timeout_s)
        assert got, "no holding status"
        assert not got[2], "holding but armed"
        return got[3]

    def check_goals_after_hold(self, h: int, settle_goals: int = 50) -> dict:
        """Goals from index ``h`` on (``settle_goals`` of them), all 'hold': their largest change (m,
        worst cable) from the last position goal before ``h`` ('from_last_goal'), from the winch
        positions read at the hold ('from_present') and from the first hold goal ('drift'); asserts
        them against the bounds (see `HOLD_AT_PRESENT_POSITIONS`)."""
        assert self.goals.wait(lambda it: len(it) >= h + settle_goals, 10.0), "goals stopped after the hold"
        g = self.goals.snapshot()
        before = [x for x in g[:h] if x[3] == "position"]
        assert before, "no position goal before the hold"
        after = g[h:]
        assert all(x[3] == "hold" for x in after), "a position goal after the hold"
        # the winch state the control froze: one read within its freshness limit before the hold
        t_h = after[0][1]
        max_age = int(self.robot.config["control"]["max_winch_age_ms"] * 1e6)
        recent = [p for _, st, p in self.wstate.snapshot() if t_h - max_age <= st <= t_h]
        # (this test's own subscription may have missed them in a stall: needed only to judge a hold at the
        # present positions)
        assert recent or not HOLD_AT_PRESENT_POSITIONS, "no fresh winch state before the hold"

        def worst(ref):
            return max(float(np.abs(x[2] - ref).max()) for x in after)
        d = {"from_last_goal": worst(before[-1][2]),
             "from_present": min(worst(p) for p in recent) if recent else float("nan"),
             "drift": worst(after[0][2])}
        assert d["drift"] < MAX_GOAL_MOVE_M
        if HOLD_AT_PRESENT_POSITIONS:
            assert d["from_present"] < MAX_GOAL_MOVE_M
            assert d["from_last_goal"] < MAX_SERVO_ERROR_M
        else:
            assert d["from_last_goal"] < MAX_GOAL_MOVE_M
        return d

    def winch_move_after(self, t_ns: int, span_s: float = 0.5) -> float:
        """Peak-to-peak of the winch positions (m, worst cable) over ``span_s`` after ``t_ns``."""
        t_end = t_ns + int(span_s * 1e9)
        assert self.wstate.wait(lambda it: it and it[-1][1] > t_end, 10.0), "no winch state"
        P = np.array([p for _, st, p in self.wstate.snapshot() if t_ns <= st <= t_end])
        assert len(P) > 10
        return float(np.ptp(P, axis=0).max())

    def winch_offset_from_hold(self, h: int, after_s: float = 0.6) -> float:
        """Largest distance (m) of the winch positions ``after_s`` after hold goal ``h`` from that goal."""
        g = self.goals.snapshot()[h]
        t = g[1] + int(after_s * 1e9)
        assert self.wstate.wait(lambda it: it and it[-1][1] > t, 10.0), "no winch state"
        p = [p for _, st, p in self.wstate.snapshot() if st <= t][-1]
        return float(np.abs(p - g[2]).max())

    def check_winches_after_hold(self, h: int, dev: dict) -> tuple[float, float, float]:
        """(peak-to-peak winch motion 0.1 to 0.6 s after hold goal ``h``, winch distance from that goal at
        0.6 s, platform displacement (x, z) from the hold to 0.6 s after it, true pose), m.

        Frozen at the last goal, the winches settle onto it (their servo error during the motion, bounded
        by `MAX_SERVO_ERROR_M`; the winch service may still hold its own last applied goal, a clamped
        step behind); frozen at the present
        positions they give way by about their position error under load (the goal's step at the hold,
        ``dev['from_last_goal']``), bounded by `MAX_SERVO_ERROR_M`, and then stay still.
        """
        hold_ns = self.goals.snapshot()[h][1]
        move = self.winch_move_after(hold_ns + 100_000_000)
        offset = self.winch_offset_from_hold(h)
        t_end = hold_ns + 600_000_000
        assert self.truth.wait(lambda it: it and it[-1][0] >= t_end, 10.0), "no truth"
        X = [x for st, x in self.truth.snapshot() if hold_ns <= st <= t_end]
        platform = float(np.linalg.norm(X[-1][:2] - X[0][:2]))
        if HOLD_AT_PRESENT_POSITIONS:
            assert offset < MAX_SERVO_ERROR_M and move < MAX_GOAL_MOVE_M
        else:
            # the goals do not move; the winches settle onto them (their servo error during the motion)
            assert move < MAX_SERVO_ERROR_M and offset < MAX_SERVO_ERROR_M
        return move, offset, platform

    def set_fault(self, fault: str, **kw):
        self.fault.put(device="camera", fault=fault, **kw)

    def wait_fresh_valid_pose(self, after_ns: int, timeout_s: float = 10.0):
        assert self.poses.wait(lambda it: it and it[-1][2] and it[-1][1] > after_ns, timeout_s), \
            "no fresh valid pose"

    def last_pose_stamp_before(self, t_ns: int) -> int:
        """Largest exposure stamp among the poses received up to ``t_ns``."""
        return max(st for rv, st, _, _ in self.poses.snapshot() if rv <= t_ns)


@contextlib.contextmanager
def rig(tmp_path, tolerant: bool = False, cls=None, **kw):
    """A started ``cls`` (default :class:`Rig`) for the ``with`` block; its log tail is printed on a failure
    and every service not killed by the test must exit 0."""
    r = (cls or Rig)(tmp_path, tolerant, **kw)
    try:
        yield r.start()
    except BaseException:
        print("\n".join(r.lines[-80:]))
        raise
    finally:
        r.codes = r.close()
    failed = {n: c for n, c in r.codes.items() if n not in r.killed and c != 0}
    assert not failed, f"services that did not exit cleanly: {failed}\n" + "\n".join(r.lines[-40:])


def _ms(ns) -> float:
    return ns * 1e-6


def _hold_report(r: Rig, what: str, h: int, stale_ns: int | None, t_fault_ns: int, dev: dict, cause: str):
    g = r.goals.snapshot()[h]
    period_s = 1.0 / r.robot.config["control"]["rate_hz"]
    after_stale = None if stale_ns is None else (g[1] - stale_ns) * 1e-9
    print(f"\n{what}: hold {_ms(g[1] - t_fault_ns):.1f} ms after the fault"
          + ("" if after_stale is None else
             f", {1e3 * after_stale:.1f} ms ({after_stale / period_s:.1f} control periods) after the input went stale")
          + f"; cause {cause!r}; goals after the hold: {1e3 * dev['from_last_goal']:.3f} mm from the last goal, "
          f"{1e3 * dev['from_present']:.3f} mm from the winch positions at the hold, drift {1e3 * dev['drift']:.3f} mm")
    return after_stale


# --------------------------------------------------------------------------------------------------


def test_camera_killed_while_dvs_runs(tmp_path):
    with rig(tmp_path) as r:
        r.start_dvs()
        cam = r.stack.procs["camera"]
        max_age = r.robot.config["control"]["max_pose_age_ms"] * 1e6
        r.killed.add("camera")
        t_kill = time.time_ns()
        os.kill(cam.pid, signal.SIGKILL)
        h = r.wait_hold_goal(t_kill)
        assert r.watcher.wait("camera", False, 10.0), "camera token still there"
        t_dead = r.watcher.changed_ns("camera")
        cam.wait(timeout=5.0)
        stale_ns = r.last_pose_stamp_before(t_kill + 10**9) + int(max_age)
        cause = r.hold_cause_after(t_kill)
        dev = r.check_goals_after_hold(h)
        after_stale = _hold_report(r, "camera SIGKILL", h, stale_ns, t_kill, dev, cause)
        alive_s = (t_dead - t_kill) * 1e-9
        print(f"camera SIGKILL: liveliness loss seen {1e3 * alive_s:.1f} ms after the kill")
        move, offset, platform = r.check_winches_after_hold(h, dev)
        print(f"camera SIGKILL: winches moved {1e3 * move:.3f} mm (peak to peak) from 0.1 s to 0.6 s after the hold, "
              f"{1e3 * offset:.3f} mm from the hold goal at 0.6 s; platform moved {1e3 * platform:.2f} mm after the hold")
        assert "camera" in cause or "pose" in cause
        assert after_stale < HOLD_BOUND_S
        assert 0 < alive_s < ALIVE_BOUND_S
        assert cam.returncode == -signal.SIGKILL
        # the other services carry on
        assert r.watcher.alive() >= {"sim", "winch", "imu", "control"}


def test_frame_faults_from_the_sim_switch(tmp_path):
    """Frozen frames, dropped frames and an occluded LED, one after the other on one stack."""
    with rig(tmp_path) as r:
        max_age = int(r.robot.config["control"]["max_pose_age_ms"] * 1e6)
        results = {}
        for fault in ("freeze", "drop", "occlude"):
            r.start_dvs()
            t_fault = time.time_ns()
            r.set_fault(fault, reason="test")
            h = r.wait_hold_goal(t_fault)
            cause = r.hold_cause_after(t_fault)
            dev = r.check_goals_after_hold(h)
            hold_ns = r.goals.snapshot()[h][1]
            poses = r.poses.snapshot()
            if fault == "occlude":
                first_bad = next(p for p in poses if p[0] >= t_fault and not p[2])
                stale_ns = first_bad[0]           # the control may act on the first invalid pose it reads
                assert "leds_lost" in first_bad[3], first_bad
                assert "invalid" in cause, cause
            else:
                stale_ns = r.last_pose_stamp_before(hold_ns + 500_000_000) + max_age
                assert "stale pose" in cause, cause
            if fault == "freeze":                  # poses still arrive, with the frozen stamp
                later = [p for p in poses if p[0] > hold_ns]
                assert later and all(p[1] < stale_ns for p in later)
            if fault == "drop":                    # no pose of a frame exposed after the fault took effect
                # (the sim, stalled, may apply it more than 200 ms late: then no frame newer than those seen
                # before the hold comes after it)
                t_eff = max(t_fault + 200_000_000, r.last_pose_stamp_before(hold_ns))
                assert not [p for p in poses if p[1] > t_eff]
            after_stale = _hold_report(r, f"frames {fault}", h, stale_ns, t_fault, dev, cause)
            move, offset, platform = r.check_winches_after_hold(h, dev)
            results[fault] = after_stale
            print(f"frames {fault}: winches moved {1e3 * move:.3f} mm (peak to peak) 0.1-0.6 s after the hold, "
                  f"{1e3 * offset:.3f} mm from the hold goal at 0.6 s; platform moved {1e3 * platform:.2f} mm")
            # clear the fault: fresh valid poses again, and the control still holds until armed
            t_clear = time.time_ns()
            r.set_fault("none")
            r.wait_fresh_valid_pose(t_clear)
            st = r.status.wait(lambda it: it and it[-1][0] > t_clear + 100_000_000 and it[-1], 5.0)
            assert st and st[1] == "hold" and not st[2], st
        for fault, after_stale in results.items():
            assert after_stale < HOLD_BOUND_S, fault
        health = {x[1]: x[3] for x in r.health.snapshot()}
        assert health["sim"].get("fault_camera_freeze") == 1 and health["sim"].get("fault_camera_occlude") == 1


EVENT_MODE = {r"^event_mode = false$": "event_mode = true",
              r"^(goal_timeout_ms = .*)$": r"\1\nevent_driven = true"}
"""Config lines of the event mode: control ticks on each pose, the winch writes each goal as it arrives."""


def test_event_mode_ticks_on_each_pose_and_holds_when_the_frames_stop(tmp_path):
    """In event mode the tick runs on the pose's thread: about one goal per pose, each stamped after its
    pose; when the frames stop, the service loop's own tick holds on the stale pose."""
    with rig(tmp_path, replace=EVENT_MODE) as r:
        assert r.robot.config["services"]["control"]["event_mode"] is True
        assert r.robot.config["services"]["winch"]["event_driven"] is True
        r.start_dvs()
        t0 = time.time_ns()
        assert r.goals.wait(lambda it: it[-1][0] > t0 + 1_000_000_000, 10.0)
        t1 = time.time_ns()
        poses = [p for p in r.poses.snapshot() if t0 <= p[0] <= t1]
        goals = [g for g in r.goals.snapshot() if t0 <= g[0] <= t1]     # running or holding: a tick each
        ratio = len(goals) / max(1, len(poses))
        exposures = sorted(p[1] for p in poses)
        # a goal's tick starts after the exposure of the pose it was computed from: of the goals received
        # 50 ms into the window (those received sooner may come from poses received before it, this
        # test's subscriptions lagging by a few ms on a loaded machine), none is stamped before the first
        # exposure received in it
        first = exposures[0] if exposures else t1
        late = [g for g in goals if g[0] >= t0 + 50_000_000 and g[1] < first]
        print(f"event mode: {len(goals)} goals for {len(poses)} poses in 1 s (ratio {ratio:.2f})")
        # a tick per pose, less the poses that waited behind a tick running late (newest wins) and
        # the goals this test's own subscription misses on a loaded machine (0.53 was seen under load);
        # polled at 100 Hz the ratio would be 0.2
        assert len(poses) > 50 and 0.4 <= ratio <= 1.1, (len(goals), len(poses))
        assert len(late) <= 2
        # provenance: a running law's goal names the exposure of the pose it was computed from, and the
        # winch state the exposure behind the goal it wrote (written after that exposure)
        # (a pose this test's own subscription missed is not in ``stamps``: 90 % of them must be)
        stamps = {p[1] for p in r.poses.snapshot()}
        fresh = 1e9 * r.robot.config["control"]["max_pose_age_ms"] * 1e-3
        sourced = [g for g in r.goal_sources.snapshot() if t0 <= g[0] <= t1 and g[2] == "position"]
        assert sourced and all(g[3] is not None and 0 <= g[1] - g[3] <= fresh for g in sourced), sourced[:3]
        assert sum(g[3] in stamps for g in sourced) >= 0.9 * len(sourced)
        states = [w for w in r.sources.snapshot() if t0 <= w[0] <= t1 and w[1] is not None]
        assert states and all(0 < w[2] - w[1] <= fresh + 1e8 for w in states), states[:3]
        assert sum(w[1] in stamps for w in states) >= 0.9 * len(states)
        r.start_dvs()                          # running again (a loaded machine may have held it meanwhile)
        t_fault = time.time_ns()
        r.set_fault("drop", reason="test")
        h = r.wait_hold_goal(t_fault)
        cause = r.hold_cause_after(t_fault)
        assert "stale pose" in cause, cause
        dev = r.check_goals_after_hold(h, settle_goals=20)       # asserts the hold's step bounds
        print(f"event mode, frames dropped: hold '{cause}', goal change {1e3 * dev['from_last_goal']:.3f} mm")
        r.set_fault("none")
        r.wait_fresh_valid_pose(time.time_ns())


def test_estop_holds_control_and_winch_and_rearm_needs_release_and_arm(tmp_path):
    with rig(tmp_path) as r:
        r.start_dvs()
        t_stop = time.time_ns()
        # the longest source and reason the schema allows: the hold cause quoting them must not break anything
        r.estop.put(source="test-" + "s" * 59, reason=("fault test " * 20)[:200], engaged=True)
        h = r.wait_hold_goal(t_stop)
        cause = r.hold_cause_after(t_stop)
        dev = r.check_goals_after_hold(h)
        _hold_report(r, "e-stop", h, None, t_stop, dev, cause)
        assert cause.startswith("e-stop (test-sss") and "fault test" in cause
        got = r.health.wait(lambda it: next((x for x in reversed(it) if x[1] == "winch" and x[0] > t_stop
                                             and x[3].get("estop_holds", 0) >= 1), None), 5.0)
        assert got, "the winch service did not hold on the e-stop"
        assert r.stack.procs["control"].poll() is None and r.watcher.is_alive("control")
        move, offset, platform = r.check_winches_after_hold(h, dev)
        print(f"e-stop: winches moved {1e3 * move:.3f} mm (peak to peak) 0.1-0.6 s after the hold, {1e3 * offset:.3f} mm "
              f"from the hold goal at 0.6 s; platform moved {1e3 * platform:.2f} mm; "
              f"winch estop_holds {got[3]['estop_holds']}")
        # while engaged: arm and start together are not obeyed
        k = len(r.goals)
        t_try = time.time_ns()
        r.cmd.put(mode="", action="arm", args={})
        r.cmd.put(mode="dvs", action="start", args=SLOW_SQUARE)
        assert r.goals.wait(lambda it: len(it) > k + 50, 10.0)
        g = r.goals.snapshot()[k:]
        n_pos = sum(1 for x in g if x[3] == "position")
        st = r.status.wait(lambda it: it and it[-1][0] > t_try + 200_000_000 and it[-1], 5.0)
        print(f"e-stop engaged: arm+start gave {n_pos} position goals, then mode {st[1]} armed {st[2]}")
        assert n_pos == 0, "the control ran a law while the e-stop was engaged"
        assert st[1] == "hold" and not st[2] and "e-stop" in st[3]
        assert max(float(np.abs(x[2] - g[0][2]).max()) for x in g) < MAX_GOAL_MOVE_M
        assert r.winch_move_after(t_try) < MAX_GOAL_MOVE_M
        # release: still holding without an arm, and a start without arm is refused
        t_rel = time.time_ns()
        r.estop.put(source="test", reason="released", engaged=False)
        r.cmd.put(mode="dvs", action="start", args=SLOW_SQUARE)
        st = r.status.wait(lambda it: it and it[-1][0] > t_rel + 500_000_000 and it[-1], 5.0)
        assert st[1] == "hold" and not st[2], st
        g = [x for x in r.goals.snapshot() if x[1] > t_rel]
        assert g and all(x[3] == "hold" for x in g)
        # arm and start: the control runs again and the winch follows the goals
        t_arm = r.start_dvs()
        w0 = [p for _, st_, p in r.wstate.snapshot() if st_ <= t_arm][-1]
        moved = r.wstate.wait(lambda it: float(np.abs(it[-1][2] - w0).max()) > 2e-3, 10.0)
        assert moved, "the winch did not follow after the release"
        assert r.last_status()[1] == "dvs"
        r.cmd.put(mode="", action="stop", args={})


def test_winch_killed_and_restarted(tmp_path):
    with rig(tmp_path) as r:
        r.start_dvs()
        winch = r.stack.procs["winch"]
        max_age = int(r.robot.config["control"]["max_winch_age_ms"] * 1e6)
        r.killed.add("winch")
        t_kill = time.time_ns()
        os.kill(winch.pid, signal.SIGKILL)
        h = r.wait_hold_goal(t_kill)
        assert r.watcher.wait("winch", False, 10.0)
        alive_s = (r.watcher.changed_ns("winch") - t_kill) * 1e-9
        cause = r.hold_cause_after(t_kill)
        winch.wait(timeout=5.0)
        g = r.goals.snapshot()
        hold = g[h]
        last_state = max(st for _, st, _ in r.wstate.snapshot() if st <= hold[1])
        assert r.goals.wait(lambda it: len(it) >= h + 50, 10.0)
        after = r.goals.snapshot()[h:]
        before = [x for x in g[:h] if x[3] == "position"][-1]
        d_last = max(float(np.abs(x[2] - before[2]).max()) for x in after)
        drift = max(float(np.abs(x[2] - after[0][2]).max()) for x in after)
        print(f"\nwinch SIGKILL: hold {_ms(hold[1] - t_kill):.1f} ms after the kill "
              f"(winch state stale at +{_ms(last_state + max_age - t_kill):.1f} ms); cause {cause!r}; "
              f"liveliness loss seen {1e3 * alive_s:.1f} ms after the kill; goals after the hold "
              f"{1e3 * d_last:.3f} mm from the last goal, drift {1e3 * drift:.3f} mm")
        assert "winch" in cause
        assert all(x[3] == "hold" for x in after)
        assert drift < MAX_GOAL_MOVE_M
        assert d_last < (MAX_SERVO_ERROR_M if HOLD_AT_PRESENT_POSITIONS else MAX_GOAL_MOVE_M)
        assert (hold[1] - t_kill) * 1e-9 < HOLD_BOUND_S + max_age * 1e-9
        assert 0 < alive_s < ALIVE_BOUND_S
        # restart it like systemd would; the control stays holding until armed
        t_restart = time.time_ns()
        p = r.restart("winch")
        assert r.watcher.wait("winch", True, 30.0), "the restarted winch service did not come up"
        assert r.wstate.wait(lambda it: it and it[-1][1] > t_restart, 30.0), "no winch state after the restart"
        up_s = (r.wstate.snapshot()[-1][1] - t_restart) * 1e-9
        st = r.status.wait(lambda it: it and it[-1][0] > t_restart + 300_000_000 and it[-1], 5.0)
        assert st[1] == "hold" and not st[2], st
        # the motors kept their torque (a warm start): the new process holds the goals they kept, and
        # the control's hold goals are the goals its state reports (the next law ramps from there)
        kept = next(g for s_, g in r.wgoals.snapshot() if s_ > t_restart)
        t_now = time.time_ns()
        assert r.goals.wait(lambda it: it and it[-1][0] > t_now, 5.0)
        new_hold = r.goals.snapshot()[-1]
        print(f"winch restart: goals kept {1e3 * float(np.abs(kept - after[-1][2]).max()):.3f} mm from the hold "
              f"goal before; control's hold goal {1e3 * float(np.abs(new_hold[2] - kept).max()):.4f} mm from them")
        assert any(ln.startswith("[winch2]") and "warm start" in ln for ln in r.lines), r.lines[-20:]
        assert new_hold[3] == "hold"
        np.testing.assert_allclose(new_hold[2], kept, atol=1e-9)
        t_arm = r.start_dvs()
        w0 = [pp for _, s_, pp in r.wstate.snapshot() if s_ <= t_arm][-1]
        assert r.wstate.wait(lambda it: float(np.abs(it[-1][2] - w0).max()) > 2e-3, 10.0), \
            "the restarted winch did not follow"
        print(f"winch restart: state again {up_s:.2f} s after the restart; DVS running again after arm")
        r.cmd.put(mode="", action="stop", args={})
        assert r.status.wait(lambda it: it and it[-1][1] == "hold", 5.0)
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=10.0) == 0
