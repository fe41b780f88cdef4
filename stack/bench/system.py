"""Figures of a running sim stack (``services.launcher.Stack``, PiSaRo2): end-to-end latency, CPU and RSS.

Two stacks run one after the other, each on a private copy of configs/pisaro2.toml (free loopback
ports, its own run dir and router endpoint): first with ``[services.control] event_mode = true`` (control
ticks on each new pose) and ``[services.winch] event_driven = true`` (each goal written as it arrives),
then as shipped (control on its 100 Hz Rate, the winch service on its 200 Hz Rate), which is what
``cdpr up --config configs/pisaro2.toml --sim`` runs. In each:

1. after start-up (a pose and a goal seen, then 2 s), with control holding and no subscriber of the bench
   declared, CPU of each service process (and its child processes) over a window, from ``utime + stime``
   of ``/proc/<pid>/stat``, and its RSS (``VmRSS`` of ``/proc/<pid>/status``);
2. control armed and running DVS on a small square, then two windows of ``e2e_window_s``. In the first the
   bench takes only the winch state (200 Hz): exposure -> the goal written on the bus, the end-to-end
   figure, is the winch service's own record (WinchState ``written_ns - goal_source_ns``: when each goal's
   Goal Position write completed, and the exposure behind the goal that the control put in
   ``WinchGoal.source_ns``; the winch state samples the goals, one per read, 200 Hz of 500). In the second
   it also takes the poses and the goals (1000 decodes a second, which would compete with the stack for
   the two cores in the first) and matches each goal to the newest pose published before the goal's tick
   started, for the breakdown: exposure (Pose.stamp_ns) -> pose published (Pose.latency_s), pose published
   -> control tick start (the goal's stamp_ns), exposure -> goal received by a subscriber process.
"""

from __future__ import annotations

import bisect
import os
import re
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from .figures import figure, median, p99

__all__ = ["private_config", "proc_tree", "cpu_seconds", "rss_bytes", "run_stacks"]

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
CLK_TCK = os.sysconf("SC_CLK_TCK")


REALTIME = {"cpu_dma_latency_us": 0, "fifo_scope": "process",
            "fifo_priority": {"camera": 50, "imu": 50, "control": 60, "winch": 55}}
"""The ``[services.realtime]`` of the deployment (the commented table in configs/pisaro2.toml) for the
stacks run with real-time settings."""


def _toml(v) -> str:
    """A TOML value: a string, a number, or an inline table of them."""
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + "}"
    return f'"{v}"' if isinstance(v, str) else str(v)


def private_config(directory: Path, event_mode: bool, base: str = "pisaro2", realtime: dict | None = None) -> Path:
    """Copy of configs/<base>.toml with free ports, its own run dir, the given control event mode and,
    if given, a ``[services.realtime]`` table."""
    from services.launcher import private_copy

    text = private_copy(CONFIGS / f"{base}.toml", directory / "run")
    text, n = re.subn(r"^event_mode = \w+", f"event_mode = {'true' if event_mode else 'false'}", text, flags=re.M)
    if n != 1:
        raise RuntimeError("configs/pisaro2.toml: no [services.control] event_mode line to substitute")
    text, n = re.subn(r"^(goal_timeout_ms = .*)$", lambda m: m.group(1) + f"\nevent_driven = "
                      f"{'true' if event_mode else 'false'}", text, count=1, flags=re.M)
    if n != 1:
        raise RuntimeError("configs/pisaro2.toml: no [services.winch] goal_timeout_ms line to add event_driven to")
    if realtime:
        rows = [f"{k} = {_toml(v)}" for k, v in realtime.items()]
        text, n = re.subn(r"^\[services\.endpoints\]$", "[services.realtime]\n" + "\n".join(rows)
                          + "\n\n[services.endpoints]", text, count=1, flags=re.M)
        if n != 1:
            raise RuntimeError(f"configs/{base}.toml: no [services.endpoints] table to put [services.realtime] before")
    path = directory / f"{base}-{'event' if event_mode else 'polled'}{'-rt' if realtime else ''}.toml"
    path.write_text(text)
    return path


def proc_tree(pid: int) -> list[int]:
    """``pid`` and its descendants (from /proc/<pid>/task/*/children)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as fh:
                    todo.extend(int(c) for c in fh.read().split())
        except OSError:
            pass
    return out


def cpu_seconds(pid: int) -> float:
    """utime + stime of one process (s), 0 if it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / CLK_TCK      # fields 14 and 15 of proc(5)


def rss_bytes(pid: int) -> int:
    """VmRSS of one process (bytes), 0 if it is gone."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def _cpu_rss(procs: dict, window_s: float) -> dict[str, tuple[float, float]]:
    """{service: (cores, RSS MiB)} over ``window_s``, each service with its child processes."""
    trees = {name: proc_tree(p.pid) for name, p in procs.items()}
    c0 = {name: sum(cpu_seconds(q) for q in t) for name, t in trees.items()}
    t0 = time.monotonic()
    time.sleep(window_s)
    dt = time.monotonic() - t0
    out = {}
    for name, t in trees.items():
        cores = (sum(cpu_seconds(q) for q in t) - c0[name]) / dt
        out[name] = (cores, sum(rss_bytes(q) for q in t) / 2**20)
    return out


class _Recorder:
    def __init__(self):
        self.lock = threading.Lock()
        self.items: list[tuple] = []

    def pose(self, rec):
        m = rec.msg
        with self.lock:
            self.items.append((int(m.stamp_ns), int(m.stamp_ns + m.latency_s * 1e9), rec.recv_ns, bool(m.valid)))

    def goal(self, rec):
        with self.lock:
            self.items.append((int(rec.msg.stamp_ns), rec.recv_ns, rec.msg.mode))


def _latencies(poses, goals, max_gap_ns: int):
    """Per matched goal (s): exposure->pose publish, pose publish->tick, exposure->goal received, tick->goal
    received (law step, encode, Zenoh).

    Goals of both modes count ("position" while the law runs, "hold" once control held): they take the
    same path, a hold tick only skips the law's step (about 0.1 ms)."""
    poses = sorted(poses, key=lambda p: p[1])
    pub = [p[1] for p in poses]
    out = []
    for g_stamp, g_recv, mode in goals:
        k = bisect.bisect_right(pub, g_stamp) - 1
        if k < 0 or g_stamp - pub[k] > max_gap_ns or not poses[k][3]:
            continue
        exp, pub_ns = poses[k][0], poses[k][1]
        out.append(((pub_ns - exp) * 1e-9, (g_stamp - pub_ns) * 1e-9, (g_recv - exp) * 1e-9,
                    (g_recv - g_stamp) * 1e-9))
    return np.array(out).reshape(-1, 4)


def _one_stack(cfg: Path, cpu_window_s: float, e2e_window_s: float, log) -> dict:
    from services.common import zenoh_config_for
    from services.launcher import Stack
    from stack import messages, transport
    from stack import robot as robot_mod

    r = robot_mod.load(cfg)
    dims = {"n": r.n_cables, "dof": r.dof}
    lines: list[str] = []
    st = Stack(cfg, sim=True, log=lines.append)
    try:
        st.start(wait_alive_s=90.0)
        with transport.open_session(zenoh_config_for(r, "monitor")) as s:
            # the stack runs before anything is measured: a pose and a goal seen, then no subscriber of the
            # bench while the CPU is measured (each would make a publisher send to one more process)
            probe = [transport.Latest(s, messages.pose(r.name), messages.POSE, dims=dims),
                     transport.Latest(s, messages.winch_goal(r.name), messages.WINCH_GOAL, dims=dims)]
            seen = all(p.wait_new(timeout_s=60.0) is not None for p in probe)
            for p in probe:
                p.close()
            if not seen:
                raise RuntimeError("no pose or winch goal from the stack")
            time.sleep(2.0)                                  # settle after start-up
            usage = _cpu_rss(st.procs, cpu_window_s)
            from services.monitor import SourceLatency

            poses, goals = _Recorder(), _Recorder()
            # the winch state's own record of each goal's exposure -> write, one per goal (as the monitor)
            wrote, wrote_lock = SourceLatency(), threading.Lock()

            def on_state(rec):
                with wrote_lock:
                    wrote.add(rec.msg)
            # the end-to-end window: the bench takes only the winch state (200 Hz), the stack's own record
            # of each goal's provenance and write, so that it does not compete for the two cores with 1000
            # decodes a second; the breakdown's window after it takes the poses and the goals as well
            sw = transport.Latest(s, messages.winch_state(r.name), messages.WINCH_STATE, dims=dims,
                                  on_message=on_state)
            status = transport.Latest(s, messages.control_status(r.name), messages.CONTROL_STATUS, dims=dims)
            probe = transport.Latest(s, messages.pose(r.name), messages.POSE, dims=dims)
            seen = probe.wait_new(timeout_s=30.0) is not None
            probe.close()
            if not seen:
                raise RuntimeError("no pose after the CPU window")
            cmd = transport.Publisher(s, messages.mode_cmd(r.name), messages.MODE_COMMAND)
            cmd.wait_matched(10.0)
            running = False
            for _ in range(3):                               # a loaded machine may make control hold at once
                cmd.put(mode="", action="arm", args={})
                cmd.put(mode="dvs", action="start", args={"side_m": 0.04, "speed_mps": 0.02, "settle_s": 0.3})
                t_end = time.monotonic() + 5.0
                while not running and time.monotonic() < t_end:
                    got = status.wait_new(timeout_s=1.0)
                    running = got is not None and got.mode == "dvs"
                if running:
                    break
            with wrote_lock:
                wrote = SourceLatency()
            time.sleep(e2e_window_s)
            with wrote_lock:
                Wr = wrote.latencies_ns()
            sp = transport.Latest(s, messages.pose(r.name), messages.POSE, dims=dims, on_message=poses.pose)
            sg = transport.Latest(s, messages.winch_goal(r.name), messages.WINCH_GOAL, dims=dims,
                                  on_message=goals.goal)
            sp.wait_new(timeout_s=5.0)
            with poses.lock, goals.lock:
                poses.items.clear()
                goals.items.clear()
            time.sleep(e2e_window_s)
            with poses.lock, goals.lock:
                P, G = list(poses.items), list(goals.items)
            last = status.get()
            cmd.put(mode="", action="hold", args={})
            for sub in (sp, sg, sw, status):
                sub.close()
            cmd.close()
    except BaseException:
        log("\n".join(lines[-40:]))
        raise
    finally:
        st.stop()
    # a goal's tick follows its pose within a frame period (event mode) or a control period (polled);
    # allow two observed pose intervals (the sim may render below the camera rate on a loaded machine)
    cam_rate = float(r.config["camera"]["rate_hz"])
    pubs = np.sort([p[1] for p in P])
    gap = float(np.median(np.diff(pubs))) if len(pubs) > 2 else 1e9 / cam_rate
    lat = _latencies(P, G, max_gap_ns=int(2 * max(gap, 1e9 / cam_rate)))
    bus = np.array(Wr) * 1e-9        # exposure -> Goal Position written (s): written_ns - goal_source_ns
    return {"usage": usage, "lat": lat, "bus": bus, "poses": len(P), "goals": len(G), "running": running,
            "position": sum(g[2] == "position" for g in G),
            "hold_cause": "" if last is None else last.hold_cause}


def run_stacks(cpu_window_s: float = 10.0, e2e_window_s: float = 5.0, log=print) -> list[dict]:
    """End-to-end latency (event mode vs polled control) and CPU/RSS of the stack (see module doc);
    where the CPU latency request is permitted, both stacks again with the deployment's real-time
    settings (:data:`REALTIME`)."""
    import resource

    rt_ok = os.access("/dev/cpu_dma_latency", os.W_OK)
    fifo_ok = os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] > 0
    with tempfile.TemporaryDirectory(prefix="cdpr-bench-") as tmp:
        tmp = Path(tmp)
        ev = _one_stack(private_config(tmp, True), cpu_window_s, e2e_window_s, log)
        po = _one_stack(private_config(tmp, False), cpu_window_s, e2e_window_s, log)
        if rt_ok:
            ev_rt = _one_stack(private_config(tmp, True, realtime=REALTIME), cpu_window_s, e2e_window_s, log)
            po_rt = _one_stack(private_config(tmp, False, realtime=REALTIME), cpu_window_s, e2e_window_s, log)
    figs = []
    L, B = ev["lat"] * 1e6, po["lat"] * 1e6
    def state(d):
        s = f"{len(d['lat'])} goals matched of {d['goals']} ({d['position']} in position mode), {d['poses']} poses"
        if not d["running"]:
            return s + f", DVS did not start ({d['hold_cause'] or 'no cause given'})"
        return s + (f", DVS then held: {d['hold_cause']}" if d["hold_cause"] else ", DVS running")

    note = (f"over {e2e_window_s:g} s after the end-to-end window, the bench subscribed to poses and goals; "
            f"event mode: {state(ev)}; baseline: {state(po)}. Goal matched to the newest pose published before "
            "its tick")
    base = ("same stack with event_mode = false (control on its 100 Hz Rate, the winch service on its "
            "200 Hz Rate)")
    wnote = (f"event mode: control ticks on each pose, the winch service writes each goal as it arrives "
             f"([services.winch].event_driven); {len(ev['bus'])} goals written, baseline {len(po['bus'])}; "
             "WinchState.written_ns - goal_source_ns: the exposure of the frame behind each goal, carried by "
             f"WinchGoal.source_ns and passed on by the winch service; over {e2e_window_s:g} s with the bench "
             "subscribed to the winch state only")
    figs.append(figure("e2e.exposure_to_bus_median", "exposure -> winch goal written on the bus, event mode, median",
                       median(ev["bus"] * 1e6), "us", base, median(po["bus"] * 1e6), "<= 1000", wnote))
    figs.append(figure("e2e.exposure_to_bus_p99", "exposure -> winch goal written on the bus, event mode, p99",
                       p99(ev["bus"] * 1e6), "us", base, p99(po["bus"] * 1e6), "<= 2000", wnote))
    col = lambda a, i: a[:, i] if a.size else []          # noqa: E731
    for key, name, i, f, target in (
            ("e2e.exposure_to_goal_median", "exposure -> winch goal received by a subscriber process, median",
             2, median, None),
            ("e2e.exposure_to_goal_p99", "exposure -> winch goal received by a subscriber process, p99",
             2, p99, None),
            ("e2e.exposure_to_pose_median", "exposure -> pose published (Pose.latency_s), median", 0, median, None),
            ("e2e.pose_to_tick_median", "pose published -> control tick start (goal stamp_ns), median",
             1, median, None),
            ("e2e.tick_to_goal_median", "control tick start -> winch goal received by a subscriber, median",
             3, median, None)):
        figs.append(figure(key, name, f(col(L, i)), "us", base, f(col(B, i)), target, note))
    po_u, ev_u = po["usage"], ev["usage"]
    total = sum(c for c, _ in po_u.values())
    figs.append(figure("stack.cpu_total", "CPU of the whole sim stack (cdpr up --sim, PiSaRo2), holding",
                       total, "cores", "event-mode stack, same window", sum(c for c, _ in ev_u.values()),
                       "<= 1.2", f"{cpu_window_s:g} s window; utime+stime of each service and its children; "
                       "machine shared with other jobs"))
    for name in po_u:
        figs.append(figure(f"stack.cpu_{name}", f"CPU of service {name}", po_u[name][0], "cores",
                           "event-mode stack", ev_u.get(name, (None, None))[0], None))
        figs.append(figure(f"stack.rss_{name}", f"RSS of service {name} (with its child processes)",
                           po_u[name][1], "MiB", "event-mode stack", ev_u.get(name, (None, None))[1], None))
    if rt_ok:
        rtext = ("[services.realtime] " + ", ".join(f"{k} = {_toml(v)}" for k, v in REALTIME.items())
                 + ("" if fifo_ok else " (SCHED_FIFO not permitted here: only the CPU latency request applied)")
                 + f"; event mode: {len(ev_rt['bus'])} goals written, {state(ev_rt)}")
        rbase = "the same event-mode stack without the real-time settings (e2e.exposure_to_bus_*)"
        figs.append(figure("e2e.exposure_to_bus_median_rt", "exposure -> winch goal written on the bus, event "
                           "mode, real-time settings, median", median(ev_rt["bus"] * 1e6), "us", rbase,
                           median(ev["bus"] * 1e6), "<= 1000", rtext))
        figs.append(figure("e2e.exposure_to_bus_p99_rt", "exposure -> winch goal written on the bus, event "
                           "mode, real-time settings, p99", p99(ev_rt["bus"] * 1e6), "us", rbase,
                           p99(ev["bus"] * 1e6), "<= 2000", rtext))
        R = ev_rt["lat"] * 1e6
        for key, name, i in (("e2e.exposure_to_pose_median_rt", "exposure -> pose published", 0),
                             ("e2e.pose_to_tick_median_rt", "pose published -> control tick start", 1),
                             ("e2e.tick_to_goal_median_rt", "control tick start -> goal received by a subscriber", 3)):
            figs.append(figure(key, f"{name}, real-time settings, median", median(col(R, i)), "us",
                               "without the real-time settings", median(col(L, i)), None, rtext))
        rt_u = po_rt["usage"]
        figs.append(figure("stack.cpu_total_rt", "CPU of the whole sim stack, holding, real-time settings",
                           sum(c for c, _ in rt_u.values()), "cores", "the same stack without them (stack.cpu_total)",
                           total, "<= 1.2", "per service: " + ", ".join(f"{k} {c:.2f}" for k, (c, _) in rt_u.items())
                           + f"; {rtext.split(';')[0]}"))
    return figs
