"""Device faults through the whole stack (PiSaRo2 in the simulator): the IMU, the Dynamixel bus, a motor.

Each test starts one stack (`services.launcher.Stack`, private ports and run dir; the deployment input
age limits where the fault's effect is an input's age, the loaded machine's elsewhere), runs a slow DVS square and injects a device fault from the simulator's fault switch
(sim/faults.py): I2C errors and an accelerometer bias step on the IMU, corrupted status packets on the
Dynamixel bus, an overload hardware error on one motor. It checks what the services detect (their status
counters, the velocity flags, the winch state), how the control reacts (a hold with a cause, or going on
where that is safe) and what the motors of the emulator really hold (their Goal Position, read from the
simulator's shared motor table), and prints the figures.
"""

from __future__ import annotations

import bisect
import hashlib
import threading
import time
from pathlib import Path

import numpy as np

from services.launcher import Stack
from services.winch import JUMP_FACTOR, max_goal_step_m
from stack import messages as M
from stack import robot as robot_mod
from stack import transport

from .stackutil import private_config
from .test_faults import MAX_GOAL_MOVE_M, SLOW_SQUARE, Log, Rig, _ms, rig

FLAGS = M.VELOCITY_FLAGS

SPORADIC_I2C_RATE = 0.2
"""Fraction of failed I2C reads of the sporadic phase (the estimate must stay valid)."""

CORRUPT_RATE = 0.10
"""Fraction of the Dynamixel status packets sent with a bad CRC."""

BIAS_STEP_MPS2 = (0.5, 0.0, 0.0)
"""Accelerometer bias step (IMU frame, m/s^2): 0.27 m/s of error on the high-passed velocity at 0.3 Hz."""

FAULT_MOTOR_ID = 2
"""Motor that reports the overload (bus ID; cable index ID - 1 on PiSaRo2)."""

SAMPLE_PERIOD_S = 0.002
SAMPLER_LAG_NS = 10_000_000
"""A read of the motor table older than this before a reference time does not stand for the table then."""
"""Period of the test's reads of the emulator's motor table, s."""

DETECT_BOUND_S = 10.0
"""Generous bound on a detection (the design values are 10 ms for the I2C errors, about 1.5 s for the
bias step, one bus cycle for a hardware error)."""


# ------------------------------------------------------------------ the emulator's motors
class MotorSampler:
    """Reads what the emulated XM430s hold (the simulator's shared motor table, sim/dynamixel/shared.py).

    Keeps a row per change: ``(time_ns, goal ticks, torque on, Hardware Error Status)``, motor order.
    """

    def __init__(self, robot):
        from sim.dynamixel.shared import MotorTable

        run_dir = Path(robot.config["services"]["run_dir"])
        tag = hashlib.sha1(str(run_dir.resolve()).encode()).hexdigest()[:8]
        self.table = MotorTable.open(f"cdpr-{robot.name}-motors-{tag}", robot.n_cables)
        self.log = Log()
        self.reads: list[int] = []          # time_ns of every read of the table, changed or not
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="motor-sampler", daemon=True)
        self._thread.start()

    def _run(self):
        from sim.dynamixel.shared import FIELDS
        cols = [FIELDS.index("goal_ticks"), FIELDS.index("torque_on"), FIELDS.index("Hardware_Error_Status")]
        last = None
        while not self._stop.wait(SAMPLE_PERIOD_S):
            rows = self.table.rows
            if rows is None:
                return
            snap = rows[:, cols].astype(np.int64)
            t = time.time_ns()                 # one stamp for the read and its row (a row is a change)
            key = snap.tobytes()
            if key != last:
                last = key
                self.log.append((t, snap[:, 0].copy(), snap[:, 1].copy(), snap[:, 2].copy()))
            self.reads.append(t)

    def close(self):
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.table.close()


class DeviceRig(Rig):
    """`tests.services.test_faults.Rig` with the velocity flags, the full winch state, the e-stops and the
    emulator's motor table recorded too.

    ``tolerant``: the input age limits of a loaded test machine (`stackutil.LOADED_MACHINE_AGES`) instead of
    the deployment ones, for the faults whose effect is not an input's age (the deployment 40 ms make a
    loaded 2-core machine hold now and then on a late frame, which is not the fault under test).
    """

    def __init__(self, tmp_path, tolerant: bool = False, replace: dict | None = None):
        super().__init__(tmp_path)
        if tolerant or replace:
            self.cfg = private_config(tmp_path, tolerant=tolerant, replace=replace)
            self.robot = robot_mod.load(self.cfg)
            self.stack = Stack(self.cfg, sim=True, log=self.lines.append)

    def _on_state(self, r) -> None:
        super()._on_state(r)
        self.wfull.append((r.recv_ns, int(r.msg.stamp_ns), tuple(r.msg.error_bits), bool(r.msg.torque)))

    def start(self):
        self.wfull = Log()          # filled by _on_state, the rig's one winch state subscription
        super().start()
        s, n = self.session, self.name
        dims = {"n": self.robot.n_cables, "dof": self.robot.dof}
        self.vel, self.estops, self.xdot = Log(), Log(), Log()
        self.subs += [
            transport.Latest(s, M.sim_truth(n), M.TRUTH, dims=dims, on_message=lambda r: self.xdot.append(
                (int(r.msg.stamp_ns), np.array(r.msg.Xdot)))),
            transport.Latest(s, M.imu_velocity(n), M.VELOCITY, dims=dims, on_message=lambda r: self.vel.append(
                (r.recv_ns, int(r.msg.stamp_ns), int(r.msg.flags), np.array(r.msg.Xdot)))),
            transport.Latest(s, M.estop(n), M.ESTOP, on_message=lambda r: self.estops.append(
                (r.recv_ns, r.msg.source, r.msg.reason, r.msg.engaged is not False))),
        ]
        self.motors = MotorSampler(self.robot)
        self._closers.insert(0, self.motors.close)
        ids = list(self.robot.winch.ids)
        w = self.robot.config["services"]["winch"]
        self.ids = ids
        self.zero_l2 = np.asarray(w["zero_l2_m"], float)
        self.direction = np.asarray(w["direction"], float)
        self.m_per_tick = self.robot.winch.radius_m * 2.0 * np.pi / self.robot.winch.pulses_per_rev
        assert self.motors.log.wait(lambda it: len(it) > 0, 10.0), "no motor table"
        return self

    # ---- helpers
    def ticks_to_l2(self, ticks) -> np.ndarray:
        return self.zero_l2 + self.direction * self.m_per_tick * np.asarray(ticks, float)

    def sim_fault(self, device: str, fault: str, **kw):
        self.fault.put(device=device, fault=fault, **kw)

    def counters(self, service: str, after_ns: int = 0, timeout_s: float = 5.0, pred=None) -> dict:
        """Counters of the first status of ``service`` received after ``after_ns`` (and satisfying
        ``pred(counters, state)``)."""
        got = self.health.wait(lambda it: next((x for x in reversed(it) if x[1] == service and x[0] > after_ns
                                                and (pred is None or pred(x[3], x[2]))), None), timeout_s)
        assert got, f"no status of {service}" + ("" if pred is None else " satisfying the condition")
        return dict(got[3], state=got[2])

    def state_rate(self, t0_ns: int, t1_ns: int) -> float:
        """Winch states received by this test in [t0, t1), per second (a loaded test process may miss some)."""
        k = sum(1 for _, st, _ in self.wstate.snapshot() if t0_ns <= st < t1_ns)
        return k / ((t1_ns - t0_ns) * 1e-9)

    def cycle_rate(self, t0_ns: int, t1_ns: int) -> float:
        """Published winch states per second between the winch statuses nearest to t0 and t1 (the service's
        own ``cycles`` counter: one state per successful cycle)."""
        st = [(rv, c.get("cycles", 0)) for rv, svc, _, c, _ in self.health.snapshot() if svc == "winch"]
        a = min(st, key=lambda x: abs(x[0] - t0_ns))
        b = min((x for x in st if x[0] > a[0]), key=lambda x: abs(x[0] - t1_ns), default=a)
        return (b[1] - a[1]) / max(1e-9, (b[0] - a[0]) * 1e-9)

    def wait_until(self, t_ns: int, log: Log | None = None, timeout_s: float = 10.0):
        """Wait until ``log`` (default: the winch state) has an entry received after ``t_ns``."""
        log = log or self.wstate
        assert log.wait(lambda it: it and it[-1][0] > t_ns, timeout_s), "no message"

    def motor_goal_motion(self, t0_ns: int, t1_ns: int, motors) -> float:
        """Largest change (m) of the Goal Position the emulated ``motors`` (indices) hold, from their goal
        at ``t0_ns`` to any goal read up to ``t1_ns``.

        The goal at ``t0_ns`` is the one of the sampler's last read before it. When that read is older than
        `SAMPLER_LAG_NS` (a stall of the test process on a loaded machine), the goals applied between it and
        ``t0_ns`` are unknown and the reference is the first read after ``t0_ns`` instead."""
        reads = list(self.motors.reads)        # before the rows: every read listed has its row
        rows = self.motors.log.snapshot()
        k = bisect.bisect_right(reads, t0_ns)
        if k and t0_ns - reads[k - 1] <= SAMPLER_LAG_NS:
            t_ref = reads[k - 1]
        else:
            t_ref = reads[k] if k < len(reads) else t0_ns
        ref = [r for r in rows if r[0] <= t_ref][-1][1]
        later = [r[1] for r in rows if t_ref < r[0] <= t1_ns] or [ref]
        k = list(motors)
        return max(float(np.abs(self.ticks_to_l2(g)[k] - self.ticks_to_l2(ref)[k]).max()) for g in later)


def device_rig(tmp_path, tolerant: bool = False, replace: dict | None = None):
    return rig(tmp_path, tolerant, cls=DeviceRig, replace=replace)


def _velocity_error(r: DeviceRig, t0_ns: int, t1_ns: int) -> tuple[float, int]:
    """RMS (m/s) of the in-plane IMU velocity estimate minus the true velocity, over the messages stamped in
    [t0, t1) that are not flagged stale, and their count."""
    truth = r.xdot.snapshot()
    ts = np.array([st for st, _ in truth], float)
    V = np.array([v for _, v in truth])
    est = [(st, v) for _, st, f, v in r.vel.snapshot() if t0_ns <= st < t1_ns and not f & FLAGS["stale"]]
    if not est or len(ts) < 2:
        return float("nan"), 0
    e = [v[:2] - np.array([np.interp(st, ts, V[:, 0]), np.interp(st, ts, V[:, 1])]) for st, v in est]
    return float(np.sqrt(np.mean(np.square(e)))), len(est)


# ------------------------------------------------------------------ IMU
def test_bias_step_detector_in_the_world_frame_ignores_sway():
    """The IMU service's bias-step detection (services/imu.py): the in-plane linear acceleration in the world
    frame has a zero mean on a swaying platform, so a bias step is flagged once, after the hold time; the
    same detector on the IMU-frame specific force, with its rotation gate, is re-anchored by the sway and
    misses it (what the DVS loop did to it on the stack)."""
    import math

    from services.imu import BiasStepDetector
    from stack.estimation import planar_specific_force_to_world

    g, dt, t_step = 9.81, 1e-3, 4.0
    rng = np.random.default_rng(1)
    world = BiasStepDetector(gyro_quiet_rps=math.inf)
    world.reset((0.0, 0.0))
    imu_frame = BiasStepDetector()
    imu_frame.reset((0.0, g))
    flagged = {"world": None, "imu": None}
    for i in range(int(8.0 / dt)):
        t = i * dt
        w = 2 * math.pi * 1.2
        th, wz = 0.02 * math.sin(w * t), 0.02 * w * math.cos(w * t)      # 20 mrad of sway at 1.2 Hz
        ax = -0.005 * (2 * math.pi * 0.8) ** 2 * math.sin(2 * math.pi * 0.8 * t)   # 5 mm of swing at 0.8 Hz
        c, s_ = math.cos(th), math.sin(th)
        fx, fz = c * ax + s_ * g, -s_ * ax + c * g        # specific force in the platform (IMU) frame
        if t >= t_step:
            fx += 0.5
        fx, fz = fx + rng.normal(0, 0.04), fz + rng.normal(0, 0.04)
        wx, wzz = planar_specific_force_to_world(th + rng.normal(0, 1e-3), fx, fz, g)
        if world.update(t, wx, wzz, wz) and flagged["world"] is None:
            flagged["world"] = t
        if imu_frame.update(t, fx, fz, wz) and flagged["imu"] is None:
            flagged["imu"] = t
    print(f"\nbias step 0.5 m/s^2 on a swaying platform: flagged {flagged['world'] - t_step:.2f} s after it in the "
          f"world frame; IMU frame with the rotation gate: {flagged['imu']}")
    assert flagged["world"] is not None and 1.0 <= flagged["world"] - t_step < 2.5 and world.events == 1
    assert flagged["imu"] is None
    world.reanchor()                # a jump of the orientation: the old reference means nothing
    assert not world.suspected and not world.update(8.0, wx, wzz, 0.0)


def test_bias_step_detector_started_on_a_swing_peak_does_not_latch_a_false_step():
    """A restarted IMU service that reuses its calibration starts the detector without a known mean
    (reset()), while the platform still swings: its first sample sits a swing's acceleration off the
    mean. That seed must not become the reference (the fast mean moves 0.8 m/s^2 away from it, and a
    reference frozen while a step is suspected would hold the robot for good); a real step after the
    warm-up is still flagged."""
    import math

    from services.imu import BiasStepDetector

    dt, w = 2e-3, 2 * math.pi * 0.8                      # the IMU at 500 Hz; a 0.8 Hz swing
    amp = 0.03 * w ** 2                                  # 3 cm of swing: 0.76 m/s^2 at its peaks
    det = BiasStepDetector(gyro_quiet_rps=math.inf)
    det.reset()
    flags = []
    t_step = 10.0
    for i in range(int(14.0 / dt)):
        t = i * dt
        ax = amp * math.cos(w * t)                        # starts on a peak
        if t >= t_step:
            ax += 0.5
        if det.update(t, ax, 0.0, 0.0):
            flags.append(t)
    assert flags and min(flags) >= t_step + det.hold, flags[:3]       # no false step before t_step
    assert det.events == 1


def test_imu_i2c_errors_sporadic_go_on_persistent_hold(tmp_path):
    """Sporadic I2C errors: each published velocity still comes from a real sample (a skipped read only
    lengthens one integration step), so the estimate stays valid: flagged ``bus_error``, the control goes
    on. Persistent errors: the IMU service flags the velocity ``stale`` (zeros) after 10 failed reads and
    turns degraded; the control holds with a cause, its goals frozen; re-arm resumes after the clear."""
    with device_rig(tmp_path, tolerant=True) as r:
        r.start_dvs()
        # ---- sporadic
        t_on = time.time_ns()
        imu0 = r.counters("imu", t_on - 10**9)
        r.sim_fault("imu", "i2c_errors", rate=SPORADIC_I2C_RATE)
        r.wait_until(t_on + 1_500_000_000, r.vel)
        t_end = time.time_ns()
        imu1 = r.counters("imu", t_end)
        msgs = [x for x in r.vel.snapshot() if t_on + 200_000_000 <= x[1] < t_end]
        flagged = sum(1 for x in msgs if x[2] & FLAGS["bus_error"])
        stale = sum(1 for x in msgs if x[2] & FLAGS["stale"])
        st = r.last_status()
        holds = [x for x in r.status.snapshot() if x[0] > t_on and x[1] == "hold"]
        errors = imu1.get("bus_errors", 0) - imu0.get("bus_errors", 0)
        rate_hz = len(msgs) / ((t_end - t_on - 200_000_000) * 1e-9)
        e_before, _ = _velocity_error(r, t_on - 1_300_000_000, t_on)
        e_during, _ = _velocity_error(r, t_on + 200_000_000, t_end)
        print(f"\nIMU {SPORADIC_I2C_RATE:.0%} I2C errors: {errors} read errors counted, {flagged} of {len(msgs)} "
              f"velocities flagged bus_error ({flagged / max(1, len(msgs)):.0%}), {stale} stale; velocity rate "
              f"{rate_hz:.0f} Hz; velocity error (RMS, vs the truth; this loaded machine's missed ticks weigh on it) "
              f"{1e3 * e_during:.1f} mm/s during the errors, {1e3 * e_before:.1f} mm/s before; control "
              + (f"held: {holds[0][3]!r}" if holds else f"ran on ({st[1]!r})"))
        assert errors > 50 and flagged > 0.05 * len(msgs) and stale == 0
        # a skipped read lengthens one integration step: the estimate does not jump across it. Judged on the
        # estimate's error against the truth: the platform's own velocity change over a longer step (a read
        # skipped during a stall of this loaded machine spans tens of ms of DVS motion) is no jump
        truth = r.xdot.snapshot()
        ts = np.array([st for st, _ in truth], float)
        V = np.array([x for _, x in truth])
        v = [(st, f, x[:2] - np.array([np.interp(st, ts, V[:, 0]), np.interp(st, ts, V[:, 1])]))
             for _, st, f, x in r.vel.snapshot() if t_on + 200_000_000 <= st < t_end]
        steps = [(bool(f & FLAGS["bus_error"]), float(np.abs(eb - ea).max()), (sb - sa) * 1e-6)
                 for (sa, _, ea), (sb, f, eb) in zip(v, v[1:])]
        jump_skip, dt_skip = max((d, dt) for skip, d, dt in steps if skip)
        jump_normal = max(d for skip, d, _ in steps if not skip)
        print(f"IMU {SPORADIC_I2C_RATE:.0%} I2C errors: largest change of the velocity error across a skipped read "
              f"{1e3 * jump_skip:.2f} mm/s (over {dt_skip:.1f} ms), between consecutive reads {1e3 * jump_normal:.2f} mm/s")
        assert jump_skip <= 3.0 * jump_normal + 1e-3, "the estimate jumps across skipped reads"
        # the flagged velocities do not stop the control (a late frame on this loaded machine might)
        # what the errors could wrongly cause: a doubtful flag or a velocity flagged stale (infinite age); a
        # velocity merely late by a stall of this loaded machine ("stale velocity (1xx ms > 100 ms)") is not it
        wrong = [x for x in holds if "velocity flagged" in x[3] or x[3].startswith("stale velocity (inf")]
        assert not wrong, "the control held on sporadic, flagged I2C errors"
        if holds:
            r.start_dvs()
        # ---- persistent
        t_fault = time.time_ns()
        r.sim_fault("imu", "i2c_errors", rate=1.0)
        first_stale = r.vel.wait(lambda it: next((x for x in it if x[1] > t_fault and x[2] & FLAGS["stale"]),
                                                 None), DETECT_BOUND_S)
        assert first_stale, "the IMU service did not flag the velocity stale"
        assert first_stale[2] & FLAGS["bus_error"] and not first_stale[3].any()
        h = r.wait_hold_goal(t_fault)
        cause = r.hold_cause_after(t_fault)
        dev = r.check_goals_after_hold(h)
        hold_ns = r.goals.snapshot()[h][1]
        deg = r.counters("imu", t_fault, pred=lambda c, s: s == "degraded")
        motion = r.motor_goal_motion(hold_ns, hold_ns + 600_000_000, range(len(r.ids)))
        print(f"IMU I2C errors 100 %: velocity flagged stale {_ms(first_stale[1] - t_fault):.1f} ms after the "
              f"fault, hold {_ms(hold_ns - first_stale[1]):.1f} ms after that; cause {cause!r}; imu state "
              f"{deg['state']}, bus_errors {deg.get('bus_errors')}; goals after the hold: "
              f"{1e3 * dev['from_last_goal']:.3f} mm from the last goal, drift {1e3 * dev['drift']:.3f} mm; "
              f"emulated motors' goals moved {1e3 * motion:.3f} mm in 0.6 s after the hold")
        assert "velocity" in cause
        assert motion < MAX_GOAL_MOVE_M
        # ---- clear: valid velocities again, the control holds until armed, then runs
        t_clear = time.time_ns()
        r.sim_fault("imu", "none")
        good = r.vel.wait(lambda it: next((x for x in it if x[1] > t_clear and not x[2] & FLAGS["stale"]), None),
                          DETECT_BOUND_S)
        assert good and good[2] & FLAGS["integrator_reset"], good
        st = r.status.wait(lambda it: it and it[-1][0] > good[0] + 100_000_000 and it[-1], 5.0)
        assert st[1] == "hold" and not st[2], st
        r.counters("imu", good[0], pred=lambda c, s: s == "running")
        t_arm = r.start_dvs()
        print(f"IMU I2C errors cleared: valid velocity {_ms(good[1] - t_clear):.1f} ms after the clear; "
              f"DVS running again {_ms(time.time_ns() - t_arm):.0f} ms after arm")
        r.cmd.put(mode="", action="stop", args={})


def test_imu_bias_step_is_flagged_and_the_control_holds(tmp_path):
    """An accelerometer bias step while DVS runs: the IMU service flags ``bias_step`` (and counts it); the
    velocity is then wrong by about b / (2 pi f_c), so the control must hold (any doubt: hold)."""
    with device_rig(tmp_path, tolerant=True) as r:
        r.start_dvs({"side_m": 0.02, "speed_mps": 0.01})
        t_fault = time.time_ns()
        r.sim_fault("imu", "bias_step", accel=list(BIAS_STEP_MPS2))
        first = r.vel.wait(lambda it: next((x for x in it if x[1] > t_fault and x[2] & FLAGS["bias_step"]), None),
                           DETECT_BOUND_S)
        assert first, "the bias step was not flagged"
        t_det = first[1]
        assert not any(x[2] & FLAGS["bias_step"] for x in r.vel.snapshot() if x[1] < t_fault)
        c = r.counters("imu", t_det, pred=lambda c, s: c.get("bias_steps", 0) >= 1)
        # the platform's motion between the step and its detection (true pose, m)
        assert r.truth.wait(lambda it: it and it[-1][0] > t_det, 5.0)
        X = [x for st, x in r.truth.snapshot() if t_fault <= st <= t_det]
        moved = float(np.linalg.norm(X[-1][:2] - X[0][:2])) if X else float("nan")
        print(f"\nIMU bias step {BIAS_STEP_MPS2} m/s^2: flagged {_ms(t_det - t_fault):.0f} ms after the step "
              f"(bias_steps {c.get('bias_steps')}); the platform moved {1e3 * moved:.2f} mm meanwhile")
        pre = [x for x in r.status.snapshot() if x[0] <= t_det]
        running = bool(pre) and pre[-1][1] == "dvs"
        if not running and pre and pre[-1][3].startswith("stale "):
            # a stall of this loaded machine held DVS before the flag came: a start must now be refused on it
            t_re = time.time_ns()
            r.cmd.put(mode="", action="arm", args={})
            r.cmd.put(mode="dvs", action="start", args={"side_m": 0.02, "speed_mps": 0.01})
            refused = r.status.wait(lambda it: next((x for x in it if x[0] > t_re and x[1] == "hold" and (
                "bias" in x[3] or "velocity flagged" in x[3])), None), 5.0)
            print(f"IMU bias step: DVS had held on {pre[-1][3]!r} before the flag; a new start holds on "
                  f"{refused[3] if refused else None!r}")
            assert refused, f"a start ran despite the bias_step flag: {r.last_status()}"
            return
        assert running, f"DVS was not running when the step was flagged: {pre[-1] if pre else None}"
        h = r.wait_hold_goal(t_det)
        cause = r.hold_cause_after(t_det)
        dev = r.check_goals_after_hold(h)
        hold_ns = r.goals.snapshot()[h][1]
        print(f"IMU bias step: hold {_ms(hold_ns - t_det):.1f} ms after the detection; cause {cause!r}; goals "
              f"after the hold {1e3 * dev['from_last_goal']:.3f} mm from the last goal, drift "
              f"{1e3 * dev['drift']:.3f} mm")
        assert "bias" in cause or "velocity" in cause


# ------------------------------------------------------------------ Dynamixel bus
GOAL_GAP_NS = 30_000_000
"""A gap of more than this between the control goals this test received (3 control periods) means the
test's own subscription lost some (zenoh drops express samples to a stalled subscriber): the motor goals
right after it cannot be judged and are counted apart."""


def _motor_goal_check(r: DeviceRig, t0_ns: int, t1_ns: int) -> tuple[float, float, int, int]:
    """Every Goal Position the emulated motors held in [t0, t1), against the position goals the control sent
    in the second before it: (largest excursion (m) outside their per-cable range, largest distance (m,
    worst cable) to the nearest of them, number of motor goals checked, number not judged because the
    test missed control goals just before them, see `GOAL_GAP_NS`).

    The winch service applies control goals, or moves towards one at its speed limit (a clamped goal, on
    the segment from its last goal to the new one), so a right goal lies in the range of the recent control
    goals and within the clamp of one of them; a goal decoded from a corrupted reply would not.
    """
    goals = [(st, l2) for _, st, l2, mode in r.goals.snapshot() if mode == "position"]
    stamps = np.array([st for st, _ in goals])
    L2 = np.array([l2 for _, l2 in goals])
    outside, nearest, k, skipped = 0.0, 0.0, 0, 0
    for t, ticks, _, _ in r.motors.log.snapshot():
        if not t0_ns <= t < t1_ns:
            continue
        lo, hi = np.searchsorted(stamps, t - 1_000_000_000), np.searchsorted(stamps, t)
        recent = stamps[np.searchsorted(stamps, t - 100_000_000):hi]
        if len(recent) and np.diff(np.append(recent, t)).max() > GOAL_GAP_NS:
            skipped += 1
            continue
        cand = L2[lo:hi] if hi > lo else L2[max(0, hi - 1):hi]
        l2 = r.ticks_to_l2(ticks)
        out = np.maximum(cand.min(axis=0) - l2, l2 - cand.max(axis=0)).max() - r.m_per_tick
        outside = max(outside, float(out))
        nearest = max(nearest, float(np.abs(cand - l2).max(axis=1).min()))
        k += 1
    return outside, nearest, k, skipped


def test_dynamixel_replies_corrupted_10_percent(tmp_path):
    """10 % of the status packets with a bad CRC while DVS runs: the driver rejects them (CRC) and retries,
    so no wrong goal reaches a motor (every Goal Position the emulated motors hold is one the control
    sent); the retries are counted; the winch state keeps flowing (the cycles with retries take longer);
    the control goes on, or holds with a cause if the winch state goes stale."""
    # the winch state's deployment age limit (what this fault may exceed); the loaded machine's for the
    # camera and the IMU, whose late messages are not the fault under test
    with device_rig(tmp_path, tolerant=True, replace={r"^max_winch_age_ms = .*$": "max_winch_age_ms = 150.0"}) as r:
        r.wait_until(r.wstate.snapshot()[0][0] + 1_700_000_000)      # a clean reference: 1.5 s of winch state
        r.start_dvs()
        t_on = time.time_ns()
        w0 = r.counters("winch", t_on - 1_500_000_000)
        t_b = t_on - 1_500_000_000
        rate_before = r.state_rate(t_b, t_on)
        r.sim_fault("dynamixel", "corrupt", rate=CORRUPT_RATE)
        restarts = []
        while time.time_ns() < t_on + 3_000_000_000:     # keep the square going through the window
            r.wait_until(time.time_ns() + 200_000_000)
            st = r.last_status()
            if st[1] == "hold":
                restarts.append(st[3])
                if "winch bus" in st[3]:    # the winch service's e-stop after consecutive failed cycles
                    r.estop.put(source="test", reason="bus checked", engaged=False)
                r.start_dvs()
        t_off = time.time_ns()
        # counters as of the fault's end: the bus counters are refreshed every 200 cycles
        w1 = r.counters("winch", t_off + 1_200_000_000, timeout_s=10.0)
        r.sim_fault("dynamixel", "none")
        rate_during = r.state_rate(t_on + 200_000_000, t_off)
        cycles_before, cycles_during = r.cycle_rate(t_b, t_on), r.cycle_rate(t_on, t_off)
        outside, nearest, checked, unjudged = _motor_goal_check(r, t_on, t_off)
        d = {k: w1.get(k, 0) - w0.get(k, 0) for k in ("bus_retries", "bus_crc_errors", "bus_timeouts",
                                                       "bus_failures", "cycles", "goals_applied", "goal_jump",
                                                       "goal_clamped", "goal_stale", "goal_invalid")}
        holds = sorted({x[3] for x in r.status.snapshot() if t_on < x[0] <= t_off and x[1] == "hold"})
        gaps = np.diff([st for _, st, _ in r.wstate.snapshot() if t_on <= st < t_off])
        print(f"\nDynamixel {CORRUPT_RATE:.0%} corrupted replies for {(t_off - t_on) * 1e-9:.1f} s: retries "
              f"{d['bus_retries']}, CRC errors {d['bus_crc_errors']}, timeouts {d['bus_timeouts']}, failed cycles "
              f"{d['bus_failures']} of {d['cycles']}; winch state published at {cycles_during:.0f} Hz (before "
              f"{cycles_before:.0f} Hz), received here at {rate_during:.0f} Hz (before {rate_before:.0f} Hz), longest "
              f"gap {_ms(gaps.max()):.1f} ms; goals applied {d['goals_applied']}, refused jumps "
              f"{d['goal_jump']}, clamped {d['goal_clamped']}, stale {d['goal_stale']}, invalid {d['goal_invalid']}; "
              f"{checked} motor goals checked ({unjudged} not judged: this test missed control goals before them): at most "
                  f"{1e3 * max(outside, 0.0):.3f} mm outside the range of the control "
              f"goals, {1e3 * nearest:.3f} mm from the nearest one; control "
              + (f"held (and re-armed {len(restarts)} time(s)): {holds}" if holds else "ran on"))
        assert d["bus_retries"] > 0 and d["bus_crc_errors"] > 0
        assert checked > 50 and unjudged <= checked // 4, (checked, unjudged)
        assert outside <= 0.0, "a motor holds a goal outside those the control sent"
        period = 1.0 / r.robot.config["services"]["winch"]["rate_hz"]
        assert nearest < JUMP_FACTOR * max_goal_step_m(r.robot.winch.max_cable_speed_mps, period)
        assert d["goal_jump"] == 0 and d["goal_invalid"] == 0
        assert cycles_during > 0.3 * cycles_before
        assert r.watcher.alive() >= {"sim", "winch", "imu", "camera", "control"}
        # only a stale input (the winch state, or a late message of this loaded machine) or the winch
        # service's e-stop after consecutive failed cycles may stop the square (a wrong goal would show as
        # a tracking error, a slack or overloaded cable, a failed law)
        assert all(c.startswith("stale ") or c.startswith("e-stop (winch: winch bus:") for c in holds), holds
        # the bus is clean again: the retries stop
        # (the bus counters are refreshed every STATS_EVERY cycles: c0 is a refresh made wholly after the
        # clear, c1 one at least two refreshes later)
        from services.winch import STATS_EVERY
        t_clean = time.time_ns()
        ref = r.counters("winch", t_clean, timeout_s=10.0)
        c0 = r.counters("winch", t_clean, timeout_s=15.0,
                        pred=lambda c, _: c.get("cycles", 0) >= ref.get("cycles", 0) + 2 * STATS_EVERY)
        c1 = r.counters("winch", t_clean, timeout_s=15.0,
                        pred=lambda c, _: c.get("cycles", 0) >= c0.get("cycles", 0) + 2 * STATS_EVERY)
        assert c1.get("bus_crc_errors", 0) == c0.get("bus_crc_errors", 0)
        r.cmd.put(mode="", action="stop", args={})


# ------------------------------------------------------------------ a motor's hardware error
def test_motor_overload_holds_names_the_motor_and_rearm_resumes(tmp_path):
    """An overload (Hardware Error Status 0x20) on one motor while DVS runs: the winch service holds all
    winches at their last goals, names the motor (winch state, status counters, its e-stop) and the control
    holds with a cause naming it; no goal of the other motors moves. The hardware error is latched (the sim
    clearing its faults does not clear it); the e-stop release reboots the motor (torque on where it is),
    and the control runs again only after an arm."""
    with device_rig(tmp_path) as r:
        n = len(r.ids)
        k = r.ids.index(FAULT_MOTOR_ID)
        others = [j for j in range(n) if j != k]
        r.start_dvs()
        t_fault = time.time_ns()
        r.sim_fault("dynamixel", "hardware_error", id=FAULT_MOTOR_ID, bits=0x20)
        ws = r.wfull.wait(lambda it: next((x for x in it if x[0] > t_fault and x[2][k] == 0x20), None),
                          DETECT_BOUND_S)
        assert ws, "the winch state does not report the hardware error"
        assert not ws[3] and all(ws[2][j] == 0 for j in others), ws
        es = r.estops.wait(lambda it: next((x for x in it if x[0] > t_fault and x[1] == "winch" and x[3]), None),
                           DETECT_BOUND_S)
        assert es and es[2].startswith(f"motor {FAULT_MOTOR_ID}: hardware error 0x20 (OVERLOAD)"), es
        h = r.wait_hold_goal(t_fault)
        cause = r.hold_cause_after(t_fault)
        dev = r.check_goals_after_hold(h)
        hold_ns = r.goals.snapshot()[h][1]
        c = r.counters("winch", t_fault, pred=lambda c, s: c.get(f"fault_id{FAULT_MOTOR_ID}") == 0x20)
        # from the detection on (the winch state reporting it, plus the test's sampling lag) nothing moves
        others_motion = r.motor_goal_motion(ws[0] + 50_000_000, ws[0] + 1_000_000_000, others)
        others_from_fault = r.motor_goal_motion(t_fault, t_fault + 1_000_000_000, others)
        assert r.xdot.wait(lambda it: it and it[-1][0] > t_fault + 1_000_000_000, 5.0)
        X = [x for st, x in r.truth.snapshot() if t_fault <= st <= t_fault + 1_000_000_000]
        platform = float(np.linalg.norm(X[-1][:2] - X[0][:2]))
        print(f"\nmotor {FAULT_MOTOR_ID} overload: winch state names it {_ms(ws[1] - t_fault):.1f} ms after the fault "
              f"(error_bits {list(ws[2])}, torque {ws[3]}), e-stop {_ms(es[0] - t_fault):.1f} ms, control hold "
              f"{_ms(hold_ns - t_fault):.1f} ms; cause {cause!r}; winch {c['state']}, fault_id{FAULT_MOTOR_ID} "
              f"0x{c[f'fault_id{FAULT_MOTOR_ID}']:02x}, hw_faults {c.get('hw_faults')}; other motors' goals moved "
              f"{1e3 * others_motion:.3f} mm in the second after the detection ({1e3 * others_from_fault:.3f} mm "
              f"from the fault's injection, DVS goals applied before the detection); control goals after the hold "
              f"{1e3 * dev['from_last_goal']:.3f} mm from the last goal; platform moved {1e3 * platform:.2f} mm")
        # the winch state naming the fault or the winch service's e-stop, whichever reached control first
        assert f"motor {FAULT_MOTOR_ID}" in cause and ("e-stop" in cause or "hardware error 0x20" in cause), cause
        assert c["state"] == "degraded" and c.get("hw_faults") == 1
        assert others_motion < MAX_GOAL_MOVE_M
        # ---- the sim clears its faults: the motor keeps its latched error until a reboot
        t_clear = time.time_ns()
        r.sim_fault("dynamixel", "none")
        r.wait_until(t_clear + 300_000_000, r.wfull)
        last_state, last_row = r.wfull.snapshot()[-1], r.motors.log.snapshot()[-1]
        assert last_state[2][k] == 0x20, f"winch state after the sim's clear: {last_state}"
        assert last_row[3][k] == 0x20, f"emulated motors after the sim's clear: {last_row}"
        st = r.last_status()
        assert st[1] == "hold" and not st[2]
        # ---- release the e-stop: the winch service reboots the motor; the control holds until armed
        t_rel = time.time_ns()
        r.estop.put(source="test", reason="overload cleared", engaged=False)
        ok = r.wfull.wait(lambda it: next((x for x in it if x[0] > t_rel and not any(x[2]) and x[3]), None),
                          DETECT_BOUND_S)
        assert ok, "the motor was not rebooted after the release"
        c2 = r.counters("winch", ok[0], pred=lambda c, s: s == "running")
        assert c2.get("reboots") == 1 and f"fault_id{FAULT_MOTOR_ID}" not in c2
        assert r.motors.log.wait(lambda it: it[-1][2][k] == 1 and it[-1][3][k] == 0, 5.0), \
            "the emulated motor is not back with torque on and no hardware error"
        rows = r.motors.log.snapshot()
        g_before = [x for x in rows if x[0] <= t_rel][-1][1]
        g_after = rows[-1][1]
        reboot_step = float(abs(r.ticks_to_l2(g_after)[k] - r.ticks_to_l2(g_before)[k]))
        # from the detection on (DVS goals before it were applied, the start of a square moves them)
        others_total = r.motor_goal_motion(ws[0] + 50_000_000, ok[0] + 300_000_000, others)
        st = r.status.wait(lambda it: it and it[-1][0] > ok[0] + 200_000_000 and it[-1], 5.0)
        print(f"motor {FAULT_MOTOR_ID} reboot: cleared {_ms(ok[1] - t_rel):.1f} ms after the release (reboots "
              f"{c2.get('reboots')}); its goal re-based by {1e3 * reboot_step:.2f} mm to where it is; the other "
              f"motors' goals moved {1e3 * others_total:.3f} mm from the detection to after the reboot; control "
              f"{st[1]!r} armed {st[2]}")
        assert st[1] == "hold" and not st[2], st
        assert others_total < MAX_GOAL_MOVE_M
        # ---- arm and start: the stack runs again
        t_arm = r.start_dvs(SLOW_SQUARE)
        w0 = [p for _, s_, p in r.wstate.snapshot() if s_ <= t_arm][-1]
        assert r.wstate.wait(lambda it: float(np.abs(it[-1][2] - w0).max()) > 2e-3, 10.0), \
            "the winches did not follow after the re-arm"
        print(f"motor {FAULT_MOTOR_ID}: DVS running again after arm")
        r.cmd.put(mode="", action="stop", args={})
