"""``python -m services.monitor record`` against the whole PiSaRo2 stack (``Stack`` with the simulator).

A long recording at the stack's full rates must lose no message: in the file, every key's sequence
numbers run without a gap from its first message to its last. A recorder killed by SIGKILL leaves a file
readable up to its last flushed chunk; one stopped by SIGTERM finishes the file (summary and footer).
The file format itself and the small-publisher cases are tested in ``test_monitor.py``.

Transport queues. With Zenoh's default transmission queues (2 batches per priority, congestion control
DROP after 1 ms; the deployment config ``configs/zenoh/one-host.json5`` now has 16 in the data queue and
the same 1 ms: a control loop's put never waits longer) the *publishers* drop
messages whenever their process stalls for more than a millisecond with express samples queued, which
is routine on this loaded 2-core machine. Measured in 20 s runs with the recorder and a second,
independent subscriber: 1-4 % of the poses and 0.1-0.3 % of the IMU, winch and control messages lost,
the same sequence numbers at both subscribers for the most part (the sim's batched, non-express keys
lost none); with deeper queues, none anywhere. Those drops are the stack's (its transport settings), not
the recorder's, so this module gives the stack's processes :data:`TX_QUEUE` (16 batches in the data
queue, the most Zenoh allows, and up to 200 ms before a drop): a recorder that does not keep up still
makes them drop (its link's queue fills and stays full), a machine stall of the publisher does not, and
a gap in the file is the recorder's.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections import defaultdict

import pytest

from services.common import zenoh_config_for
from services.imu import RAW_DECIMATION
from services.monitor import FLUSH_S, _reencode, read_mcap
from stack import messages as M
from stack import robot as robot_mod
from stack import transport

from ..conftest import CONFIGS, ROOT
from .stackutil import private_config, started_stack

RECORD_S = 30.0
"""Length of the "long" recording, s: 60 flush periods and some 70 000 messages (~2300 messages/s as
this loaded machine delivers them, ~3500 at the nominal rates) - long enough for the machine's stalls
(other engineers' tests, the stack's own garbage collections) to happen several times inside it, and for
the recorder to fall behind and catch up again; short enough to keep this module near 75 s (stack start
~15 s, the kill test ~15 s, stop ~5 s)."""

LOW_FRACTION = 0.15
"""Lowest fraction of a key's nominal rate accepted as "running": the publishers (camera detection,
the IMU read loop) deliver less than nominal when the 2-core machine is loaded (seen: pose 124 Hz of
500 with other stacks running). The rate itself is the stack's business; the recorder's is every
message the publisher sent (no gap)."""

TX_QUEUE = """    link: { tx: { queue: {
      size: { control: 2, real_time: 2, interactive_high: 2, interactive_low: 2, data_high: 2, data: 16,
              data_low: 2, background: 2 },
      congestion_control: { drop: { wait_before_drop: 200000, max_wait_before_drop_fragments: 50000 } },
    } } },
"""
"""Zenoh transmission queues of the stack's processes in this module (see the module docstring)."""

TIMEOUT = 60.0
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def _zenoh_config(tmp) -> str:
    text = (CONFIGS / "zenoh" / "one-host.json5").read_text()
    deployed = re.compile(r"^    link: \{ tx: \{ queue: .*?background: 2 \} \} \} \},\n", re.M | re.S)
    assert deployed.search(text), "the deployment's queue settings moved"
    path = tmp / "zenoh-deep-queues.json5"
    path.write_text(deployed.sub(lambda _: TX_QUEUE, text, count=1))
    return str(path)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("record_stack")
    cfg = private_config(tmp, replace={r"^zenoh_config = .*$": f'zenoh_config = "{_zenoh_config(tmp)}"'})
    r = robot_mod.load(cfg)
    lines: list[str] = []
    st = started_stack(cfg, lines)
    try:
        with transport.open_session(zenoh_config_for(r, "monitor")) as s:
            dims = {"n": r.n_cables, "dof": r.dof}
            flowing = [transport.Latest(s, key, schema, dims=dims) for key, schema in (
                (M.pose(r.name), M.POSE), (M.imu_velocity(r.name), M.VELOCITY),
                (M.winch_state(r.name), M.WINCH_STATE), (M.winch_goal(r.name), M.WINCH_GOAL))]
            try:
                for sub, what in zip(flowing, ("pose", "velocity", "winch state", "winch goal")):
                    assert sub.wait_new(30.0) is not None, (f"no {what}", lines[-40:])
            finally:
                for sub in flowing:
                    sub.close()
        yield {"cfg": cfg, "robot": r, "tmp": tmp, "stack": st}
    finally:
        st.stop()


def _record(cfg, path, *args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.monitor", "--config", str(cfg), "--json", "record",
                             str(path), *args], cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _stop(proc, sig, timeout=15.0) -> tuple[int, str, str]:
    """Send ``sig`` to a running recorder and collect its exit status and output (SIGKILL after timeout)."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return proc.returncode, out, err


def _cleanup(proc) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait(10.0)
    for stream in (proc.stdout, proc.stderr):
        stream.close()


def _why(proc) -> str:
    """The recorder's stderr (after killing it if it still runs), for an assertion message."""
    if proc.poll() is None:
        proc.kill()
        proc.wait(10.0)
    return proc.stderr.read()[-2000:]


def _by_key(records):
    """key -> list of (seq, log_time ns, data dict); every record is re-encoded with its stack schema
    (decodable, complete, valid)."""
    out = defaultdict(list)
    for schema_rec, ch, rec in records:
        data = json.loads(rec.data)
        if schema_rec is not None:
            _reencode(schema_rec, data)          # raises on a field missing, malformed or out of bounds
        out[ch.topic].append((data.get("seq"), rec.log_time, data))
    return out


def _lost(seqs: list[int]) -> int:
    assert all(b > a for a, b in zip(seqs, seqs[1:])), "sequence numbers out of order or repeated"
    return (seqs[-1] - seqs[0] + 1) - len(seqs)


def _nominal(r) -> dict[str, float]:
    """Key -> nominal publishing rate, Hz, from the robot's config."""
    n, c = r.name, r.config
    return {M.pose(n): float(c["camera"]["rate_hz"]), M.imu_velocity(n): float(c["imu"]["rate_hz"]),
            M.imu_raw(n): float(c["imu"]["rate_hz"]) / RAW_DECIMATION,
            M.winch_state(n): float(c["services"]["winch"]["rate_hz"]),
            M.winch_goal(n): float(c["control"]["rate_hz"]), M.sim_frame(n): float(c["camera"]["rate_hz"])}


def test_long_recording_at_full_rates_loses_nothing(stack):
    """A 30 s recording (:data:`RECORD_S`: "long" is 60 flush periods and ~70 000 messages, enough for
    the machine's stalls to make the recorder fall behind and catch up several times, and what the
    module's time budget allows) of every key: no sequence gap on any key, every message written is in
    the file, and each full-rate key ran at a plausible rate (between :data:`LOW_FRACTION` and 105 % of
    its nominal rate, over its messages' acquisition stamps) for the whole run."""
    r, path = stack["robot"], stack["tmp"] / "long.mcap"
    proc = _record(stack["cfg"], path, "--duration", str(RECORD_S))
    try:
        out, err = proc.communicate(timeout=RECORD_S + TIMEOUT)
    finally:
        _cleanup(proc)
    assert proc.returncode == 0, err[-3000:]
    summary = json.loads(out.strip().splitlines()[-1])
    keys = _by_key(read_mcap(path))
    nominal = _nominal(r)
    print(f"\nrecorded {summary['messages']} messages in {summary['wall_s']:.1f} s, recorder CPU "
          f"{summary['cpu_s']:.1f} s ({100 * summary['cpu_s'] / summary['wall_s']:.0f} % of a core), "
          f"worst backlog {summary['max_backlog_s']:.2f} s, lost {summary['lost']}")
    print(f"{'key':36s} {'messages':>8s} {'rate Hz':>8s} {'nominal':>8s} {'lost':>5s}")
    lost = {}
    for key in sorted(keys):
        rows = keys[key]
        seqs = [s for s, _, _ in rows]
        lost[key] = _lost(seqs)
        span = (rows[-1][2]["stamp_ns"] - rows[0][2]["stamp_ns"]) * 1e-9
        rate = (len(rows) - 1) / span if span > 0 else 0.0
        print(f"{key:36s} {len(rows):8d} {rate:8.1f} {nominal.get(key, float('nan')):8.0f} {lost[key]:5d}")
        assert summary["keys"][key] == len(rows)               # everything written is in the file
    assert summary["malformed"] == 0 and summary["restarts"] == {}
    assert set(nominal) <= set(keys), sorted(keys)
    assert lost == dict.fromkeys(keys, 0), {k: n for k, n in lost.items() if n}
    assert summary["lost"] == 0 and summary["gaps"] == {}
    for key, hz in nominal.items():
        rows = keys[key]
        span = (rows[-1][2]["stamp_ns"] - rows[0][2]["stamp_ns"]) * 1e-9    # acquisition times
        assert span > RECORD_S - 3.0, f"{key}: messages over {span:.1f} s only"
        assert LOW_FRACTION * hz * span < len(rows) < 1.05 * hz * span + 10, (key, len(rows), span)
    assert len(keys[M.control_status(r.name)]) > LOW_FRACTION * 20.0 * RECORD_S   # ~20 Hz


def _wait_flushes(paths, procs, n: int, deadline: float) -> None:
    """Wait until each file has grown ``n`` times (``n`` chunks flushed by its running recorder)."""
    for path, proc in zip(paths, procs):
        size, grown = (path.stat().st_size if path.exists() else 0), 0
        while grown < n:
            assert proc.poll() is None and time.monotonic() < deadline, _why(proc)
            time.sleep(0.02)
            now = path.stat().st_size if path.exists() else 0
            grown, size = grown + (now > size), now


def test_sigkill_leaves_a_readable_file_and_sigterm_finishes_it(stack):
    """SIGKILL right after a flush was seen on disk: the file reads up to that chunk, whose messages are
    all complete, valid and in sequence, the newest of them received after the test started watching
    for it (``t_watch``: deterministic) and within FLUSH_S + margin of the kill."""
    from mcap.reader import make_reader
    r, tmp = stack["robot"], stack["tmp"]
    killed, termed = tmp / "killed.mcap", tmp / "termed.mcap"
    fast = {M.pose(r.name), M.imu_velocity(r.name)}
    procs = [_record(stack["cfg"], p) for p in (killed, termed)]
    try:
        for proc in procs:
            assert proc.stdout.readline().startswith("recording"), _why(proc)
        deadline = time.monotonic() + TIMEOUT
        _wait_flushes((killed, termed), procs, 4, deadline)      # a few chunks of every key on disk
        t_watch = time.time_ns()
        _wait_flushes((killed,), procs, 3, deadline)             # the 2nd on: all received after t_watch
        procs[0].kill()
        t_kill = time.time_ns()
        code, out, err = _stop(procs[1], signal.SIGTERM)
    finally:
        for proc in procs:
            _cleanup(proc)
    assert procs[0].returncode == -signal.SIGKILL
    assert code == 0, err[-3000:]
    # killed: every message read is complete, valid and in sequence; the last one is recent
    keys = _by_key(read_mcap(killed))
    n = sum(len(v) for v in keys.values())
    last_ns = max(t for rows in keys.values() for _, t, _ in rows)
    lag_s = (t_kill - last_ns) * 1e-9
    print(f"\nSIGKILL: {n} messages readable on {len(keys)} keys, the last one received {lag_s:.3f} s before "
          f"the kill (flush period {FLUSH_S} s), lost {sum(_lost([s for s, _, _ in v]) for v in keys.values())}")
    assert fast <= set(keys) and min(len(keys[k]) for k in fast) > 100
    for key, rows in keys.items():
        assert _lost([s for s, _, _ in rows]) == 0, key
    assert last_ns > t_watch
    assert lag_s < FLUSH_S + 2.0        # margin: a stall of the test process between seeing and killing
    with open(killed, "rb") as f:
        assert f.read()[-8:] != b"\x89MCAP0\r\n"          # no closing magic: the file was cut
    # terminated: a finished file, with its summary, whose messages are all there and in sequence
    summary = json.loads(out.strip().splitlines()[-1])
    with open(termed, "rb") as f:
        assert f.read()[-8:] == b"\x89MCAP0\r\n"
        f.seek(0)
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        got = _by_key(reader.iter_messages())
    print(f"SIGTERM: {stats.message_count} messages in {stats.chunk_count} chunks on {len(got)} keys, "
          f"lost {summary['lost']}, recorder CPU {summary['cpu_s']:.1f} s in {summary['wall_s']:.1f} s")
    assert stats.message_count == summary["messages"] == sum(len(v) for v in got.values())
    assert {k: len(v) for k, v in got.items()} == summary["keys"]
    assert all(_lost([s for s, _, _ in rows]) == 0 for rows in got.values())
    assert summary["lost"] == 0
