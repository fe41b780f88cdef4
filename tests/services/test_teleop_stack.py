"""Teleoperation through the injected joystick moves the simulated robot; releasing the dead-man stops it."""

import json
import os
import signal
import socket
import time

import numpy as np

from services.common import zenoh_config_for
from services.launcher import ORDER_SIM, Stack
from stack import messages as M
from stack import robot as robot_mod
from stack import transport

from .stackutil import private_config


def _connect(path, timeout=30.0):
    t_end = time.time() + timeout
    while time.time() < t_end:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            s.connect(str(path))
            return s
        except OSError:
            s.close()
            time.sleep(0.1)
    raise AssertionError(f"teleop did not listen on {path}")


def _send(s, *events):
    s.sendall(b"".join(json.dumps({"code": c, "value": v}).encode() + b"\n" for c, v in events))


def test_joystick_moves_the_robot_and_release_stops_it(tmp_path):
    cfg = private_config(tmp_path)
    r = robot_mod.load(cfg)
    inject = tmp_path / "pad.sock"
    st = Stack(cfg, sim=True, services=list(ORDER_SIM) + ["teleop"], extra_args={"teleop": ["--inject", str(inject)]},
               log=lambda *_: None)
    st.start(wait_alive_s=90.0)
    try:
        with transport.open_session(zenoh_config_for(r, "monitor")) as s:
            d = {"n": 3, "dof": 3}
            truth = transport.Latest(s, M.sim_truth(r.name), M.TRUTH, dims=d)
            status = transport.Latest(s, M.control_status(r.name), M.CONTROL_STATUS, dims=d)
            assert truth.wait_new(30.0) is not None and status.wait_new(30.0) is not None
            pad = _connect(inject)
            t_end = time.time() + 10
            while status.get().mode != "teleop" and time.time() < t_end:
                _send(pad, ("BTN_START", 1), ("BTN_START", 0))      # re-arm
                time.sleep(0.2)
                _send(pad, ("BTN_NORTH", 1), ("BTN_NORTH", 0))      # X: teleop mode
                time.sleep(0.3)
            assert status.get().mode == "teleop", status.get().hold_cause
            x0 = np.array(truth.get().X)
            _send(pad, ("BTN_TL", 1), ("ABS_X", 32767))              # dead-man + full right
            time.sleep(1.5)
            x1 = np.array(truth.get().X)
            _send(pad, ("ABS_X", 0), ("BTN_TL", 0))                  # release
            time.sleep(0.5)
            # the sudden stop rings the cable modes (1.6-3.5 Hz): compare the mean positions of two
            # later one-second windows instead of two instants
            windows = []
            for _ in range(2):
                xs, t_end = [], time.time() + 1.0
                while time.time() < t_end:
                    xs.append(truth.get().X[0])
                    time.sleep(0.01)
                windows.append(float(np.mean(xs)))
            pad.close()
            # the joystick's service dies while teleoperating: control holds, naming it
            assert status.get().mode == "teleop", status.get().hold_cause
            t_kill = time.time_ns()
            os.kill(st.procs["teleop"].pid, signal.SIGKILL)
            st.procs["teleop"].wait(timeout=5.0)
            t_end = time.time() + 10.0
            while time.time() < t_end and not (status.get().mode == "hold" and "teleop" in status.get().hold_cause):
                status.wait_new(0.5)
            held = status.get()
            print(f"teleop SIGKILL: control {held.mode} ({held.hold_cause!r}) "
                  f"{1e-6 * (int(held.stamp_ns) - t_kill):.0f} ms after the kill")
            assert held.mode == "hold" and "service lost: teleop" in held.hold_cause and not held.armed
    finally:
        codes = st.stop()
    assert codes.pop("teleop") == -signal.SIGKILL
    vmax = r.config["control"]["teleop"]["max_velocity"][0]
    drift = abs(windows[1] - windows[0])
    print(f"teleop: moved {1e3 * (x1[0] - x0[0]):.1f} mm right in 1.5 s (max {1e3 * vmax * 1.5:.0f} mm); "
          f"after release the mean position moved {1e3 * drift:.2f} mm in 1 s")
    assert x1[0] - x0[0] > 0.3 * vmax * 1.5          # it moved right (dead zone, ramps, load: not the full stroke)
    assert windows[0] - x0[0] < 1.2 * vmax * 1.5 + 0.01   # never further than the teleop limit allows
    assert drift < 0.003                             # stopped after the release
    assert all(c == 0 for c in codes.values()), codes
