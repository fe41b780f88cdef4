"""Helpers for sim-in-the-loop tests: private configs (free ports, own run dir) and message counters."""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path

from services.launcher import private_copy

from ..conftest import CONFIGS


LOADED_MACHINE_AGES = {
    r"^max_pose_age_ms = .*$": "max_pose_age_ms = 100.0",
    r"^max_velocity_age_ms = .*$": "max_velocity_age_ms = 100.0",
    r"^max_winch_age_ms = .*$": "max_winch_age_ms = 250.0",
}
"""Input age limits for tests: on a loaded 2-core CI machine the stack's processes stall for tens of ms
(the deployment values, 40/40/150 ms, hold on such stalls, which is right on a robot but not a test of it;
the fault tests keep the deployment values)."""


def private_config(tmp_path: Path, base: str = "pisaro2", replace: dict | None = None,
                   tolerant: bool = True) -> Path:
    """A copy of configs/<base>.toml with free loopback ports, its own run dir and router endpoint.

    ``replace`` maps regexes of whole lines to replacement lines (applied to the text); ``tolerant`` applies
    :data:`LOADED_MACHINE_AGES`.
    """
    text = private_copy(CONFIGS / f"{base}.toml", tmp_path / "run")
    subs = dict(LOADED_MACHINE_AGES) if tolerant else {}
    subs.update(replace or {})
    for pattern, line in subs.items():
        text, n = re.subn(pattern, line, text, flags=re.M)
        assert n, f"pattern {pattern!r} not found"
    path = tmp_path / f"{base}.toml"
    path.write_text(text)
    return path


class Counter:
    """Counts messages of one key with their stamps (for rates and delays)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.recv: list[tuple[int, int]] = []   # (recv_ns, stamp_ns)
        self.last = None

    def __call__(self, rec):
        with self.lock:
            self.recv.append((rec.recv_ns, int(rec.msg.stamp_ns)))
            self.last = rec.msg

    def rate_over(self, seconds: float) -> float:
        with self.lock:
            start = len(self.recv)
        time.sleep(seconds)
        with self.lock:
            return (len(self.recv) - start) / seconds

    def delays_s(self) -> list[float]:
        with self.lock:
            return [(r - s) * 1e-9 for r, s in self.recv]


def started_stack(cfg: Path, lines: list[str], wait_alive_s: float = 60.0, **kw):
    """A :class:`services.launcher.Stack` of ``cfg`` with the simulator, started (its log lines go to
    ``lines``); on a failed start it is stopped and the log's tail printed before the error goes on."""
    from services.launcher import Stack

    st = Stack(cfg, sim=True, log=lines.append, **kw)
    try:
        st.start(wait_alive_s=wait_alive_s)
    except BaseException:
        st.stop()
        print("\n".join(lines[-60:]))
        raise
    return st


def terminate(*procs, timeout_s: float = 10.0) -> None:
    """SIGTERM every live process, wait for each, SIGKILL those that did not end in ``timeout_s``."""
    import subprocess

    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout_s)
