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
  ``transport.Latest``) and on zenoh's receiving thread (``Latest(direct=True)``);
- the floor under all of them: the same small message on a plain TCP loopback socket, no zenoh, received
  and decoded by a thread waiting on the socket (:func:`run_socket`).

The publisher is a second process (this module run with ``--child``), both peers on tcp/127.0.0.1
with scouting off. Figures move with the machine's load; compare medians and ratios.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import struct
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
            _reap(child)
            sub.undeclare()
    return lat


def _socket_child(port: int, count: int, period_s: float) -> int:
    """Sender of :func:`run_socket`: the same WinchGoal, length-prefixed, on a plain TCP socket."""
    l2 = np.array([1.0, 1.1, 1.2])
    with socket.create_connection(("127.0.0.1", port), timeout=30.0) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        next_t = time.monotonic()
        for seq in range(count):
            next_t += period_s
            payload = messages.encode(messages.WINCH_GOAL, seq=seq, stamp_ns=time.time_ns(), l2=l2,
                                      mode="position")
            sock.sendall(struct.pack("<I", len(payload)) + payload)
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    return 0


def _recv_exact(sock: socket.socket, n: int) -> bytes | None:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)


def run_socket(count: int, period_s: float = 1e-3, timeout_s: float = 60.0) -> list[float]:
    """The floor under :func:`_run`: the same message between two processes on a plain TCP loopback
    socket, received by a thread waiting on it (as zenoh's receiving thread waits on its socket) and
    decoded there with the same codec, no zenoh. One-way latencies in seconds.

    Raises
    ------
    RuntimeError
        The sender exited before it connected.
    TimeoutError
        It did not connect within ``timeout_s``.
    """
    lat: list[float] = []
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        srv.settimeout(0.25)
        port = srv.getsockname()[1]
        child = subprocess.Popen([sys.executable, "-m", "stack.bench_messages", "--socket-child", str(port),
                                  str(count), str(period_s)], env=dict(os.environ))
        try:
            deadline = time.monotonic() + timeout_s
            while True:
                try:
                    conn, _ = srv.accept()
                    break
                except TimeoutError:
                    if child.poll() is not None:
                        raise RuntimeError(f"the sender exited with {child.returncode} before it connected") \
                            from None
                    if time.monotonic() > deadline:
                        raise TimeoutError(f"the sender did not connect within {timeout_s:g} s") from None
            with conn:
                run_s = timeout_s + count * period_s * 2
                conn.settimeout(run_s)

                def receive():
                    try:
                        while len(lat) < count:
                            head = _recv_exact(conn, 4)
                            body = head and _recv_exact(conn, struct.unpack("<I", head)[0])
                            if not body:
                                return
                            msg = messages.decode(messages.WINCH_GOAL, body)
                            lat.append((time.time_ns() - msg.stamp_ns) * 1e-9)
                    except OSError:          # a timeout, or the socket shut down below
                        return

                rx = threading.Thread(target=receive, name="socket-rx", daemon=True)
                rx.start()
                rx.join(run_s)
                try:
                    conn.shutdown(socket.SHUT_RDWR)      # wakes a receiver still waiting
                except OSError:
                    pass
                rx.join(5.0)
            child.wait(timeout=30.0)
        finally:
            _reap(child)
    return list(lat)


def _reap(child: subprocess.Popen) -> None:
    """Kill the sender if it still runs (a run that timed out) and wait for it."""
    if child.poll() is None:
        child.kill()
        child.wait()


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
    ap.add_argument("--socket-child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.socket_child:
        port, count, period = args.socket_child
        return _socket_child(int(port), int(count), float(period))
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
    _report("small WinchGoal, 1 kHz, plain TCP socket, no zenoh", run_socket(args.small), args.small)
    return 0


if __name__ == "__main__":
    sys.exit(main())
