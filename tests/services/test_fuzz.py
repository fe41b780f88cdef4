"""Seeded fuzzing of every key the services read, on a running stack (PiSaRo2 in the simulator).

Malformed msgpack, truncated payloads, non-maps, wrong versions and headers, missing and unknown fields,
wrong types and shapes, NaN/inf, huge arrays and out-of-range values are published on winch_goal,
mode_cmd, teleop_cmd, estop, imu_velocity, pose, winch_state, sim_frame and the simulator's fault key.
Every payload sent is first checked to fail `stack.messages.decode` with a MessageError (so any reader
must reject it). Then a few well-formed but unsafe messages follow (a winch goal 20 cm away, goals stamped
1 s in the past or the future, a start without arm). The control holds all along, every service stays
alive and keeps publishing, their ServiceStatus 'rejected' counters grow, and the winches do not move.
"""

from __future__ import annotations

import math
import time

import msgpack
import numpy as np

from sim.faults import SIM_FAULT, fault_key
from stack import messages as M
from stack.errors import MessageError

from .test_faults import rig

SEED = 20261213
PER_KEY = 30
"""Malformed payloads per key."""

WINCH_STILL_M = 0.5e-3
"""Largest motion of any winch while fuzzed (m): the winches hold (a refused 2 mm goal would show)."""

WRONG_VALUES = ({"a": 1}, "text", [["x"]], b"\x00\x01", 1e308, True, -1, 2**64 - 1, [], None,
                msgpack.ExtType(5, b"xx"), [1.0, "a", 3.0])


def _bases(robot, now_ns: int) -> dict:
    """Topic -> (key, schema, dims of the readers, a valid set of fields)."""
    n, z3 = robot.name, [0.0, 0.0, 0.0]
    dims = {"n": robot.n_cables, "dof": robot.dof}
    return {
        "winch_goal": (M.winch_goal(n), M.WINCH_GOAL, dims, {"l2": [1.0, 1.3, 1.0], "mode": "hold"}),
        "mode_cmd": (M.mode_cmd(n), M.MODE_COMMAND, dims, {"mode": "", "action": "hold", "args": {}}),
        "teleop_cmd": (M.teleop_cmd(n), M.TELEOP_COMMAND, dims, {"vel": z3, "buttons": [], "deadman": False}),
        "estop": (M.estop(n), M.ESTOP, dims, {"source": "fuzz", "reason": "fuzz", "engaged": False}),
        "imu_velocity": (M.imu_velocity(n), M.VELOCITY, dims, {"Xdot": z3, "flags": 0}),
        "pose": (M.pose(n), M.POSE, dims, {"X": z3, "valid": True, "reason": "", "frame_seq": 1,
                                          "frame_stamp_ns": now_ns, "detect_s": 0.001, "latency_s": 0.001}),
        "winch_state": (M.winch_state(n), M.WINCH_STATE, dims, {
            "position_m": [1.0, 1.3, 1.0], "velocity_mps": z3, "current_A": z3, "error_bits": [0, 0, 0],
            "torque": True}),
        "sim_frame": (M.sim_frame(n), M.FRAME, None, {"frame_seq": 1, "width": 640, "height": 480,
                                                      "pixel_format": "mono8", "shm_name": "cdpr-fuzz-none"}),
        "sim_fault": (fault_key(n), SIM_FAULT, {}, {"device": "camera", "fault": "none"}),
    }


def _out_of_range(rng, schema, name):
    f = schema.by_name[name]
    if f.choices:
        return "x" * int(rng.integers(1, 40))
    if f.kind == "str":
        return "y" * ((f.max_len or 100) + 1)
    if f.kind in ("list", "map") and f.max_len:
        k = f.max_len + 1
        return list(range(k)) if f.kind == "list" else {f"k{i}": i for i in range(k)}
    if f.kind == "bytes":
        return b"\x00" * 1_000_003           # does not make height x width
    if f.bounds:
        lo, hi = f.bounds
        v = hi * 2 + 1 if rng.random() < 0.5 else lo - 1 - abs(lo)
        return [v] * 3 if f.kind == "array" else (int(v) if f.kind == "int" else float(v))
    return None


def _mutate(rng, schema, base: dict, now_ns: int):
    """One malformed payload (bytes) and the name of its mutation."""
    msg = {"v": schema.version, "seq": int(rng.integers(0, 1000)), "stamp_ns": now_ns, **base}
    names = [f.name for f in schema.fields]
    kind = str(rng.choice(["garbage", "truncated", "not_map", "version", "header", "missing", "unknown",
                           "wrong_type", "shape", "nonfinite", "huge", "range"]))
    if kind == "garbage":
        return rng.bytes(int(rng.integers(0, 300))), kind
    if kind == "truncated":
        raw = msgpack.packb(msg, use_bin_type=True)
        return raw[: int(rng.integers(1, len(raw)))], kind
    if kind == "not_map":
        return msgpack.packb([1, "x", [1, 2], None, 3.5][int(rng.integers(5))]), kind
    if kind == "version":
        msg["v"] = [0, 2, -1, "1", 1.5, None, True][int(rng.integers(7))]
    elif kind == "header":
        k = str(rng.choice(["seq", "stamp_ns"]))
        v = [-1, "a", 1.5, None, 2**64 - 1][int(rng.integers(5))]
        if v is None:
            del msg[k]
        else:
            msg[k] = v
    elif kind == "missing":
        required = [f.name for f in schema.fields if f.required]
        del msg[str(rng.choice(required))]
    elif kind == "unknown":
        msg["zz_" + str(int(rng.integers(100)))] = 1
    elif kind == "wrong_type":
        msg[str(rng.choice(names))] = WRONG_VALUES[int(rng.integers(len(WRONG_VALUES)))]
    elif kind in ("shape", "nonfinite", "huge"):
        arrays = [f.name for f in schema.fields if f.kind in ("array", "float")]
        if not arrays:
            msg[str(rng.choice(names))] = [[1.0, 2.0], [3.0, 4.0]]
        else:
            name = str(rng.choice(arrays))
            is_array = schema.by_name[name].kind == "array"
            bad = [math.nan, math.inf, -math.inf][int(rng.integers(3))]
            if kind == "nonfinite":
                msg[name] = [1.0, bad, 0.0] if is_array else bad
            elif kind == "shape":
                msg[name] = [[1.0, 2.0], [3.0, 4.0]] if rng.random() < 0.5 else [0.5] * int(rng.choice([0, 2, 4, 7]))
            else:
                msg[name] = [0.25] * int(rng.choice([5_000, 20_000]))   # 45 kB (shape) or 180 kB (size)
    else:  # range
        name = str(rng.choice(names))
        v = _out_of_range(rng, schema, name)
        msg[name] = v if v is not None else [[0.0]]
    return msgpack.packb(msg, use_bin_type=True), kind


def _malformed(rng, robot, now_ns):
    """[(topic, key, payload, mutation)] of payloads that decode rejects, PER_KEY per key."""
    out, other_errors = [], []
    for topic, (key, schema, dims, base) in _bases(robot, now_ns).items():
        # the base itself must be valid: the mutation, not the base, makes the payload bad
        M.decode(schema, msgpack.packb({"v": schema.version, "seq": 0, "stamp_ns": now_ns, **base},
                                       use_bin_type=True), dims)
        got = 0
        while got < PER_KEY:
            payload, kind = _mutate(rng, schema, base, now_ns)
            try:
                M.decode(schema, payload, dims)
            except MessageError:
                out.append((topic, key, payload, kind))
                got += 1
            except Exception as exc:          # decode must raise MessageError and nothing else
                other_errors.append((topic, kind, repr(exc)))
    return out, other_errors


def test_fuzzed_inputs_are_rejected_and_nothing_moves(tmp_path):
    import zenoh

    rng = np.random.default_rng(SEED)
    with rig(tmp_path) as r:
        s = r.session
        services = ("sim", "router", "winch", "imu", "camera", "control")
        # baseline: a status of every service, fresh winch state
        assert r.health.wait(lambda it: {x[1] for x in it} >= set(services), 10.0), "missing ServiceStatus"
        t0 = time.time_ns()
        assert r.health.wait(lambda it: {x[1] for x in it if x[0] > t0} >= set(services), 10.0)
        base = {x[1]: (x[4], x[3]) for x in r.health.snapshot()}
        w0 = r.wstate.snapshot()[-1][2]
        k_goal0 = len(r.goals)
        cases, other_errors = _malformed(rng, r.robot, time.time_ns())
        assert not other_errors, other_errors[:5]
        rng.shuffle(cases)
        pubs = {key: s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                for _, key, _, _ in cases}
        n_alive_events = len(r.alive_log)
        t_fuzz = time.time_ns()
        for i, (topic, key, payload, kind) in enumerate(cases):
            pubs[key].put(payload)
            if i % 4 == 0:
                time.sleep(0.002)             # spread over the polls of the 100-200 Hz loops
        sizes = [len(c[2]) for c in cases]
        kinds = {}
        for c in cases:
            kinds[c[3]] = kinds.get(c[3], 0) + 1
        # well-formed but unsafe: a far goal, goals stamped in the past and the future, a start unarmed
        unsafe = [({"l2": list(w0 + 0.2), "mode": "position"}, 0),          # 20 cm away, fresh
                  ({"l2": list(w0 + 0.002), "mode": "position"}, -10**9),   # 2 mm, stamped 1 s ago
                  ({"l2": list(w0 + 0.002), "mode": "position"}, 10**9)]    # 2 mm, stamped in 1 s
        sent_position = 0
        for _ in range(20):
            for fields, offset in unsafe:
                payload = M.encode(M.WINCH_GOAL, seq=sent_position, stamp_ns=time.time_ns() + offset, **fields)
                pubs[M.winch_goal(r.name)].put(payload)
                sent_position += 1
                time.sleep(0.003)             # the winch polls the newest goal at 200 Hz
        r.cmd.put(mode="dvs", action="start", args={"side_m": 0.03, "speed_mps": 0.02})
        t_end = time.time_ns()
        # every reader with a callback counts every rejected payload it got; polled readers count the
        # rejected payloads that were the newest when they polled
        n_bad = {t: sum(1 for c in cases if c[0] == t) for t in _bases(r.robot, 0)}
        expect = {svc: n_bad["estop"] for svc in services}
        expect["control"] += n_bad["mode_cmd"]
        expect["camera"] += n_bad["sim_frame"]
        expect["sim"] += n_bad["sim_fault"]

        def grown(it):
            last = {}
            for x in it:
                if x[0] > t_end:
                    last[x[1]] = x
            if set(last) < set(services):
                return None
            return last if all(last[svc][4] - base[svc][0] >= expect[svc] for svc in services) else None
        last = r.health.wait(grown, 10.0)
        if not last:
            last = {x[1]: x for x in r.health.snapshot()}
        deltas = {svc: last[svc][4] - base[svc][0] for svc in services}
        print(f"\nfuzz: {len(cases)} malformed payloads ({min(sizes)}-{max(sizes)} bytes; {kinds}) on "
              f"{len(n_bad)} keys in {(t_end - t_fuzz) * 1e-9:.2f} s; rejected by service {deltas} "
              f"(at least {expect} from callback readers)")
        for svc in services:
            assert deltas[svc] >= expect[svc], (svc, deltas[svc], expect[svc])
        # still alive, still publishing, nobody restarted
        assert len(r.alive_log) == n_alive_events, r.alive_log.snapshot()[n_alive_events:]
        assert r.watcher.alive() >= set(services)
        assert not r.stack.poll(), r.stack.poll()
        t1 = time.time_ns()
        for log, what in ((r.poses, "pose"), (r.wstate, "winch state"), (r.status, "control status")):
            assert log.wait(lambda it: it and it[-1][0] > t1, 10.0), f"no {what} after the fuzz"
        # the winch refused the unsafe goals, the control kept holding, nothing moved
        wc1, wc0 = last["winch"][3], base["winch"][1]
        refused = {k: wc1.get(k, 0) - wc0.get(k, 0) for k in ("goal_jump", "goal_stale", "goals_applied")}
        cc1, cc0 = last["control"][3], base["control"][1]
        topped_up = 0
        if refused["goal_jump"] < 1:
            # every far goal reached the winch late (older than its goal timeout on a loaded machine: judged
            # stale, not a jump) or was overwritten before a poll: more far goals, each the newest for two
            # winch cycles, until the winch reports one refused as a jump
            t_top = time.time_ns()
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                fields, _ = unsafe[0]
                pubs[M.winch_goal(r.name)].put(M.encode(M.WINCH_GOAL, seq=sent_position, stamp_ns=time.time_ns(),
                                                        **fields))
                sent_position += 1
                topped_up += 1
                time.sleep(0.010)
                h = [x for x in r.health.snapshot() if x[0] > t_top and x[1] == "winch"]
                if h and h[-1][3].get("goal_jump", 0) > wc0.get("goal_jump", 0):
                    wc1 = h[-1][3]
                    break
            refused = {k: wc1.get(k, 0) - wc0.get(k, 0) for k in ("goal_jump", "goal_stale", "goals_applied")}
        if cc1.get("refused", 0) - cc0.get("refused", 0) < 1:
            # the status read may have been published before the tick that applied the start command
            got = r.health.wait(lambda it: next((x for x in reversed(it) if x[1] == "control" and x[0] > t_end
                                                 and x[3].get("refused", 0) > cc0.get("refused", 0)), None), 5.0)
            if got:
                cc1 = got[3]
        print(f"fuzz: winch counters {refused}" + (f" (after {topped_up} more far goals)" if topped_up else "")
              + f"; control refused starts {cc1.get('refused', 0) - cc0.get('refused', 0)}")
        assert refused["goal_jump"] >= 1 and refused["goal_stale"] >= 1
        assert refused["goals_applied"] == 0
        assert cc1.get("refused", 0) - cc0.get("refused", 0) >= 1
        goals = r.goals.snapshot()[k_goal0:]
        held = [g for g in goals if g[3] == "hold"]
        foreign = [g for g in goals if g[3] != "hold"]
        assert len(held) > 50
        assert max(float(np.abs(g[2] - held[0][2]).max()) for g in held) == 0.0
        assert len(foreign) <= sent_position            # only the test's own goals, none from control
        assert all(st[1] == "hold" and not st[2] for st in r.status.snapshot() if st[0] >= t_fuzz)
        P = np.array([p for _, stamp, p in r.wstate.snapshot() if stamp >= t_fuzz])
        move = float(np.ptp(P, axis=0).max())
        print(f"fuzz: winches moved {1e3 * move:.3f} mm (peak to peak) while fuzzed; control goals constant")
        assert move < WINCH_STILL_M
        for p in pubs.values():
            p.undeclare()
