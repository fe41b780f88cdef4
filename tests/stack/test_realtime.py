"""Real-time primitives of stack.clock and the [services.realtime] config table."""

from __future__ import annotations

import ctypes
import struct
import threading

import pytest

from stack.clock import CpuLatencyRequest, set_timer_slack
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
