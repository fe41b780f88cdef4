"""[services.realtime] in a real service process: SCHED_FIFO on the loop thread only (or on every thread
with fifo_scope = "process"), the CPU latency
request held for the process's life, timer slack on every thread, all reported in the status counters.

The teleop service is used (it needs no simulator: controller events come over --inject). Privileges
differ by machine: as root both requests are granted and checked; otherwise the refusals must be
reported (counter 0 / absent) and the service must run on.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from stack import messages

from .stackutil import private_config
from .test_teleop import Collector, TIMEOUT, _wait_path

ROOT = Path(__file__).resolve().parents[2]
DEV = "/dev/cpu_dma_latency"


def _threads(pid: int) -> dict[int, tuple[int, int, int, str]]:
    """tid -> (scheduling policy, priority, timer slack ns or -1, name) of every thread of ``pid``."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            pol = os.sched_getscheduler(int(tid))
            prio = os.sched_getparam(int(tid)).sched_priority
            comm = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
            slack = int(Path(f"/proc/{pid}/timerslack_ns").read_text()) if int(tid) == pid else -1
        except (OSError, ValueError):
            continue
        out[int(tid)] = (pol, prio, slack, comm)
    return out


def _holds(pid: int, path: str) -> bool:
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            if os.readlink(f"/proc/{pid}/fd/{fd}") == path:
                return True
        except OSError:
            pass
    return False


@pytest.mark.parametrize("scope", ["loop", "process"])
def test_realtime_settings_in_a_service(tmp_path, scope):
    from services.common import zenoh_config_for
    from stack import robot as robot_mod
    from stack import transport

    cfg = private_config(tmp_path, "pisaro2", tolerant=False, replace={
        r"^# \[services\.realtime\]$": "[services.realtime]",
        r"^# cpu_dma_latency_us = 0 .*$": "cpu_dma_latency_us = 0",
        r"^# fifo_priority = .*$": f"fifo_priority = {{teleop = 20}}\nfifo_scope = \"{scope}\"\ntimer_slack_ns = 2000",
    })
    robot = robot_mod.load(cfg)
    assert robot.config["services"]["realtime"]["fifo_priority"] == {"teleop": 20}
    root = os.geteuid() == 0
    latency_ok = os.access(DEV, os.W_OK)
    sock = tmp_path / "pad.sock"
    log_path = tmp_path / "teleop.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "services.teleop", "--config", str(cfg), "--inject",
                                 str(sock)], cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                                stdout=subprocess.DEVNULL, stderr=log)
        try:
            with transport.open_session(zenoh_config_for(robot, "monitor")) as session:
                key = messages.status(robot.name, "teleop")
                col = Collector(session, {key: messages.SERVICE_STATUS})
                try:
                    assert col.wait(lambda: any(m.state == "running" for m in col.msgs[key]), TIMEOUT), \
                        "teleop never reported running"
                    _wait_path(sock, proc)
                    counters = next(m for m in col.get(key) if m.state == "running").counters
                    threads = _threads(proc.pid)
                    holds = _holds(proc.pid, DEV)
                finally:
                    col.close()
        finally:
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(20)
    text = log_path.read_text()
    assert rc == 0, text[-2000:]
    fifo = [tid for tid, (pol, *_) in threads.items() if pol == os.SCHED_FIFO]
    assert len(threads) > 3          # the loop thread, zenoh's threads, the callback and status threads
    if root:
        assert counters["rt_fifo_priority"] == 20
        if scope == "loop":
            assert fifo == [proc.pid], f"only the loop thread is SCHED_FIFO, got {fifo} of {sorted(threads)}"
        else:
            # every thread started after the setting (Zenoh's runtimes: rx-0, tx-0, ...); a BLAS pool
            # started at numpy's import is not the service's
            zenoh = [tid for tid, t in threads.items() if t[3].split("-")[0] in ("rx", "tx", "net", "acc", "app")]
            assert zenoh and set(zenoh) <= set(fifo) and proc.pid in fifo, threads
        assert threads[proc.pid][1] == 20
        # the loop thread's slack: Linux gives SCHED_FIFO threads none (0) on recent kernels, else ours
        assert threads[proc.pid][2] in (0, 2000)
    else:
        assert counters["rt_fifo_priority"] == 0 and fifo == []
        assert threads[proc.pid][2] == 2000
        assert "SCHED_FIFO 20 not permitted" in text
    if latency_ok:
        assert counters["rt_cpu_latency_us"] == 0 and holds
    else:
        assert "rt_cpu_latency_us" not in counters and not holds
        assert "no CPU latency request" in text


def test_a_spin_as_long_as_the_control_period_is_refused_naming_the_key(tmp_path):
    """spin_us busy-waits before each deadline: half the period or more would spin a core for nothing."""
    cfg = private_config(tmp_path, "pisaro2", tolerant=False,
                         replace={r"^spin_us = .*$": "spin_us = 1500.0",
                                  r"^rate_hz = 100\.0 .*$": "rate_hz = 500.0"})      # [control]: 2 ms period
    proc = subprocess.run([sys.executable, "-m", "services.control", "--config", str(cfg), "--sim"], cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "services.control.spin_us" in proc.stderr and "less than half the control period" in proc.stderr
    assert str(cfg) in proc.stderr
