"""Control-loop lateness against absolute deadlines (:class:`stack.clock.Rate`) at 100 Hz and 500 Hz.

Measured in a spawned child process (so a real-time policy never leaks into the caller):

1. baseline: ``time.sleep(period)`` after each tick, no absolute deadlines; the lateness of tick k is
   measured against the ideal schedule ``t0 + k * period`` (so it includes the accumulated drift);
2. ``Rate(period)`` unprivileged (SCHED_OTHER, no spin, Linux's default 50 us timer slack);
3. ``Rate`` as the control service runs it unprivileged: timer slack 1 ns
   (:func:`stack.clock.set_timer_slack`, ``[services.realtime].timer_slack_ns``) and the busy-wait of
   ``[services.control].spin_us`` in configs/pisaro2.toml (the headline unprivileged figure);
4. if :func:`stack.clock.try_realtime` grants SCHED_FIFO: ``Rate(period, spin_s=SPIN_S)``.

Each tick does a token amount of work (``WORK_S`` of busy time) as a control step would.
"""

from __future__ import annotations

import multiprocessing as mp
import time

from .figures import figure, p99

__all__ = ["lateness", "SPIN_S", "WORK_S"]

SPIN_S = 300e-6
"""Busy-wait before each deadline in the real-time case (s)."""

WORK_S = 50e-6
"""Busy work per tick (s)."""


def _work() -> None:
    t_end = time.perf_counter() + WORK_S
    while time.perf_counter() < t_end:
        pass


def _sleep_loop(period: float, n: int) -> tuple[list[float], float]:
    t0 = time.monotonic()
    late = []
    for k in range(1, n + 1):
        _work()
        time.sleep(period)
        late.append(time.monotonic() - (t0 + k * period))
    return late, late[-1]


def _rate_loop(period: float, n: int, spin: float) -> tuple[list[float], float]:
    from stack.clock import Rate

    r = Rate(period, spin_s=spin)
    late = []
    last = None
    for _ in range(n):
        _work()
        info = r.sleep()
        late.append(info.lateness_s)
        last = info
    drift = time.monotonic() - (r.t0 + last.index * period)     # how far the last tick is off its slot
    return late, drift


def control_spin_s() -> float:
    """``[services.control].spin_us`` of configs/pisaro2.toml, in s."""
    from pathlib import Path

    from stack.config import load_toml

    cfg = load_toml(Path(__file__).resolve().parents[2] / "configs" / "pisaro2.toml")
    return float(((cfg.get("services") or {}).get("control") or {}).get("spin_us", 0.0)) * 1e-6


def _child(cases, spin, out) -> None:
    from stack.clock import set_timer_slack, try_realtime

    res = {}
    for period, n in cases:
        res[("sleep", period)] = _sleep_loop(period, n)
        res[("rate", period)] = _rate_loop(period, n, 0.0)
    set_timer_slack(1)
    for period, n in cases:
        res[("service", period)] = _rate_loop(period, n, spin)
    granted = try_realtime(50)
    if "SCHED_FIFO" in granted:
        for period, n in cases:
            res[("rt", period)] = _rate_loop(period, n, SPIN_S)
    out.put((granted, res))


def lateness(seconds_per_case: float) -> list[dict]:
    """p99 lateness at 100 Hz and 500 Hz (see the module docstring); ``seconds_per_case`` per loop."""
    cases = [(1 / 100.0, max(50, int(100 * seconds_per_case))), (1 / 500.0, max(100, int(500 * seconds_per_case)))]
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    spin = control_spin_s()
    proc = ctx.Process(target=_child, args=(cases, spin, q))
    proc.start()
    try:
        granted, res = q.get(timeout=4 * len(cases) * seconds_per_case * 3 + 120)
    finally:
        proc.join(10)
        if proc.is_alive():
            proc.kill()
            proc.join()
    figs = []
    rt = "SCHED_FIFO" in granted
    for period, n in cases:
        hz = round(1 / period)
        sl, sdrift = res[("sleep", period)]
        base = (f"time.sleep(period) loop, no absolute deadlines (lateness vs ideal schedule, drift "
                f"{sdrift * 1e3:.1f} ms after {n} ticks)")
        rl, rdrift = res[("rate", period)]
        cl, cdrift = res[("service", period)]
        figs.append(figure(f"loop.lateness_p99_{hz}hz", f"loop lateness at {hz} Hz, Rate unprivileged as the "
                           f"control service runs it (timer slack 1 ns, spin {spin * 1e6:.0f} us), p99",
                           p99(cl) * 1e6, "us", base, p99(sl) * 1e6, "<= 400",
                           f"SCHED_OTHER, {n} ticks, spin costs {spin * hz * 100:.0f} % of a core; end offset "
                           f"{cdrift * 1e6:.0f} us; without spin and slack: p99 {p99(rl) * 1e6:.0f} us "
                           f"(loop.lateness_p99_{hz}hz_plain)"))
        figs.append(figure(f"loop.lateness_p99_{hz}hz_plain", f"loop lateness at {hz} Hz, Rate unprivileged, no "
                           "spin, default timer slack, p99", p99(rl) * 1e6, "us", base, p99(sl) * 1e6, None,
                           f"SCHED_OTHER, {n} ticks; end offset {rdrift * 1e6:.0f} us"))
        if rt:
            tl, tdrift = res[("rt", period)]
            figs.append(figure(f"loop.lateness_p99_{hz}hz_rt", f"loop lateness at {hz} Hz, Rate SCHED_FIFO + "
                               f"spin {SPIN_S * 1e6:.0f} us, p99", p99(tl) * 1e6, "us", base, p99(sl) * 1e6,
                               "<= 100", f"{granted}, {n} ticks; end offset {tdrift * 1e6:.0f} us"))
        figs.append(figure(f"loop.drift_{hz}hz", f"schedule offset after {n} ticks at {hz} Hz, Rate",
                           abs(rdrift) * 1e6, "us", "time.sleep(period) loop", abs(sdrift) * 1e6, None,
                           "offset of the last tick from its slot t0 + k*period"))
    return figs
