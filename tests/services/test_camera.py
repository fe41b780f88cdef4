"""Camera service as a subprocess: frames rendered into a FrameRing by the test, announced on
sim_frame over Zenoh, poses checked against the truth."""

import math
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from stack import messages, transport

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
SHM = Path("/dev/shm")
TIMEOUT_S = 30.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_config(src: Path, tmp_path: Path, inline: bool = True) -> Path:
    """Copy of a robot TOML with a [services] section of its own: free ports, private run_dir."""
    text = src.read_text()
    i = text.find("\n[services")
    if i >= 0:
        text = text[:i]
    text += f"""
[services]
zenoh_config = "{CONFIGS / 'zenoh' / 'one-host.json5'}"
run_dir = "{tmp_path / 'run'}"

[services.endpoints]
sim = "tcp/127.0.0.1:{_free_port()}"
camera = "tcp/127.0.0.1:{_free_port()}"

[services.camera]
source = "sim"
inline = {'true' if inline else 'false'}
"""
    out = tmp_path / src.name
    out.write_text(text)
    return out


class Rig:
    """The test plays the simulator: a FrameRing, a sim_frame publisher, and the camera subprocess."""

    def __init__(self, src: Path, tmp_path: Path, topic: str, inline: bool = True):
        from services.common import zenoh_config_for
        from stack import robot as robot_mod
        from stack.framering import FrameRing

        self.path = write_config(src, tmp_path, inline)
        self.robot = robot_mod.load(self.path)
        self.name = f"cdpr-test-{os.getpid()}-{uuid.uuid4().hex[:8]}-frames"
        cam = self.robot.config["camera"]
        self.ring = FrameRing.create(self.name, 4, int(cam["height_px"]), int(cam["width_px"]))
        self._session_cm = transport.open_session(zenoh_config_for(self.robot, "sim"))
        self.session = self._session_cm.__enter__()
        r = self.robot.name
        self.frames = transport.Publisher(self.session, messages.sim_frame(r), messages.FRAME)
        self.schema = messages.POSE if topic == "pose" else messages.POSE_TAG
        self.key = messages.pose(r) if topic == "pose" else messages.pose_tag(r)
        self.out = transport.Latest(self.session, self.key, self.schema, dims={"dof": self.robot.dof})
        self.status = transport.Latest(self.session, messages.status(r, "camera"), messages.SERVICE_STATUS)
        self.alive = transport.AliveWatcher(self.session, r)
        self.stderr = open(tmp_path / "camera.stderr", "w+")
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen([sys.executable, "-m", "services.camera", "--config", str(self.path), "--sim"],
                                     cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=self.stderr)
        self.seq = 0

    def log(self) -> str:
        self.stderr.flush()
        self.stderr.seek(0)
        return self.stderr.read()

    def wait_ready(self):
        assert self.alive.wait("camera", True, TIMEOUT_S), self.log()
        assert self.status.wait_until(lambda: (m := self.status.get()) is not None and m.state == "running",
                                      TIMEOUT_S), self.log()
        assert self.frames.wait_matched(TIMEOUT_S), "camera never subscribed to sim_frame"

    def announce(self, render) -> tuple[int, int]:
        """Render the next frame into the ring (``render(view)``), commit and announce it."""
        seq = self.seq
        self.seq += 1
        render(self.ring.begin(seq))
        stamp = time.time_ns()
        self.ring.commit(seq, stamp)
        self.frames.put(stamp_ns=stamp, frame_seq=seq, width=self.ring.width, height=self.ring.height,
                        pixel_format="mono8", shm_name=self.name)
        return seq, stamp

    def result_for(self, seq: int):
        ok = self.out.wait_until(lambda: (m := self.out.get()) is not None and self._frame_seq(m) >= seq,
                                 TIMEOUT_S)
        assert ok, f"no result for frame {seq}\n{self.log()}"
        return self.out.get()

    def _frame_seq(self, m) -> int:
        if self.schema is messages.POSE:
            return m.frame_seq
        return self._tag_seqs.get(m.stamp_ns, -1)

    def terminate(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=5)

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        for x in (self.alive, self.status, self.out, self.frames):
            x.close()
        self._session_cm.__exit__(None, None, None)
        self.ring.close()
        self.stderr.close()


@pytest.fixture(params=[True, False], ids=["inline", "mailbox"])
def led_rig(tmp_path, request):
    rig = Rig(CONFIGS / "pisaro2.toml", tmp_path, "pose", inline=request.param)
    try:
        rig.wait_ready()
        yield rig
    finally:
        rig.close()


@pytest.fixture
def tag_rig(tmp_path):
    rig = Rig(CONFIGS / "acrobot.toml", tmp_path, "pose_tag")
    rig._tag_seqs = {}
    try:
        rig.wait_ready()
        yield rig
    finally:
        rig.close()


def test_led_poses_match_truth_and_lost_leds_are_reported(led_rig):
    from services.camera import camera_model
    from sim.render import LedFrameRenderer

    rig = led_rig
    cam = rig.robot.config["camera"]
    renderer = LedFrameRenderer(camera_model(cam), float(cam["led_side_m"]))
    truth = [(0.0, 0.0, 0.0), (0.05, -0.03, 0.02), (-0.2, 0.15, -0.1), (0.3, -0.25, 0.15), (0.1, 0.2, -0.03)]
    for X in truth:
        seq, stamp = rig.announce(lambda out: renderer.render(np.array(X), out=out))
        m = rig.result_for(seq)
        assert m.frame_seq == seq and m.valid and m.reason == ""
        assert m.stamp_ns == stamp                          # the exposure stamp, not the publish time
        assert m.frame_stamp_ns >= stamp and m.latency_s >= 0.0 and m.detect_s > 0.0
        err = np.asarray(m.X) - np.asarray(X)
        assert np.hypot(err[0], err[1]) < 1e-3, (X, m.X)
        assert abs(err[2]) < 2e-3, (X, m.X)
    last = np.asarray(m.X)

    # One LED occluded: invalid, with the reason, and the last X (no guess).
    seq, _ = rig.announce(lambda out: renderer.render(np.array((0.12, 0.1, 0.0)), out=out,
                                                      visible=(True, True, False, True)))
    m = rig.result_for(seq)
    assert m.frame_seq == seq and not m.valid
    assert "leds_lost" in m.reason and "blob_count" in m.reason
    np.testing.assert_array_equal(np.asarray(m.X), last)

    # get() on the pose key answers the latest pose.
    got = transport.request(rig.session, rig.key, messages.POSE, timeout_s=5.0, dims={"dof": 3})
    assert got is not None and got.frame_seq == seq and not got.valid

    # Recovery: the next good frame is valid again.
    seq, _ = rig.announce(lambda out: renderer.render(np.array((0.0, 0.05, 0.01)), out=out))
    m = rig.result_for(seq)
    assert m.valid and abs(m.X[1] - 0.05) < 1e-3

    assert rig.terminate() == 0, rig.log()
    assert rig.alive.wait("camera", False, TIMEOUT_S)
    assert (SHM / rig.name).exists()                        # the consumer never unlinked the producer's ring
    assert "leaked" not in rig.log()
    rig.ring.close()
    assert not (SHM / rig.name).exists()


def test_overwritten_frame_is_counted(led_rig):
    from services.camera import camera_model
    from sim.render import LedFrameRenderer

    rig = led_rig
    cam = rig.robot.config["camera"]
    renderer = LedFrameRenderer(camera_model(cam), float(cam["led_side_m"]))
    for s in range(rig.ring.slots + 1):                     # frame 0 is overwritten by frame 4
        rig.ring.write(s, renderer.render(np.zeros(3)), time.time_ns())
    rig.seq = rig.ring.slots + 1
    rig.frames.put(stamp_ns=time.time_ns(), frame_seq=0, width=rig.ring.width, height=rig.ring.height,
                   pixel_format="mono8", shm_name=rig.name)
    assert rig.status.wait_until(
        lambda: (m := rig.status.get()) is not None and m.counters.get("frames_overwritten", 0) >= 1, TIMEOUT_S)
    assert rig.out.get() is None                            # nothing was published for it
    seq, _ = rig.announce(lambda out: renderer.render(np.array((0.02, 0.0, 0.0)), out=out))
    assert rig.result_for(seq).valid

    # The producer restarts with a new segment of the same name, counting from 0 again.
    from stack.framering import FrameRing

    rig.ring.close()
    rig.ring = FrameRing.create(rig.name, 4, rig.ring.height, rig.ring.width)
    rig.seq = 0
    prev = rig.out.get().seq
    seq, _ = rig.announce(lambda out: renderer.render(np.array((-0.04, 0.03, 0.0)), out=out))
    assert rig.out.wait_until(lambda: rig.out.get().seq > prev, TIMEOUT_S), rig.log()
    m = rig.out.get()
    assert m.frame_seq == 0 and m.valid and abs(m.X[0] + 0.04) < 1e-3
    assert rig.terminate() == 0, rig.log()


def test_apriltag_mode(tag_rig):
    from services.camera import camera_model
    from sim.render import AprilTagFrameRenderer

    rig = tag_rig
    cam = rig.robot.config["camera"]
    renderer = AprilTagFrameRenderer(camera_model(cam), int(cam["tag_id"]), float(cam["tag_size_m"]))

    def cMo(x, y, z, yaw):
        c, s = math.cos(yaw), math.sin(yaw)
        T = np.eye(4)
        T[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = (x, y, z)
        return T

    for truth in (cMo(0.0, 0.0, 0.3, 0.0), cMo(0.02, -0.015, 0.25, 0.3)):
        seq, stamp = rig.announce(lambda out: renderer.render(truth, out=out))
        rig._tag_seqs[stamp] = seq
        m = rig.result_for(seq)
        assert m.valid and m.tag_id == int(cam["tag_id"]) and m.stamp_ns == stamp
        cMo_m = np.asarray(m.cMo)
        assert np.linalg.norm(cMo_m[:3, 3] - truth[:3, 3]) < 5e-3
        R_err = cMo_m[:3, :3].T @ truth[:3, :3]
        assert math.acos(max(-1.0, min(1.0, (np.trace(R_err) - 1) / 2))) < 0.05
        np.testing.assert_allclose(m.o, truth[:2, 3] / truth[2, 3], atol=2e-3)
    last = np.asarray(m.cMo)

    seq, stamp = rig.announce(lambda out: out.fill(90))    # no tag in view
    rig._tag_seqs[stamp] = seq
    m = rig.result_for(seq)
    assert not m.valid and "not found" in m.reason
    np.testing.assert_array_equal(np.asarray(m.cMo), last)

    got = transport.request(rig.session, rig.key, messages.POSE_TAG, timeout_s=5.0)
    assert got is not None and got.stamp_ns == stamp and not got.valid

    assert rig.terminate() == 0, rig.log()
