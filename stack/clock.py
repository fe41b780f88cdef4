"""Time: one clock object for stamps and absolute deadlines.

Stamps are wall-clock nanoseconds (``time.time_ns``; hosts synchronised by chrony/PTP), so a stamp made
on the vision PC can be compared with ``now`` on the Pi. Loops run on absolute deadlines of the
monotonic clock: the n-th tick is due at ``t0 + n * period`` whatever the previous ticks cost, so errors do
not accumulate; a tick that wakes too late is counted as an overrun and the schedule skips ahead
instead of bursting to catch up.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

__all__ = ["now_ns", "Rate", "try_realtime", "set_timer_slack", "CpuLatencyRequest", "SignalStop"]

PR_SET_TIMERSLACK = 29
"""prctl(2) option: the calling thread's timer slack in ns (inherited by threads it creates)."""

CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
"""The PM QoS device: while a process holds it open with a value written, no CPU enters an idle state
whose exit latency exceeds that value (Documentation/power/pm_qos_interface.rst)."""


def now_ns() -> int:
    """Wall-clock time stamp (ns since the epoch)."""
    return time.time_ns()


@dataclass
class TickInfo:
    index: int
    deadline: float      # monotonic s
    lateness_s: float    # how late the wake-up was (>= 0 normally)


class Rate:
    """Absolute-deadline scheduler.

    Parameters
    ----------
    period_s : loop period
    spin_s : busy-wait the last ``spin_s`` before each deadline (with real-time scheduling this takes
        the p99 lateness from a few hundred us to under 100 us; it costs CPU, so 0 by default)
    overrun_s : a wake-up later than this counts as an overrun (default: half a period)
    """

    def __init__(self, period_s: float, spin_s: float = 0.0, overrun_s: float | None = None, start=None):
        if not period_s > 0.0:
            raise ValueError("period must be > 0")
        self.period = float(period_s)
        self.spin = float(spin_s)
        self.overrun_s = 0.5 * self.period if overrun_s is None else float(overrun_s)
        self.t0 = time.monotonic() if start is None else float(start)
        self.index = 0
        self.overruns = 0
        self.last_lateness = 0.0

    @property
    def next_deadline(self) -> float:
        return self.t0 + (self.index + 1) * self.period

    def sleep(self, stop_event=None) -> TickInfo | None:
        """Sleep until the next deadline; None if ``stop_event`` was set meanwhile."""
        self.index += 1
        deadline = self.t0 + self.index * self.period
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= self.spin:
                break
            wait = remaining - self.spin
            if stop_event is not None:
                if stop_event.wait(wait):
                    return None
            else:
                time.sleep(wait)
        while time.monotonic() < deadline:
            pass
        late = time.monotonic() - deadline
        self.last_lateness = late
        if late > self.overrun_s:
            self.overruns += 1
            skipped = int(late // self.period)
            self.index += skipped        # do not burst to catch up
        return TickInfo(self.index, deadline, late)


def try_realtime(priority: int = 50, cpus: set[int] | None = None) -> str:
    """Ask for SCHED_FIFO at ``priority`` (and a CPU affinity); returns what was granted, never raises."""
    got = []
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
            got.append(f"affinity {sorted(cpus)}")
        except (OSError, AttributeError):
            pass
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        got.append(f"SCHED_FIFO {priority}")
    except (OSError, AttributeError, PermissionError):
        got.append("SCHED_OTHER")
    return ", ".join(got)


def set_timer_slack(ns: int = 1) -> bool:
    """Set the calling thread's timer slack (``prctl(PR_SET_TIMERSLACK, ns)``); never raises.

    Linux lets a sleep of a SCHED_OTHER thread end up to the slack (50 us by default) after its
    deadline so that wake-ups can be merged. A control loop wants its deadline: 1 ns. Unprivileged;
    threads created afterwards inherit the value, so call it before opening the Zenoh session.
    Returns whether it was applied.
    """
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_TIMERSLACK, int(ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


class CpuLatencyRequest:
    """Hold a PM QoS CPU latency request (``/dev/cpu_dma_latency``) for as long as this object is open.

    Waking an idle CPU costs its idle state's exit latency, on a virtual machine a trip through the
    hypervisor: each of the three to five thread wake-ups of a message between processes pays it. With
    ``0`` written the CPUs poll instead of halting when idle (``cyclictest`` does the same). The
    request is the minimum over every holder and ends when the file is closed (also when the process
    dies). Needs write access to the device (root, or a udev rule for the service's group).

    Parameters
    ----------
    us : int
        Largest acceptable exit latency in microseconds (0: never halt).
    path : str
        The device (a test may point it at an ordinary file).

    Attributes
    ----------
    granted : bool
        Whether the request is held.
    detail : str
        What was held, or why not.
    """

    def __init__(self, us: int, path: str = CPU_DMA_LATENCY):
        import struct

        if type(us) is not int or us < 0:
            raise ValueError(f"cpu latency request must be an int >= 0 us, got {us!r}")
        self.us = us
        self._fd: int | None = None
        try:
            fd = os.open(path, os.O_WRONLY)
            try:
                os.write(fd, struct.pack("i", us))
            except OSError:
                os.close(fd)
                raise
        except OSError as exc:
            self.granted = False
            self.detail = f"{path}: {exc.strerror or exc}"
            return
        self._fd = fd
        self.granted = True
        self.detail = f"cpu_dma_latency {us} us"

    def close(self) -> None:
        """Give the request up (idempotent)."""
        if self._fd is not None:
            try:
                os.close(self._fd)
            finally:
                self._fd = None

    def __enter__(self) -> "CpuLatencyRequest":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SignalStop:
    """SIGINT and SIGTERM set a ``threading.Event``, from a helper thread; previous handlers restored on exit.

    The handler itself only writes a byte to a pipe. Setting the event in the handler would take the
    event's (non-reentrant) lock on the main thread, which may be holding it at that instant inside
    ``Event.wait`` or ``Event.clear``: a deadlock that leaves a stopping service hung until it is killed.

    Use::

        with SignalStop() as stop:          # in the main thread
            while not stop.wait(0.2):
                ...
    """

    SIGNALS = ("SIGINT", "SIGTERM")

    def __init__(self, event=None):
        import threading

        self.event = event if event is not None else threading.Event()
        self._old: dict = {}
        self._r = self._w = -1
        self._thread = None
        self.signalled_at: float | None = None
        """``time.monotonic()`` when the first signal was relayed, or None."""

    def __enter__(self):
        import signal
        import threading

        self._r, self._w = os.pipe()
        os.set_blocking(self._w, False)
        self._thread = threading.Thread(target=self._relay, name="signal-stop", daemon=True)
        self._thread.start()
        for name in self.SIGNALS:
            s = getattr(signal, name)
            try:
                self._old[s] = signal.signal(s, self._on_signal)
            except ValueError:        # not the main thread: no handler, the event is set by other means
                pass
        return self.event

    def _on_signal(self, signum, frame):
        try:
            os.write(self._w, b"s")
        except OSError:               # a full pipe: a stop is already on its way
            pass

    def _relay(self):
        while True:
            try:
                data = os.read(self._r, 64)
            except OSError:
                return
            if b"s" in data:
                if self.signalled_at is None:
                    self.signalled_at = time.monotonic()
                self.event.set()
            if not data or b"q" in data:
                return

    def __exit__(self, *exc):
        import signal

        for s, h in self._old.items():
            signal.signal(s, h)
        self._old.clear()
        try:
            os.set_blocking(self._w, True)
            os.write(self._w, b"q")
        except OSError:
            pass
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        # the read end only once the relay is gone (a number closed under a reading thread may be reused)
        alive = self._thread is not None and self._thread.is_alive()
        for fd in (self._w,) if alive else (self._r, self._w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._r = self._w = -1
