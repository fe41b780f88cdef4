"""Real-time primitives of stack.clock and the [services.realtime] config table."""

from __future__ import annotations

import ctypes
import os
import signal
import struct
import threading

import pytest

from stack.clock import CpuLatencyRequest, SignalStop, set_timer_slack
from stack.config import validate, ROBOT_SCHEMA
from stack.errors import ConfigError

PR_GET_TIMERSLACK = 30


def _slack_of_new_thread() -> int:
    libc = ctypes.CDLL(None, use_errno=True)
    out = []
    t = threading.Thread(target=lambda: out.append(libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)))
    t.start()
    t.join()
    return out[0]


def test_timer_slack_is_set_and_inherited_by_new_threads():
    libc = ctypes.CDLL(None, use_errno=True)
    before = libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    try:
        assert set_timer_slack(7)
        assert libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0) == 7
        assert _slack_of_new_thread() == 7
    finally:
        set_timer_slack(before)
    assert libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0) == before


def test_cpu_latency_request_writes_the_value_and_releases(tmp_path):
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    with CpuLatencyRequest(0, path=str(dev)) as req:
        assert req.granted and req.detail == "cpu_dma_latency 0 us"
        assert struct.unpack("i", dev.read_bytes()) == (0,)
        fd = req._fd
    assert req._fd is None
    with pytest.raises(OSError):       # the descriptor was closed: the kernel drops the request
        __import__("os").fstat(fd)
    req.close()                        # idempotent


def test_cpu_latency_request_refused_is_reported_not_raised(tmp_path):
    req = CpuLatencyRequest(10, path=str(tmp_path / "missing" / "cpu_dma_latency"))
    assert not req.granted and "No such file" in req.detail
    req.close()
    with pytest.raises(ValueError):
        CpuLatencyRequest(-1, path=str(tmp_path / "x"))


def _check(rt: dict) -> dict:
    return validate({"services": {"realtime": rt}}, {"services": ROBOT_SCHEMA["services"]}, "robot.toml")


def test_realtime_table_validates_priorities_and_names_the_key():
    out = _check({"cpu_dma_latency_us": 0, "fifo_priority": {"control": 60, "winch": 55}})
    rt = out["services"]["realtime"]
    assert rt["fifo_priority"] == {"control": 60, "winch": 55}
    assert rt["timer_slack_ns"] == 1
    with pytest.raises(ConfigError, match=r"robot.toml: services.realtime.fifo_priority.contrl"):
        _check({"fifo_priority": {"contrl": 60}})
    with pytest.raises(ConfigError, match=r"services.realtime.fifo_priority.control: a number"):
        _check({"fifo_priority": {"control": 99}})
    with pytest.raises(ConfigError, match=r"services.realtime.fifo_priority.control: an integer"):
        _check({"fifo_priority": {"control": 6.5}})
    with pytest.raises(ConfigError, match=r"services.realtime.cpu_dma_latency_us"):
        _check({"cpu_dma_latency_us": -1})


# ------------------------------------------------------------------ SIGINT / SIGTERM -> stop event
class _RecordingEvent(threading.Event):
    def __init__(self):
        super().__init__()
        self.setters: list[str] = []

    def set(self):
        self.setters.append(threading.current_thread().name)
        super().set()


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGINT"])
def test_signal_stop_sets_the_event_off_the_main_thread_and_restores_the_handler(signame):
    """The handler only writes to a pipe: the event (whose lock the main thread may hold inside wait()
    when the signal lands) is set by the helper thread; the previous handler is back afterwards."""
    s = getattr(signal, signame)
    before = signal.getsignal(s)
    ev = _RecordingEvent()
    with SignalStop(ev) as stop:
        assert stop is ev and not ev.is_set()
        assert signal.getsignal(s) is not before
        for _ in range(200):                 # the main thread keeps taking the event's lock meanwhile
            ev.clear()
            ev.wait(1e-4)
        os.kill(os.getpid(), s)
        assert ev.wait(5.0), "the signal did not set the stop event"
        assert ev.setters and all(name == "signal-stop" for name in ev.setters), ev.setters
    assert signal.getsignal(s) is before
