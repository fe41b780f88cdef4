"""Benchmark of the messaging layer: codec cost and one-way latency between two processes.

Run::

    python -m stack.bench_messages [--small 2000] [--large 300]

Prints encode+decode time of a Pose in this process, then the one-way latency, publisher's
``stamp_ns`` (taken just before encode) to the subscriber's callback after decode (same host, same
wall clock), median and p99, for

- a small control message (WinchGoal, 3 cables, about 80 B), batched and ``express``, and on zenoh's
  low-latency transport as between the stack's services (:func:`stack.transport.make_config`);
- a 300 KB payload (a 640x480 mono8 Frame), with zenoh's shared-memory transport on and off;
- with the subscriber's callback on a Python thread of its own (zenoh's default, as
  ``transport.Latest``) and on zenoh's receiving thread (``Latest(direct=True)``).

The publisher is a second process (this module run with ``--child``), both peers on tcp/127.0.0.1
with scouting off. Figures move with the machine's load; compare medians and ratios.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import threading
import time
import timeit

import numpy as np

from stack import messages, transport

ROBOT = "bench"


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _child(port: int, kind: str, count: int, period_s: float, express: bool, shm: bool,
           low_latency: bool = False) -> int:
    """Publisher side: wait for the subscriber, then send ``count`` messages every ``period_s``."""
    cfg = transport.make_config(mode="peer", listen=[], connect=[f"tcp/127.0.0.1:{port}"],
                                shared_memory=shm, low_latency=low_latency)
    with transport.open_session(cfg) as session:
        if kind == "small":
            pub = transport.Publisher(session, messages.winch_goal(ROBOT), messages.WINCH_GOAL,
                                      express=express)
            fields = dict(l2=np.array([1.0, 1.1, 1.2]), mode="position")
        else:
            pub = transport.Publisher(session, messages.sim_frame(ROBOT), messages.FRAME,
                                      express=express, max_bytes=None)
            img = np.random.default_rng(0).integers(0, 255, (480, 640), dtype=np.uint8)
            fields = dict(frame_seq=0, width=640, height=480, pixel_format="mono8", image=img)
        if not pub.wait_matched(30.0):
            return 2
        next_t = time.monotonic()
        for _ in range(count):
            next_t += period_s
            pub.put(**fields)
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        pub.close()
    return 0


def _run(kind: str, count: int, period_s: float, express: bool, shm: bool,
         direct: bool = False, low_latency: bool = False) -> list[float]:
    """Subscriber side: one-way latencies in seconds (``low_latency``: both sessions on zenoh's low-latency
    transport, as the stack's services; a 300 KB payload does not fit it)."""
    port = _free_port()
    cfg = transport.make_config(mode="peer", listen=[f"tcp/127.0.0.1:{port}"], connect=[],
                                shared_memory=shm, low_latency=low_latency)
    lat: list[float] = []
    done = threading.Event()
    schema = messages.WINCH_GOAL if kind == "small" else messages.FRAME
    key = messages.winch_goal(ROBOT) if kind == "small" else messages.sim_frame(ROBOT)

    def on_sample(sample):
        msg = messages.decode(schema, sample.payload.to_bytes())
        lat.append((time.time_ns() - msg.stamp_ns) * 1e-9)
        if len(lat) >= count:
            done.set()

    with transport.open_session(cfg) as session:
        if direct:  # on zenoh's receiving thread, as transport.Latest(direct=True)
            import zenoh
            sub = session.declare_subscriber(key, zenoh.handlers.Callback(on_sample, indirect=False))
        else:
            sub = session.declare_subscriber(key, on_sample)
        child = subprocess.Popen(
            [sys.executable, "-m", "stack.bench_messages", "--child", str(port), kind, str(count),
             str(period_s), str(int(express)), str(int(shm)), str(int(low_latency))],
            env=dict(os.environ))
        try:
            done.wait(60.0 + count * period_s * 2)
            child.wait(timeout=30.0)
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
            sub.undeclare()
    return lat


def _report(label: str, lat: list[float], count: int):
    if not lat:
        print(f"{label:44s} no message received")
        return
    lat_sorted = sorted(lat[min(10, len(lat) // 10):])  # drop the first (connection warm-up)
    p50 = statistics.median(lat_sorted)
    p99 = lat_sorted[min(len(lat_sorted) - 1, int(0.99 * len(lat_sorted)))]
    print(f"{label:44s} median {p50 * 1e6:7.0f} us   p99 {p99 * 1e6:7.0f} us   "
          f"({len(lat)}/{count} received)")


def main(argv: list[str] | None = None) -> int:
    """Command line entry point (see module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", type=int, default=2000, help="small messages per run")
    ap.add_argument("--large", type=int, default=300, help="300 KB messages per run")
    ap.add_argument("--child", nargs=7, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        port, kind, count, period, express, shm, low_latency = args.child
        return _child(int(port), kind, int(count), float(period), bool(int(express)), bool(int(shm)),
                      bool(int(low_latency)))
    transport.use_single_worker_runtime()

    fields = dict(X=[0.1, 0.5, 0.02], valid=True, reason="", frame_seq=12,
                  frame_stamp_ns=time.time_ns(), detect_s=3e-4, latency_s=1e-3)
    payload = messages.encode(messages.POSE, seq=1, stamp_ns=time.time_ns(), **fields)
    n = 20000
    t_enc = min(timeit.repeat(lambda: messages.encode(messages.POSE, seq=1, stamp_ns=1, **fields),
                              number=n, repeat=5)) / n
    t_dec = min(timeit.repeat(lambda: messages.decode(messages.POSE, payload),
                              number=n, repeat=5)) / n
    print(f"Pose ({len(payload)} B) encode {t_enc * 1e6:.2f} us, decode {t_dec * 1e6:.2f} us "
          f"(best of 5)")

    runs = [   # label, kind, count, period, express, shm, direct, low_latency
        ("small WinchGoal, 1 kHz, low-latency, direct", "small", args.small, 1e-3, True, True, True, True),
        ("small WinchGoal, 1 kHz", "small", args.small, 1e-3, False, True, False, False),
        ("small WinchGoal, 1 kHz, express", "small", args.small, 1e-3, True, True, False, False),
        ("small WinchGoal, 1 kHz, direct callback", "small", args.small, 1e-3, False, True, True, False),
        ("300 KB Frame, 100 Hz, shared memory", "large", args.large, 1e-2, False, True, False, False),
        ("300 KB Frame, 100 Hz, plain TCP", "large", args.large, 1e-2, False, False, False, False),
        ("300 KB Frame, 100 Hz, shm, direct callback", "large", args.large, 1e-2, False, True, True, False),
    ]
    for label, kind, count, period, express, shm, direct, low_latency in runs:
        _report(label, _run(kind, count, period, express, shm, direct, low_latency), count)
    return 0


if __name__ == "__main__":
    sys.exit(main())
