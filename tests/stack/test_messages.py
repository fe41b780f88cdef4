"""Schemas, codec and key expressions of stack.messages."""

from __future__ import annotations

import math
import pickle

import msgpack
import numpy as np
import pytest

from stack import messages as m
from stack.errors import ConfigError, MessageError

STAMP = 1_765_000_000_123_456_789

SAMPLES = {
    "Pose": dict(X=[0.1, 0.5, 0.02], valid=True, reason="", frame_seq=7, frame_stamp_ns=STAMP + 10,
                 detect_s=3e-4, latency_s=1e-3),
    "PoseTag": dict(cMo=np.eye(4), o=[0.01, -0.02], valid=True, reason="", tag_id=3, latency_s=0.002),
    "ImuRaw": dict(accel_mps2=[0.1, 9.81, 0.0], gyro_radps=[0.0, 0.0, 0.3], temp_C=31.5),
    "Velocity": dict(Xdot=[0.01, -0.02, 0.1], flags=m.VELOCITY_FLAGS["bias_estimating"]),
    "WinchGoal": dict(l2=[1.0, 1.1, 1.2], mode="position"),
    "WinchState": dict(position_m=[1.0, 1.1, 1.2], velocity_mps=[0.0, 0.01, -0.01],
                       current_A=[0.2, 0.3, 0.25], error_bits=[0, 0, 4], torque=True, goal_m=[1.0, 1.1, 1.2]),
    "ControlStatus": dict(mode="dvs", armed=True, hold_cause="", tensions=[10.0, 12.0, 11.0], tensions_est=[11.0, 12.5, -1.0],
                          clamps=2, overruns=0, period_s=0.01, step_s=2.1e-4, lateness_s=5e-5,
                          counters={"poses": 1000, "stale_pose": 3}, X_ref=[0.1, -0.1, 0.0],
                          traj_t0_ns=1_700_000_000_000_000_000, traj={"kind": "square", "side_m": 0.21}),
    "ModeCommand": dict(mode="dvs", action="start", args={"trajectory": "circle", "radius_m": 0.1,
                                                           "loops": 2, "record": True}),
    "TeleopCommand": dict(vel=[0.05, 0.0, -0.1], buttons=["A", "RB"], deadman=True),
    "EStop": dict(source="monitor", reason="operator", engaged=True),
    "Truth": dict(X=[0.1, 0.5, 0.02], Xdot=[0.0, 0.0, 0.0], tensions=[10.0, 11.0, 12.0],
                  l1=[1.0, 1.1, 1.2], l2=[1.001, 1.101, 1.201], sim_time_s=12.5),
    "Devices": dict(devices={"dynamixel": "/dev/pts/5", "imu": "sim-imu", "camera": "cdpr-frames"}),
    "Frame": dict(frame_seq=4, width=8, height=6, pixel_format="mono8",
                  image=np.arange(48, dtype=np.uint8).reshape(6, 8)),
    "ServiceStatus": dict(service="winch", state="running", counters={"bus_errors": 0}, rejected=1),
}


def enc(schema, seq=5, stamp_ns=STAMP, **fields):
    return m.encode(schema, seq=seq, stamp_ns=stamp_ns, **fields)


def raw_payload(schema, **changes):
    """A valid payload of ``schema`` as a dict, with ``changes`` applied (None deletes a key)."""
    d = msgpack.unpackb(enc(schema, **SAMPLES[schema.name]))
    for k, v in changes.items():
        if v is None:
            d.pop(k, None)
        else:
            d[k] = v
    return msgpack.packb(d, use_bin_type=True)


def assert_same(got, want):
    if isinstance(want, np.ndarray) or (isinstance(want, list) and want and
                                        isinstance(want[0], float)):
        np.testing.assert_array_equal(got, np.asarray(want))
    elif isinstance(want, list):
        assert tuple(got) == tuple(want)
    elif isinstance(want, dict):
        assert dict(got) == want
    else:
        assert got == want and type(got) is type(want)


def test_every_schema_has_a_sample():
    assert set(SAMPLES) == set(m.SCHEMAS)


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_round_trip(name):
    schema = m.SCHEMAS[name]
    payload = enc(schema, seq=42, **SAMPLES[name])
    msg = m.decode(schema, payload)
    assert (msg.v, msg.seq, msg.stamp_ns) == (schema.version, 42, STAMP)
    assert msg.schema is schema
    for k, want in SAMPLES[name].items():
        assert_same(msg[k], want)
        assert_same(getattr(msg, k), want)
    for f in schema.fields:
        if f.kind == "array" and (f.required or f.name in SAMPLES[name]):
            assert msg[f.name].dtype == np.float64 and not msg[f.name].flags.writeable
    with pytest.raises(AttributeError):
        msg.seq = 1
    again = pickle.loads(pickle.dumps(msg))
    assert again.schema == schema and again.seq == 42
    assert set(msg) == {"v", "seq", "stamp_ns", *(f.name for f in schema.fields)}


def test_optional_fields_read_none_and_are_not_sent():
    payload = enc(m.ESTOP, source="winch", reason="overcurrent")
    assert "engaged" not in msgpack.unpackb(payload)
    msg = m.decode(m.ESTOP, payload)
    assert msg.engaged is None and msg.reason == "overcurrent"


def test_arrays_are_copies_and_ints_become_floats():
    X = np.array([1.0, 2.0, 3.0])
    msg = m.decode(m.POSE, enc(m.POSE, **{**SAMPLES["Pose"], "X": X}))
    X[0] = 99.0
    assert msg.X[0] == 1.0
    msg = m.decode(m.VELOCITY, enc(m.VELOCITY, Xdot=[1, 2, 3], flags=0))
    assert msg.Xdot.dtype == np.float64 and msg.Xdot.tolist() == [1.0, 2.0, 3.0]
    assert type(msgpack.unpackb(enc(m.VELOCITY, Xdot=np.array([1, 2, 3]), flags=0))["Xdot"][0]) is float


def test_image_is_a_bytes_field_decoded_without_copy():
    img = np.random.default_rng(1).integers(0, 255, (480, 640), dtype=np.uint8)
    payload = enc(m.FRAME, frame_seq=1, width=640, height=480, pixel_format="mono8", image=img)
    assert 300_000 < len(payload) < 310_000
    msg = m.decode(m.FRAME, payload)
    assert msg.image.shape == (480, 640) and msg.image.dtype == np.uint8
    assert not msg.image.flags.writeable and not msg.image.flags.owndata
    np.testing.assert_array_equal(msg.image, img)
    # the image must agree with width and height
    with pytest.raises(MessageError, match="Frame.image"):
        enc(m.FRAME, frame_seq=1, width=320, height=480, pixel_format="mono8", image=img)
    bad = raw_payload(m.FRAME, width=7)
    with pytest.raises(MessageError, match="Frame.image"):
        m.decode(m.FRAME, bad)


def test_symbolic_dims_agree_across_fields_and_with_caller():
    with pytest.raises(MessageError, match="WinchState.velocity_mps.*'n'"):
        enc(m.WINCH_STATE, **{**SAMPLES["WinchState"], "velocity_mps": [0.0, 0.0]})
    payload = enc(m.WINCH_GOAL, l2=[1.0] * 8, mode="position")  # ACROBOT: 8 cables
    assert m.decode(m.WINCH_GOAL, payload).l2.shape == (8,)
    assert m.decode(m.WINCH_GOAL, payload, dims={"n": 8}).l2.shape == (8,)
    with pytest.raises(MessageError, match="WinchGoal.l2"):
        m.decode(m.WINCH_GOAL, payload, dims={"n": 3})
    with pytest.raises(MessageError, match="WinchGoal.l2"):
        enc(m.WINCH_GOAL, l2=[1.0] * 8, mode="position", dims={"n": 3})


# ------------------------------------------------------------------------------------- rejects


@pytest.mark.parametrize("payload, where", [
    (b"\xc1", "malformed msgpack"),
    (b"\x93\x01", "malformed msgpack"),                      # truncated array
    (msgpack.packb({"v": 1}) + b"\x00", "malformed msgpack"),  # trailing bytes
    (msgpack.packb([1, 2, 3]), "expected a map"),
    (msgpack.packb(3.0), "expected a map"),
    (b"", "malformed msgpack"),
])
def test_reject_not_a_message(payload, where):
    with pytest.raises(MessageError, match=f"Pose.<payload>: {where}"):
        m.decode(m.POSE, payload)


@pytest.mark.parametrize("changes, match", [
    ({"v": 2}, r"Pose\.v: version 2"),
    ({"v": None}, r"Pose\.v: version None"),
    ({"v": True}, r"Pose\.v: version True"),
    ({"seq": None}, r"Pose\.seq: missing"),
    ({"seq": -1}, r"Pose\.seq: -1 outside"),
    ({"stamp_ns": 1.5}, r"Pose\.stamp_ns: expected int"),
    ({"valid": None}, r"Pose\.valid: missing required field"),
    ({"X": None}, r"Pose\.X: missing required field"),
    ({"valid": 1}, r"Pose\.valid: expected bool"),
    ({"reason": 5}, r"Pose\.reason: expected str"),
    ({"frame_seq": 1.0}, r"Pose\.frame_seq: expected int"),
    ({"frame_seq": True}, r"Pose\.frame_seq: expected int"),
    ({"detect_s": "0.1"}, r"Pose\.detect_s: expected float"),
    ({"X": "abc"}, r"Pose\.X"),
    ({"X": ["0.1", "0.2", "0.3"]}, r"Pose\.X: expected numbers"),
    ({"X": [True, False, True]}, r"Pose\.X: expected numbers"),
    ({"X": {"a": 1}}, r"Pose\.X"),
    ({"X": [[0.1, 0.2, 0.3]]}, r"Pose\.X: expected 1-d shape"),
    ({"X": [0.1, [0.2], 0.3]}, r"Pose\.X"),
    ({"X": [0.1, math.nan, 0.3]}, r"Pose\.X: non-finite"),
    ({"X": [0.1, math.inf, 0.3]}, r"Pose\.X: non-finite"),
    ({"detect_s": math.nan}, r"Pose\.detect_s: non-finite"),
    ({"latency_s": -math.inf}, r"Pose\.latency_s: non-finite"),
    ({"latency_s": 11.0}, r"Pose\.latency_s: 11.0 outside bounds"),
    ({"detect_s": -1e-3}, r"Pose\.detect_s: -0.001 outside bounds"),
    ({"reason": "x" * 201}, r"Pose\.reason: longer than 200"),
    ({"extra": 1}, r"Pose\.extra: unknown field"),
])
def test_reject_bad_pose_fields(changes, match):
    with pytest.raises(MessageError, match=match):
        m.decode(m.POSE, raw_payload(m.POSE, **changes))


@pytest.mark.parametrize("schema, changes, match", [
    (m.POSE_TAG, {"cMo": np.eye(3).tolist()}, r"PoseTag\.cMo: expected shape \(4, 4\)"),
    (m.POSE_TAG, {"cMo": [[math.nan] * 4] * 4}, r"PoseTag\.cMo: non-finite"),
    (m.POSE_TAG, {"o": [0.1, 0.2, 0.3]}, r"PoseTag\.o"),
    (m.WINCH_GOAL, {"l2": [1.0, -0.5, 1.0]}, r"WinchGoal\.l2: element outside bounds"),
    (m.WINCH_GOAL, {"mode": "fly"}, r"WinchGoal\.mode: 'fly' not one of"),
    (m.WINCH_STATE, {"error_bits": [0, "x", 0]}, r"WinchState\.error_bits: item 'x'"),
    (m.WINCH_STATE, {"error_bits": 4}, r"WinchState\.error_bits: expected list"),
    (m.CONTROL_STATUS, {"counters": {"a": 1.5}}, r"ControlStatus\.counters: value of 'a'"),
    (m.CONTROL_STATUS, {"counters": [1, 2]}, r"ControlStatus\.counters: expected map"),
    (m.MODE_COMMAND, {"action": "explode"}, r"ModeCommand\.action"),
    (m.MODE_COMMAND, {"args": {"k": math.nan}}, r"ModeCommand\.args: value of 'k'"),
    (m.MODE_COMMAND, {"args": {"k": [1, 2]}}, r"ModeCommand\.args: value of 'k'"),
    (m.TELEOP_COMMAND, {"vel": [0.0, 20.0, 0.0]}, r"TeleopCommand\.vel: element outside bounds"),
    (m.IMU_RAW, {"temp_C": 500.0}, r"ImuRaw\.temp_C: 500.0 outside"),
    (m.IMU_RAW, {"gyro_radps": [0.0, 0.0]}, r"ImuRaw\.gyro_radps: expected shape \(3,\)"),
    (m.SERVICE_STATUS, {"state": "sleepy"}, r"ServiceStatus\.state"),
    (m.FRAME, {"image": "pixels"}, r"Frame\.image: expected bytes"),
    (m.TRUTH, {"l1": [1.0, 1.0]}, r"Truth\.l1: dimension 'n'"),
])
def test_reject_bad_fields_of_other_schemas(schema, changes, match):
    with pytest.raises(MessageError, match=match):
        m.decode(schema, raw_payload(schema, **changes))


def test_reject_huge_payload_before_parsing():
    huge = b"\xc1" * (m.POSE.max_bytes + 1)  # would not even parse: the size check comes first
    with pytest.raises(MessageError, match=r"Pose\.<payload>: \d+ bytes exceed"):
        m.decode(m.POSE, huge)
    with pytest.raises(MessageError, match=r"ControlStatus\.<payload>: \d+ bytes exceed"):
        enc(m.CONTROL_STATUS, **{**SAMPLES["ControlStatus"],
                                 "counters": {f"c{i:0300d}": i for i in range(256)}})


def test_encode_rejects_like_decode():
    good = SAMPLES["Pose"]
    with pytest.raises(MessageError, match=r"Pose\.X: non-finite"):
        enc(m.POSE, **{**good, "X": np.array([0.0, np.nan, 0.0])})
    with pytest.raises(MessageError, match=r"Pose\.valid: missing"):
        enc(m.POSE, **{k: v for k, v in good.items() if k != "valid"})
    with pytest.raises(MessageError, match=r"Pose\.colour: unknown field"):
        enc(m.POSE, **good, colour="red")
    with pytest.raises(MessageError, match=r"Pose\.seq"):
        enc(m.POSE, seq=-3, **good)
    with pytest.raises(MessageError, match=r"Pose\.stamp_ns"):
        enc(m.POSE, stamp_ns=float(STAMP), **good)
    with pytest.raises(MessageError, match=r"Pose\.X: expected numbers"):
        enc(m.POSE, **{**good, "X": ["a", "b", "c"]})
    # numpy scalars are accepted and sent as plain msgpack numbers
    p = enc(m.POSE, **{**good, "frame_seq": np.int64(3), "detect_s": np.float32(0.5),
                       "valid": np.bool_(False)})
    msg = m.decode(m.POSE, p)
    assert (msg.frame_seq, msg.detect_s, msg.valid) == (3, 0.5, False)


# ---------------------------------------------------------------------------------- key exprs


def test_key_expressions():
    r = "pisaro2"
    assert m.pose(r) == "cdpr/pisaro2/camera/pose"
    assert m.pose_tag(r) == "cdpr/pisaro2/camera/pose_tag"
    assert m.imu_raw(r) == "cdpr/pisaro2/imu/raw"
    assert m.imu_velocity(r) == "cdpr/pisaro2/imu/velocity"
    assert m.winch_goal(r) == "cdpr/pisaro2/control/winch_goal"
    assert m.winch_state(r) == "cdpr/pisaro2/winch/state"
    assert m.control_status(r) == "cdpr/pisaro2/control/status"
    assert m.mode_cmd(r) == "cdpr/pisaro2/control/cmd"
    assert m.teleop_cmd(r) == "cdpr/pisaro2/teleop/cmd"
    assert m.estop(r) == "cdpr/pisaro2/estop"
    assert m.sim_truth(r) == "cdpr/pisaro2/sim/truth"
    assert m.sim_devices(r) == "cdpr/pisaro2/sim/devices"
    assert m.sim_frame(r) == "cdpr/pisaro2/sim/frame"
    assert m.status(r, "winch") == "cdpr/pisaro2/winch/health"
    assert m.alive(r, "camera") == "cdpr/pisaro2/alive/camera"
    assert m.alive_all(r) == "cdpr/pisaro2/alive/*"
    assert m.everything(r) == "cdpr/pisaro2/**"
    assert m.parse_alive("cdpr/pisaro2/alive/camera") == ("pisaro2", "camera")
    assert {t: m.key(r, t) for t in m.TOPICS}["winch_state"] == m.winch_state(r)
    assert m.schema_of("pose") is m.POSE
    # no two topics share a key
    keys = [m.key(r, t) for t in m.TOPICS]
    assert len(set(keys)) == len(keys)


@pytest.mark.parametrize("bad", ["", "Robot", "a/b", "a*", "a$b", "x?y", "a b"])
def test_key_names_are_checked(bad):
    with pytest.raises(ConfigError, match="robot"):
        m.pose(bad)
    with pytest.raises(ConfigError, match="service"):
        m.alive("pisaro2", bad)


def test_parse_alive_rejects_other_keys():
    with pytest.raises(MessageError):
        m.parse_alive("cdpr/pisaro2/camera/pose")


def test_sequencer_counts_per_publisher():
    a, b = m.Sequencer(), m.Sequencer(start=10)
    assert [a(), a(), a.next()] == [0, 1, 2]
    assert a.count == 3 and b() == 10 and b.count == 11


def test_describe_lists_fields_and_units():
    text = m.describe(m.WINCH_STATE)
    assert "WinchState v1" in text and "position_m: array[n] [m]" in text


def test_schema_declarations_are_checked():
    with pytest.raises(ValueError, match="reserved"):
        m.Schema("Bad", 1, (m.F("seq", "int"),))
    with pytest.raises(ValueError, match="shape"):
        m.F("a", "array")
    with pytest.raises(ValueError, match="kind"):
        m.F("a", "complex")


def test_an_absent_optional_array_reads_none():
    sample = {k: v for k, v in SAMPLES["WinchState"].items() if k != "goal_m"}
    msg = m.decode(m.WINCH_STATE, enc(m.WINCH_STATE, **sample))
    assert msg.goal_m is None
    with pytest.raises(m.MessageError, match="goal_m"):
        enc(m.WINCH_STATE, **dict(sample, goal_m=[1.0, float("nan"), 1.0]))
