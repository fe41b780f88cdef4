"""Benchmark: latency of a 640 x 480 mono8 frame from a producer process to a consumer process.

Paths compared
--------------
ring   the producer copies the frame into a :class:`stack.framering.FrameRing` slot, commits it and
       publishes a FRAME notification (msgpack, about 100 B) on Zenoh over TCP with zenoh's
       shared-memory transport off; the consumer's callback decodes it and reads the slot in place
       (seqlock checked). This is the sim -> camera path.
tcp    the frame's bytes in a plain Zenoh put over TCP (``transport/shared_memory/enabled: false``).
notify the FRAME notification alone (no frame): what the ring path adds to it is its own cost.
zshm   the same put with the default config of this project (shared memory on), where zenoh moves
       payloads over 3 KB between processes of one host through its own shared-memory pool.

Latency is measured from the producer's stamp, taken just before it starts delivering a frame
that is already in its memory (before the copy into the slot, or before building the payload), to
the moment the consumer holds a numpy array of the pixels (wall clock of one host). Copies per
frame are counted along the data path (user-space memcpy of the whole frame; the kernel's socket
copies are listed apart).

Run: ``python -m stack.bench_frames [--frames 1000] [--rate 100]``. Figures move with the load of
the machine; compare medians and ratios.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import socket
import struct
import time

import numpy as np

W, H = 640, 480
WARMUP = 50

COPIES = {
    "ring": "1 (producer buffer -> ring slot); consumer: 0 (view of the slot)",
    "tcp": "4 user-space (frame -> payload, payload -> zenoh batch, socket -> zenoh buffer, "
           "zenoh -> Python bytes) + 2 kernel (send, receive)",
    "notify": "none: the FRAME notification alone, without a frame (for reference)",
    "zshm": "3 user-space (frame -> payload, payload -> zenoh shm pool, shm -> Python bytes)",
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(listen: list[str], connect: list[str], mode: str = "tcp"):
    """Both ends of the ring and notify modes on zenoh's low-latency transport, as the sim and the camera
    service (``[services].low_latency``); tcp and zshm on the queued one (a frame does not fit one batch),
    zenoh's shared memory only for zshm."""
    from stack import transport

    return transport.make_config(None, mode="peer", listen=listen, connect=connect, multicast=False,
                                 low_latency=mode in ("ring", "notify"),
                                 gossip=False, shared_memory=mode == "zshm")


def _consumer(mode: str, endpoint: str, ring_name: str, n: int, timeout_s: float, ready, out) -> None:
    """Consumer process: collect per-frame latencies (ns) and send them to the parent."""
    import threading

    import zenoh

    from stack import messages, transport
    from stack.framering import FrameRing

    lat: list[int] = []
    bad = [0]
    done = threading.Event()
    ring = [None]

    def on_frame(rec):
        msg = rec.msg
        if mode == "notify":
            lat.append(time.time_ns() - msg.stamp_ns)
            if len(lat) >= n:
                done.set()
            return
        if ring[0] is None:
            ring[0] = FrameRing.open(msg.shm_name)
        got = ring[0].read(msg.frame_seq)
        if got is None or not ring[0].valid(msg.frame_seq):
            bad[0] += 1
            return
        lat.append(time.time_ns() - msg.stamp_ns)
        if len(lat) >= n:
            done.set()

    def on_sample(sample):
        buf = sample.payload.to_bytes()
        img = np.frombuffer(buf, np.uint8, W * H, 8).reshape(H, W)
        lat.append(time.time_ns() - struct.unpack_from("<q", buf, 0)[0])
        if img.shape != (H, W):
            bad[0] += 1
        if len(lat) >= n:
            done.set()

    cfg = _config([], [endpoint], mode)
    with transport.open_session(cfg) as s:
        if mode in ("ring", "notify"):
            sub = transport.Latest(s, messages.sim_frame("bench"), messages.FRAME, on_message=on_frame,
                                   direct=True)
        else:
            sub = s.declare_subscriber("bench/frames", zenoh.handlers.Callback(on_sample, indirect=False))
        ready.set()
        done.wait(timeout_s)
        (sub.close if mode in ("ring", "notify") else sub.undeclare)()
        if ring[0] is not None:
            ring[0].close()
    out.put((lat, bad[0]))


def run_mode(mode: str, frames: int, rate_hz: float) -> dict:
    """Run one path; return latency figures (s) and counts."""
    from stack import messages, transport
    from stack.framering import FrameRing

    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    ctx = mp.get_context("spawn")
    ready, out = ctx.Event(), ctx.Queue()
    name = f"cdpr-bench-{os.getpid()}-frames"
    total = frames + WARMUP
    proc = ctx.Process(target=_consumer, args=(mode, endpoint, name, total, total / rate_hz + 30.0, ready, out))
    frame = np.random.default_rng(0).integers(0, 255, (H, W), dtype=np.uint8)
    ring = FrameRing.create(name, 4, H, W) if mode == "ring" else None
    try:
        with transport.open_session(_config([endpoint], [], mode)) as s:
            proc.start()
            if not ready.wait(60):
                raise RuntimeError("consumer did not start")
            if mode in ("ring", "notify"):
                pub = transport.Publisher(s, messages.sim_frame("bench"), messages.FRAME, express=True)
                pub.wait_matched(10.0)
            else:
                import zenoh

                pub = s.declare_publisher("bench/frames", congestion_control=zenoh.CongestionControl.BLOCK)
                time.sleep(1.0)  # let the subscription propagate
            payload = bytearray(8 + W * H)
            period = 1.0 / rate_hz
            t_next = time.monotonic()
            for seq in range(total):
                t_next += period
                stamp = time.time_ns()
                if mode in ("ring", "notify"):
                    if ring is not None:
                        ring.write(seq, frame, stamp)
                    pub.put(stamp_ns=stamp, frame_seq=seq, width=W, height=H, pixel_format="mono8",
                            shm_name=name)
                else:
                    struct.pack_into("<q", payload, 0, stamp)
                    payload[8:] = frame.data
                    pub.put(payload)
                delay = t_next - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            lat, bad = out.get(timeout=total / rate_hz + 60.0)
            (pub.close if mode in ("ring", "notify") else pub.undeclare)()
        proc.join(30)
    finally:
        if proc.is_alive():
            proc.kill()
            proc.join()
        if ring is not None:
            ring.close()
    x = np.asarray(lat[WARMUP:], dtype=np.float64) * 1e-9
    return {"mode": mode, "received": len(lat), "sent": total, "bad": bad,
            "p50_s": float(np.median(x)) if x.size else float("nan"),
            "p99_s": float(np.percentile(x, 99)) if x.size else float("nan"),
            "copies": COPIES[mode]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--rate", type=float, default=100.0, help="frames per second")
    p.add_argument("--modes", default="ring,notify,tcp,zshm")
    a = p.parse_args(argv)
    from stack import transport

    transport.use_single_worker_runtime()      # as the stack's services; the consumers inherit it
    print(f"640x480 mono8 ({W * H} B), {a.frames} frames at {a.rate:g} Hz, producer -> consumer process")
    for mode in a.modes.split(","):
        r = run_mode(mode, a.frames, a.rate)
        print(f"{mode:5s} p50 {r['p50_s'] * 1e6:8.0f} us  p99 {r['p99_s'] * 1e6:8.0f} us  "
              f"received {r['received']}/{r['sent']} (bad {r['bad']})  copies: {r['copies']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
