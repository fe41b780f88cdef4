"""Key expressions and message schemas: the one place every topic and payload of the stack is defined.

Key expressions
---------------
Every key is ``cdpr/<robot>/<service>/<topic>`` and is built by a function of this module, never by a
string literal in a service: :func:`pose`, :func:`imu_raw`, :func:`winch_goal`, ... The table
:data:`TOPICS` maps each topic name to its service, its last key segment and its schema, so that a
recorder or a monitor can subscribe to everything by name. Two keys stand outside the pattern:
the e-stop ``cdpr/<robot>/estop`` (any service may raise it) and the liveliness tokens
``cdpr/<robot>/alive/<service>``.

Payloads
--------
Each payload is a msgpack map holding

- ``"v"``: the schema version (int), checked exactly on decode;
- ``"seq"``: the publisher's sequence number (int >= 0, see :class:`Sequencer`);
- ``"stamp_ns"``: the acquisition time of the data, wall-clock ns since the UNIX epoch (the time the
  measurement was taken, not the time it was sent);
- the data fields of the schema, in SI units (metres, radians, seconds, newtons, amperes), unless a
  field's ``unit`` says otherwise (pixels, degrees Celsius).

Small arrays travel as (nested) lists of floats; a large array (an image) is a msgpack ``bin`` field
(kind ``"bytes"`` with a ``dtype`` and a ``shape``) that decodes into a read-only numpy view without a
copy. Schemas are plain data (:class:`Schema` of :class:`Field`), read by one generic encoder and one
generic decoder; :func:`decode` checks the msgpack framing, the version, the field set, types, shapes
(symbolic dimensions such as ``("n",)`` must agree across the fields of a message, and with the
``dims`` the caller expects), finiteness, bounds and the payload size, and raises
:class:`stack.errors.MessageError` naming the schema and the field.

Decoded messages are :class:`Message` objects: read-only, attribute or item access, numpy arrays
with ``writeable=False``, maps as read-only mappings, lists as tuples. Optional fields that were not
sent read as ``None``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field as dc_field
from types import MappingProxyType
from typing import Any

import msgpack
import numpy as np

from stack.errors import ConfigError, MessageError

# --------------------------------------------------------------------------------------------------
# Schemas as data
# --------------------------------------------------------------------------------------------------

KINDS = ("float", "int", "str", "bool", "array", "bytes", "map", "list")
"""Field kinds. ``array``: float array given as (nested) lists; ``bytes``: msgpack bin, optionally a
numpy array of ``dtype``/``shape``; ``map``: str -> ``item`` values; ``list``: list of ``item``."""

SCALAR_ITEMS = ("float", "int", "str", "bool", "scalar")
"""Item kinds allowed in ``map`` and ``list`` fields; ``scalar`` accepts any of float/int/str/bool."""

HEADER = ("v", "seq", "stamp_ns")
"""Keys present in every payload, ahead of the schema's data fields."""

DEFAULT_MAX_BYTES = 64 * 1024
"""Default maximum encoded payload size of a schema, bytes."""


@dataclass(frozen=True, slots=True)
class Field:
    """One data field of a schema.

    Parameters
    ----------
    name : str
        Key in the msgpack map.
    kind : str
        One of :data:`KINDS`.
    shape : tuple of (int or str), optional
        For ``array`` and shaped ``bytes`` fields: the dimensions; a str is a symbolic dimension
        (e.g. ``"n"`` cables, ``"dof"`` degrees of freedom) bound once per message.
    required : bool
        A required field must be present and not None; an optional one may be absent (reads None).
    finite : bool
        For ``float`` and ``array``: reject NaN and infinities.
    bounds : (float, float), optional
        Inclusive bounds on a number or on every element of an array.
    item : str, optional
        Value kind of ``map`` and ``list`` fields, one of :data:`SCALAR_ITEMS`.
    choices : tuple of str, optional
        Allowed values of a ``str`` field.
    max_len : int, optional
        Maximum length of a str, list, map or bytes field (characters, items or bytes).
    dtype : str, optional
        For ``bytes`` fields that carry an array: numpy dtype string, e.g. ``"uint8"``.
    unit : str
        Unit of the value, for documentation and tools (``""`` when dimensionless).
    doc : str
        One line of meaning.
    """

    name: str
    kind: str
    shape: tuple[int | str, ...] | None = None
    required: bool = True
    finite: bool = True
    bounds: tuple[float, float] | None = None
    item: str | None = None
    choices: tuple[str, ...] | None = None
    max_len: int | None = None
    dtype: str | None = None
    unit: str = ""
    doc: str = ""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"field {self.name!r}: unknown kind {self.kind!r}")
        if self.kind == "array" and self.shape is None:
            raise ValueError(f"field {self.name!r}: an array needs a shape")
        if self.kind in ("map", "list") and self.item not in SCALAR_ITEMS:
            raise ValueError(f"field {self.name!r}: item must be one of {SCALAR_ITEMS}")


@dataclass(frozen=True, slots=True)
class Schema:
    """A message type: a name, a version and its data fields.

    Parameters
    ----------
    name : str
        Type name, e.g. ``"Pose"``; also the zenoh encoding schema ``"<name>/<version>"``.
    version : int
        Bumped on any change of the fields; decode accepts exactly this version.
    fields : tuple of Field
        Data fields, in wire order.
    max_bytes : int
        Largest accepted encoded payload, bytes.
    doc : str
        Meaning of the message.
    """

    name: str
    version: int
    fields: tuple[Field, ...]
    max_bytes: int = DEFAULT_MAX_BYTES
    doc: str = ""
    by_name: Mapping[str, Field] = dc_field(init=False, repr=False, compare=False)
    dim_fields: tuple[str, ...] = dc_field(init=False, repr=False, compare=False)
    _plans: dict = dc_field(init=False, repr=False, compare=False)  # compiled checkers, a cache

    def __post_init__(self):
        names = [f.name for f in self.fields]
        if len(set(names)) != len(names):
            raise ValueError(f"schema {self.name}: duplicate field names")
        if set(names) & set(HEADER):
            raise ValueError(f"schema {self.name}: field names {HEADER} are reserved")
        object.__setattr__(self, "by_name", MappingProxyType({f.name: f for f in self.fields}))
        symbols = {d for f in self.fields for d in (f.shape or ()) if isinstance(d, str)}
        object.__setattr__(self, "dim_fields", tuple(
            f.name for f in self.fields if f.kind == "int" and f.name in symbols))
        object.__setattr__(self, "_plans", {})  # per-field checkers, built on first use

    @property
    def encoding(self) -> str:
        """Zenoh encoding schema string, ``"<name>/<version>"``."""
        return f"{self.name}/{self.version}"


def F(name: str, kind: str, *shape: int | str, **kw: Any) -> Field:
    """Shorthand for :class:`Field`: ``F("X", "array", "dof", unit="m, rad")``."""
    return Field(name, kind, tuple(shape) if shape else None, **kw)


_COUNTERS = dict(item="int", max_len=256)
_STAMP = dict(bounds=(0, 2**63 - 1), unit="ns")

POSE = Schema("Pose", 1, (
    F("X", "array", "dof", unit="m, rad", doc="end-effector pose, e.g. (x, z, theta) for PiSaRo2"),
    F("valid", "bool", doc="False when the pose could not be measured (X is then the last one)"),
    F("reason", "str", max_len=200, doc="why the pose is invalid, '' when valid"),
    F("frame_seq", "int", bounds=(0, 2**63 - 1), doc="frame counter of the camera"),
    F("frame_stamp_ns", "int", **_STAMP, doc="time the frame reached the camera process, wall ns"),
    F("detect_s", "float", bounds=(0.0, 10.0), unit="s", doc="frame to pose computation time"),
    F("latency_s", "float", bounds=(0.0, 10.0), unit="s", doc="acquisition (stamp_ns) to publish"),
), doc="Pose of the end effector measured by the camera; stamp_ns is the frame's exposure time.")

POSE_TAG = Schema("PoseTag", 1, (
    F("cMo", "array", 4, 4, unit="m", doc="homogeneous transform of the tag frame in the camera frame"),
    F("o", "array", 2, doc="normalized image coordinates (x_o, y_o) of the tag centre (zake2020 II-B)"),
    F("valid", "bool"),
    F("reason", "str", max_len=200, required=False),
    F("tag_id", "int", required=False, bounds=(0, 65535)),
    F("latency_s", "float", required=False, bounds=(0.0, 10.0), unit="s"),
), doc="Eye-in-hand AprilTag pose for 2.5D visual servoing (ACROBOT).")

IMU_RAW = Schema("ImuRaw", 1, (
    F("accel_mps2", "array", 3, unit="m/s^2", doc="specific force in the IMU frame"),
    F("gyro_radps", "array", 3, unit="rad/s", doc="angular rate in the IMU frame"),
    F("temp_C", "float", bounds=(-60.0, 150.0), unit="degC", doc="die temperature"),
), doc="MPU-9150 sample converted to SI by the driver.")

VELOCITY_FLAGS = MappingProxyType({"stale": 1, "saturated": 2, "bias_estimating": 4, "integrator_reset": 8,
                                   "bus_error": 16, "bias_step": 32, "not_initialised": 64})
"""Bits of :data:`VELOCITY`'s ``flags``."""

VELOCITY = Schema("Velocity", 1, (
    F("Xdot", "array", "dof", unit="m/s, rad/s", doc="end-effector velocity estimate"),
    F("flags", "int", bounds=(0, 2**31 - 1), doc="bit set of VELOCITY_FLAGS"),
), doc="Velocity estimate from the IMU (begey2019 section V).")

WINCH_GOAL = Schema("WinchGoal", 1, (
    F("l2", "array", "n", bounds=(0.0, 100.0), unit="m", doc="goal cable lengths at the winches"),
    F("mode", "str", choices=("position", "hold", "torque_off"), doc="how the winch service applies it"),
    F("source_ns", "int", required=False, **_STAMP,
      doc="stamp_ns of the measurement the goal was computed from (the pose's frame exposure), absent when "
          "the law used none"),
), doc="Cable length goal from control to the winch service.")

WINCH_STATE = Schema("WinchState", 1, (
    F("position_m", "array", "n", unit="m", doc="present cable lengths l2"),
    F("velocity_mps", "array", "n", unit="m/s"),
    F("current_A", "array", "n", unit="A"),
    F("error_bits", "list", item="int", max_len=32, doc="Hardware Error Status byte of each motor"),
    F("torque", "bool", doc="torque enabled on all motors"),
    F("goal_stamp_ns", "int", required=False, **_STAMP,
      doc="stamp_ns of the WinchGoal written on the bus in this cycle (absent while holding)"),
    F("written_ns", "int", required=False, **_STAMP, doc="wall time the first write of goal_stamp_ns's goal completed"),
    F("goal_source_ns", "int", required=False, **_STAMP,
      doc="source_ns of that goal: written_ns - goal_source_ns is the measurement -> bus latency"),
    F("goal_m", "array", "n", required=False, unit="m",
      doc="the Goal Position the motors were last sent, as cable lengths: what the winches hold (torque on)"),
), doc="Present state of the winches read from the Dynamixel bus.")

CONTROL_STATUS = Schema("ControlStatus", 1, (
    F("mode", "str", max_len=32, doc="active law: dvs, kvs, ikc, teleop, hold, idle, ..."),
    F("armed", "bool"),
    F("hold_cause", "str", max_len=200, doc="why control holds, '' when it does not"),
    F("tensions", "array", "n", unit="N", doc="commanded cable tensions"),
    F("tensions_est", "array", "n", required=False, unit="N",
      doc="tensions estimated from the cables' elongation (measured pose, winch encoders); < 0: slack"),
    F("clamps", "int", bounds=(0, 2**63 - 1), doc="commands clamped since start"),
    F("overruns", "int", bounds=(0, 2**63 - 1), doc="loop deadlines missed since start"),
    F("period_s", "float", bounds=(0.0, 10.0), unit="s", doc="nominal loop period"),
    F("step_s", "float", bounds=(0.0, 10.0), unit="s", doc="duration of the last step"),
    F("lateness_s", "float", bounds=(-10.0, 10.0), unit="s", doc="wake-up lateness of the last step"),
    F("counters", "map", **_COUNTERS),
    F("X_ref", "array", "dof", required=False, unit="m, rad", doc="reference pose of the running trajectory"),
    F("traj_t0_ns", "int", required=False, **_STAMP,
      doc="wall time of the trajectory clock's origin (pauses included): X_ref(t) = traj(t - t0)"),
    F("traj", "map", item="scalar", required=False, max_len=32,
      doc="trajectory parameters (kind, side_m, speed_mps, start_s, center_*)"),
), doc="Control loop status, published at a low rate.")

MODE_ACTIONS = ("start", "pause", "resume", "stop", "arm", "disarm", "hold")

MODE_COMMAND = Schema("ModeCommand", 1, (
    F("mode", "str", max_len=32, doc="law to run ('' keeps the current one)"),
    F("action", "str", choices=MODE_ACTIONS),
    F("args", "map", item="scalar", max_len=64, doc="law parameters, e.g. trajectory name"),
), doc="Operator command to the control service.")

TELEOP_COMMAND = Schema("TeleopCommand", 1, (
    F("vel", "array", "dof", bounds=(-10.0, 10.0), unit="m/s, rad/s",
      doc="velocity command (the key \"v\" is the header's schema version)"),
    F("buttons", "list", item="str", max_len=32, doc="names of the buttons held down"),
    F("deadman", "bool", required=False, doc="dead-man switch held"),
), doc="Velocity command from the joystick.")

ESTOP = Schema("EStop", 1, (
    F("source", "str", max_len=64, doc="service or operator that raised it"),
    F("reason", "str", max_len=200),
    F("engaged", "bool", required=False, doc="False to release; absent means engaged"),
), doc="Emergency stop: every actuator service holds or turns torque off.")

TRUTH = Schema("Truth", 1, (
    F("X", "array", "dof", unit="m, rad"),
    F("Xdot", "array", "dof", unit="m/s, rad/s"),
    F("tensions", "array", "n", unit="N"),
    F("l1", "array", "n", unit="m", doc="motor-side (rigid) cable lengths"),
    F("l2", "array", "n", unit="m", doc="cable lengths at the attachment points (flexible)"),
    F("sim_time_s", "float", required=False, unit="s"),
), doc="Simulator ground truth, for tests and plots only; no service reads it.")

DEVICES = Schema("Devices", 1, (
    F("devices", "map", item="str", max_len=32, doc="device name -> path or shm name"),
), doc="Where the simulator's emulated devices are, e.g. {'dynamixel': '/dev/pts/5'}.")

FRAME = Schema("Frame", 1, (
    F("frame_seq", "int", bounds=(0, 2**63 - 1)),
    F("width", "int", bounds=(1, 16384), unit="px"),
    F("height", "int", bounds=(1, 16384), unit="px"),
    F("pixel_format", "str", choices=("mono8", "bgr8")),
    F("shm_name", "str", required=False, max_len=200, doc="shared-memory block holding the frame"),
    F("image", "bytes", "height", "width", required=False, dtype="uint8", max_len=16 * 2**20,
      doc="mono8 pixels, when sent inline"),
), max_bytes=16 * 2**20 + 4096, doc="Frame notification from the simulated camera.")

SERVICE_STATES = ("starting", "running", "degraded", "holding", "stopping", "failed")

SERVICE_STATUS = Schema("ServiceStatus", 1, (
    F("service", "str", max_len=64),
    F("state", "str", choices=SERVICE_STATES),
    F("counters", "map", **_COUNTERS),
    F("rejected", "int", bounds=(0, 2**63 - 1), doc="messages rejected by decode since start"),
), doc="Health of one service, published at about 1 Hz.")

SCHEMAS: Mapping[str, Schema] = MappingProxyType({s.name: s for s in (
    POSE, POSE_TAG, IMU_RAW, VELOCITY, WINCH_GOAL, WINCH_STATE, CONTROL_STATUS, MODE_COMMAND,
    TELEOP_COMMAND, ESTOP, TRUTH, DEVICES, FRAME, SERVICE_STATUS)})
"""Every schema, by name."""

# --------------------------------------------------------------------------------------------------
# Key expressions
# --------------------------------------------------------------------------------------------------

ROOT = "cdpr"


@dataclass(frozen=True, slots=True)
class Topic:
    """A topic: ``cdpr/<robot>/<service>/<name>`` carrying ``schema``."""

    service: str
    name: str
    schema: Schema


TOPICS: Mapping[str, Topic] = MappingProxyType({
    "pose": Topic("camera", "pose", POSE),
    "pose_tag": Topic("camera", "pose_tag", POSE_TAG),
    "imu_raw": Topic("imu", "raw", IMU_RAW),
    "imu_velocity": Topic("imu", "velocity", VELOCITY),
    "winch_goal": Topic("control", "winch_goal", WINCH_GOAL),
    "winch_state": Topic("winch", "state", WINCH_STATE),
    "control_status": Topic("control", "status", CONTROL_STATUS),
    "mode_cmd": Topic("control", "cmd", MODE_COMMAND),
    "teleop_cmd": Topic("teleop", "cmd", TELEOP_COMMAND),
    "sim_truth": Topic("sim", "truth", TRUTH),
    "sim_devices": Topic("sim", "devices", DEVICES),
    "sim_frame": Topic("sim", "frame", FRAME),
})
"""Topic name -> service, key segment and schema. Keys are built with :func:`key`."""

_NAME = re.compile(r"[a-z0-9][a-z0-9_\-]*\Z")


def _check_name(what: str, name: str) -> str:
    if not isinstance(name, str) or not _NAME.match(name):
        raise ConfigError("<key expression>", what, f"a name of [a-z0-9_-] (got {name!r})")
    return name


def key(robot: str, topic: str) -> str:
    """Key expression of a topic of :data:`TOPICS`: ``cdpr/<robot>/<service>/<name>``."""
    try:
        t = TOPICS[topic]
    except KeyError:
        raise ConfigError("<key expression>", "topic", f"one of {sorted(TOPICS)}") from None
    return f"{ROOT}/{_check_name('robot', robot)}/{t.service}/{t.name}"


def schema_of(topic: str) -> Schema:
    """Schema carried by a topic of :data:`TOPICS`."""
    return TOPICS[topic].schema


def pose(robot: str) -> str:
    """``cdpr/<robot>/camera/pose`` (:data:`POSE`); the camera also answers get() on it."""
    return key(robot, "pose")


def pose_tag(robot: str) -> str:
    """``cdpr/<robot>/camera/pose_tag`` (:data:`POSE_TAG`)."""
    return key(robot, "pose_tag")


def imu_raw(robot: str) -> str:
    """``cdpr/<robot>/imu/raw`` (:data:`IMU_RAW`)."""
    return key(robot, "imu_raw")


def imu_velocity(robot: str) -> str:
    """``cdpr/<robot>/imu/velocity`` (:data:`VELOCITY`)."""
    return key(robot, "imu_velocity")


def winch_goal(robot: str) -> str:
    """``cdpr/<robot>/control/winch_goal`` (:data:`WINCH_GOAL`)."""
    return key(robot, "winch_goal")


def winch_state(robot: str) -> str:
    """``cdpr/<robot>/winch/state`` (:data:`WINCH_STATE`)."""
    return key(robot, "winch_state")


def control_status(robot: str) -> str:
    """``cdpr/<robot>/control/status`` (:data:`CONTROL_STATUS`)."""
    return key(robot, "control_status")


def mode_cmd(robot: str) -> str:
    """``cdpr/<robot>/control/cmd`` (:data:`MODE_COMMAND`)."""
    return key(robot, "mode_cmd")


def teleop_cmd(robot: str) -> str:
    """``cdpr/<robot>/teleop/cmd`` (:data:`TELEOP_COMMAND`)."""
    return key(robot, "teleop_cmd")


def sim_truth(robot: str) -> str:
    """``cdpr/<robot>/sim/truth`` (:data:`TRUTH`)."""
    return key(robot, "sim_truth")


def sim_devices(robot: str) -> str:
    """``cdpr/<robot>/sim/devices`` (:data:`DEVICES`)."""
    return key(robot, "sim_devices")


def sim_frame(robot: str) -> str:
    """``cdpr/<robot>/sim/frame`` (:data:`FRAME`)."""
    return key(robot, "sim_frame")


def estop(robot: str) -> str:
    """``cdpr/<robot>/estop`` (:data:`ESTOP`): any service may raise it."""
    return f"{ROOT}/{_check_name('robot', robot)}/estop"


def status(robot: str, service: str) -> str:
    """``cdpr/<robot>/<service>/health`` (:data:`SERVICE_STATUS`): every service's own status."""
    return f"{ROOT}/{_check_name('robot', robot)}/{_check_name('service', service)}/health"


def all_status(robot: str) -> str:
    """``cdpr/<robot>/*/health``: every service's status."""
    return f"{ROOT}/{_check_name('robot', robot)}/*/health"


def alive(robot: str, service: str) -> str:
    """``cdpr/<robot>/alive/<service>``: liveliness token of a service."""
    return f"{ROOT}/{_check_name('robot', robot)}/alive/{_check_name('service', service)}"


def alive_all(robot: str) -> str:
    """``cdpr/<robot>/alive/*``: every liveliness token of a robot."""
    return f"{ROOT}/{_check_name('robot', robot)}/alive/*"


def everything(robot: str) -> str:
    """``cdpr/<robot>/**``: every key of a robot (recorder, monitor)."""
    return f"{ROOT}/{_check_name('robot', robot)}/**"


def parse_alive(key_expr: str) -> tuple[str, str]:
    """``(robot, service)`` of a liveliness key ``cdpr/<robot>/alive/<service>``."""
    parts = str(key_expr).split("/")
    if len(parts) != 4 or parts[0] != ROOT or parts[2] != "alive":
        raise MessageError(f"not a liveliness key: {key_expr!r}")
    return parts[1], parts[3]


# --------------------------------------------------------------------------------------------------
# Sequence numbers
# --------------------------------------------------------------------------------------------------


class Sequencer:
    """Sequence numbers of one publisher: 0, 1, 2, ...

    Parameters
    ----------
    start : int
        First number returned.
    """

    __slots__ = ("_next",)

    def __init__(self, start: int = 0):
        self._next = int(start)

    def __call__(self) -> int:
        """Return the next number."""
        n = self._next
        self._next = n + 1
        return n

    next = __call__

    @property
    def count(self) -> int:
        """The number the next call returns."""
        return self._next


# --------------------------------------------------------------------------------------------------
# Decoded messages
# --------------------------------------------------------------------------------------------------


class Message(Mapping):
    """A decoded, validated, read-only message.

    Fields read as attributes (``msg.X``) or items (``msg["X"]``); the header reads as ``msg.v``,
    ``msg.seq``, ``msg.stamp_ns``; ``msg.schema`` is the :class:`Schema`. Arrays are numpy arrays
    with ``writeable=False``; absent optional fields are None.
    """

    __slots__ = ("schema", "_d")

    def __init__(self, schema: Schema, data: dict[str, Any]):
        object.__setattr__(self, "schema", schema)
        object.__setattr__(self, "_d", data)

    def __getattr__(self, name: str) -> Any:
        try:
            return self._d[name]
        except KeyError:
            raise AttributeError(f"{self.schema.name} has no field {name!r}") from None

    def __setattr__(self, name: str, value: Any):
        raise AttributeError(f"{self.schema.name} message is read-only")

    def __delattr__(self, name: str):
        raise AttributeError(f"{self.schema.name} message is read-only")

    def __getitem__(self, name: str) -> Any:
        return self._d[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._d)

    def __len__(self) -> int:
        return len(self._d)

    def __repr__(self) -> str:
        body = ", ".join(f"{k}={v!r}" for k, v in self._d.items())
        return f"{self.schema.name}({body})"

    def to_dict(self) -> dict[str, Any]:
        """A plain, mutable copy of the fields (header included)."""
        return dict(self._d)

    def __reduce__(self):
        """Pickle by schema name (schemas of :data:`SCHEMAS`), e.g. for multiprocessing queues."""
        plain = {k: dict(v) if type(v) is MappingProxyType else v for k, v in self._d.items()}
        return (_rebuild, (self.schema.name, plain))


def _rebuild(name: str, data: dict[str, Any]) -> Message:
    schema = SCHEMAS[name]
    return Message(schema, {k: MappingProxyType(v) if type(v) is dict else v for k, v in data.items()})


# --------------------------------------------------------------------------------------------------
# Encode
# --------------------------------------------------------------------------------------------------

_isfinite = math.isfinite
_SMALL = 64  # arrays up to this many elements are checked element-wise in Python (faster than numpy)


def _fail(schema: Schema, name: str, what: str) -> MessageError:
    return MessageError(f"{schema.name}.{name}: {what}")


def _bind(schema: Schema, f: Field, shape: tuple[int, ...], dims: dict[str, int]):
    """Check an actual shape against the field's, binding symbolic dimensions in ``dims``."""
    spec = f.shape
    if len(shape) != len(spec):
        raise _fail(schema, f.name, f"expected {len(spec)}-d shape {spec}, got shape {shape}")
    for want, got in zip(spec, shape):
        if isinstance(want, str):
            bound = dims.setdefault(want, got)
            if bound != got:
                raise _fail(schema, f.name, f"dimension {want!r} is {got} here, {bound} elsewhere")
        elif want != got:
            raise _fail(schema, f.name, f"expected shape {spec}, got {shape}")


def _check_number(schema: Schema, f: Field, x: Any) -> Any:
    t = type(x)
    if f.kind == "float":
        if t is not float:
            if t is bool or not isinstance(x, (int, float, np.integer, np.floating)):
                raise _fail(schema, f.name, f"expected float, got {t.__name__}")
            x = float(x)
        if f.finite and not _isfinite(x):
            raise _fail(schema, f.name, f"non-finite value {x}")
    else:
        if t is not int:
            if t is bool or not isinstance(x, (int, np.integer)):
                raise _fail(schema, f.name, f"expected int, got {t.__name__}")
            x = int(x)
    b = f.bounds
    if b is not None and not (b[0] <= x <= b[1]):
        raise _fail(schema, f.name, f"{x} outside bounds [{b[0]}, {b[1]}]")
    return x


def _check_list1(schema: Schema, f: Field, lst: list, dims: dict[str, int]) -> list:
    """Fast path for a flat list of Python numbers: type, shape, finiteness and bounds checks."""
    for x in lst:
        t = type(x)
        if t is not float and t is not int:
            if t is bool or not isinstance(x, (int, float)):
                raise _fail(schema, f.name, f"expected numbers, got {t.__name__}")
    _bind(schema, f, (len(lst),), dims)
    if f.finite and not all(map(_isfinite, lst)):
        raise _fail(schema, f.name, "non-finite element (NaN or inf)")
    b = f.bounds
    if b is not None and lst and (min(lst) < b[0] or max(lst) > b[1]):
        raise _fail(schema, f.name, f"element outside bounds [{b[0]}, {b[1]}]")
    return lst


def _check_array(schema: Schema, f: Field, value: Any, dims: dict[str, int], decoding: bool) -> Any:
    """Validate an array value (list or ndarray).

    Returns a read-only float64 ndarray when decoding, a (nested) list of floats when encoding.
    """
    if len(f.shape) == 1:
        if type(value) is np.ndarray and value.ndim == 1 and value.dtype.kind in "fiu":
            value = value.tolist()
        if type(value) is list or type(value) is tuple:
            if len(value) <= _SMALL and (not value or type(value[0]) is not list):
                lst = _check_list1(schema, f, list(value), dims)
                if not decoding:
                    return [float(x) for x in lst] if int in map(type, lst) else lst
                a = np.array(lst, dtype=np.float64)
                a.flags.writeable = False
                return a
    try:
        a = np.array(value)  # copies: the caller's data is never aliased
    except (ValueError, TypeError) as exc:
        raise _fail(schema, f.name, f"not a rectangular array ({exc})") from None
    if a.dtype != np.float64:
        if a.dtype.kind not in "fiu" and a.size:
            raise _fail(schema, f.name, f"expected numbers, got array of {a.dtype}")
        a = a.astype(np.float64)
    _bind(schema, f, a.shape, dims)
    if f.finite and not np.isfinite(a).all():
        raise _fail(schema, f.name, "non-finite element (NaN or inf)")
    b = f.bounds
    if b is not None and a.size and (a.min() < b[0] or a.max() > b[1]):
        raise _fail(schema, f.name, f"element outside bounds [{b[0]}, {b[1]}]")
    if not decoding:
        return a.tolist()
    a.flags.writeable = False
    return a


def _item_ok(item: str, x: Any) -> bool:
    t = type(x)
    if item == "scalar":
        return t in (str, bool, int) or (t is float and _isfinite(x))
    if item == "float":
        return (t is float and _isfinite(x)) or t is int
    return t is {"int": int, "str": str, "bool": bool}[item]


def _check_field(schema: Schema, f: Field, x: Any, dims: dict[str, int], decoding: bool) -> Any:
    """Validate one present value; return its wire form (encoding) or its decoded form."""
    kind = f.kind
    if kind == "float" or kind == "int":
        return _check_number(schema, f, x)
    if kind == "array":
        return _check_array(schema, f, x, dims, decoding)
    if kind == "bool":
        if type(x) is not bool:
            if isinstance(x, np.bool_) and not decoding:
                return bool(x)
            raise _fail(schema, f.name, f"expected bool, got {type(x).__name__}")
        return x
    if kind == "str":
        if type(x) is not str:
            raise _fail(schema, f.name, f"expected str, got {type(x).__name__}")
        if f.max_len is not None and len(x) > f.max_len:
            raise _fail(schema, f.name, f"longer than {f.max_len} characters")
        if f.choices is not None and x not in f.choices:
            raise _fail(schema, f.name, f"{x!r} not one of {f.choices}")
        return x
    if kind == "bytes":
        return _check_bytes(schema, f, x, dims, decoding)
    if kind == "list":
        if not isinstance(x, (list, tuple)):
            raise _fail(schema, f.name, f"expected list, got {type(x).__name__}")
        if f.max_len is not None and len(x) > f.max_len:
            raise _fail(schema, f.name, f"more than {f.max_len} items")
        if not decoding:
            x = [v.item() if isinstance(v, np.generic) else v for v in x]
        for v in x:
            if not _item_ok(f.item, v):
                raise _fail(schema, f.name, f"item {v!r} is not a finite {f.item}")
        return tuple(x) if decoding else list(x)
    # map
    if not isinstance(x, Mapping):
        raise _fail(schema, f.name, f"expected map, got {type(x).__name__}")
    if f.max_len is not None and len(x) > f.max_len:
        raise _fail(schema, f.name, f"more than {f.max_len} entries")
    out = {}
    for k, v in x.items():
        if type(k) is not str:
            raise _fail(schema, f.name, f"key {k!r} is not a str")
        if not decoding and isinstance(v, np.generic):
            v = v.item()
        if not _item_ok(f.item, v):
            raise _fail(schema, f.name, f"value of {k!r} is not a finite {f.item}")
        out[k] = v
    return MappingProxyType(out) if decoding else out


def _check_bytes(schema: Schema, f: Field, x: Any, dims: dict[str, int], decoding: bool) -> Any:
    if isinstance(x, np.ndarray) and not decoding:
        if f.dtype is not None and x.dtype != np.dtype(f.dtype):
            raise _fail(schema, f.name, f"expected dtype {f.dtype}, got {x.dtype}")
        if f.shape is not None:
            _bind(schema, f, x.shape, dims)
        x = memoryview(np.ascontiguousarray(x)).cast("B")  # packed without an extra copy
    elif not isinstance(x, (bytes, bytearray, memoryview)):
        raise _fail(schema, f.name, f"expected bytes, got {type(x).__name__}")
    if f.max_len is not None and len(x) > f.max_len:
        raise _fail(schema, f.name, f"more than {f.max_len} bytes")
    if not decoding:
        return x
    if f.dtype is None:
        return bytes(x)
    try:
        a = np.frombuffer(x, dtype=f.dtype)  # read-only view of the payload, no copy
    except ValueError as exc:
        raise _fail(schema, f.name, str(exc)) from None
    if f.shape is not None:
        try:
            shape = tuple(dims[d] if isinstance(d, str) else d for d in f.shape)
        except KeyError as exc:
            raise _fail(schema, f.name, f"dimension {exc.args[0]!r} not given by the message") from None
        if a.size != math.prod(shape):
            raise _fail(schema, f.name, f"{len(x)} bytes do not make an array of shape {shape}")
        a = a.reshape(shape)
    return a


def _bind_int_dims(schema: Schema, data: Mapping[str, Any], dims: dict[str, int]):
    """Bind symbolic dimensions named like int fields (e.g. ``"width"``) to those fields' values."""
    for name in schema.dim_fields:
        v = data.get(name)
        if v is not None:
            if type(v) is not int:
                raise _fail(schema, name, f"expected int, got {type(v).__name__}")
            bound = dims.setdefault(name, v)
            if bound != v:
                raise _fail(schema, name, f"is {v}, expected {bound}")


def _checker(schema: Schema, f: Field, decoding: bool):
    """A specialised ``check(x, dims) -> value`` for one field (the generic path as a fallback)."""
    name, kind, b = f.name, f.kind, f.bounds
    if kind == "float" and b is not None and f.finite:
        lo, hi = b

        def check(x, dims):
            if type(x) is float and lo <= x <= hi:  # NaN fails the comparison
                return x
            return _check_number(schema, f, x)
        return check
    if kind == "int" and b is not None:
        lo, hi = b

        def check(x, dims):
            if type(x) is int and lo <= x <= hi:
                return x
            return _check_number(schema, f, x)
        return check
    if kind == "bool":
        def check(x, dims):
            if type(x) is bool:
                return x
            return _check_field(schema, f, x, dims, decoding)
        return check
    if kind == "str" and f.choices is None and f.max_len is not None:
        n = f.max_len

        def check(x, dims):
            if type(x) is str and len(x) <= n:
                return x
            return _check_field(schema, f, x, dims, decoding)
        return check
    if kind == "array" and len(f.shape) == 1 and b is None and f.finite:
        want = f.shape[0]
        symbolic = isinstance(want, str)
        to_array, float64, isfinite = np.array, np.float64, _isfinite

        def check(x, dims):
            if type(x) is np.ndarray and x.ndim == 1 and x.dtype == float64:
                x = x.tolist()
            if type(x) is list and x and type(x[0]) is float and len(x) <= _SMALL:
                for v in x:
                    if type(v) is not float or not isfinite(v):
                        break
                else:
                    n = len(x)
                    if symbolic:
                        if dims.setdefault(want, n) != n:
                            return _check_field(schema, f, x, dims, decoding)  # raises
                    elif n != want:
                        return _check_field(schema, f, x, dims, decoding)  # raises
                    if not decoding:
                        return x
                    a = to_array(x, dtype=float64)
                    a.flags.writeable = False
                    return a
            return _check_field(schema, f, x, dims, decoding)
        return check

    def check(x, dims):
        return _check_field(schema, f, x, dims, decoding)
    return check


def _plan(schema: Schema, decoding: bool) -> tuple:
    """``((name, required, check), ...)`` of a schema, built once and kept on the schema."""
    plan = schema._plans.get(decoding)
    if plan is None:
        plan = tuple((f.name, f.required, _checker(schema, f, decoding)) for f in schema.fields)
        schema._plans[decoding] = plan
    return plan


_MAX_INT = 2**63 - 1


def encode(schema: Schema, *, seq: int, stamp_ns: int, dims: Mapping[str, int] | None = None,
           **fields: Any) -> bytes:
    """Validate fields and pack them into a msgpack payload.

    Parameters
    ----------
    schema : Schema
        Message type.
    seq : int
        Sequence number (>= 0), see :class:`Sequencer`.
    stamp_ns : int
        Acquisition time, wall-clock ns.
    dims : mapping, optional
        Expected symbolic dimensions, e.g. ``{"n": 3, "dof": 3}``.
    **fields
        The data fields; arrays as numpy arrays or sequences, optional fields may be omitted or None.

    Returns
    -------
    bytes
        The msgpack map ``{"v", "seq", "stamp_ns", <fields>}``.

    Raises
    ------
    MessageError
        A field is missing, unknown, of the wrong type or shape, non-finite, out of bounds, or the
        payload exceeds ``schema.max_bytes``.
    """
    if type(seq) is not int or not 0 <= seq <= _MAX_INT:
        seq = _check_number(schema, _SEQ, seq)
    if type(stamp_ns) is not int or not 0 <= stamp_ns <= _MAX_INT:
        stamp_ns = _check_number(schema, _STAMP_F, stamp_ns)
    out: dict[str, Any] = {"v": schema.version, "seq": seq, "stamp_ns": stamp_ns}
    d = dict(dims) if dims else {}
    if schema.dim_fields:
        _bind_int_dims(schema, fields, d)
    get = fields.get
    n_known = 0
    for name, required, check in _plan(schema, False):
        x = get(name)
        if x is None:
            if required:
                raise _fail(schema, name, "missing required field")
            n_known += name in fields
            continue
        n_known += 1
        out[name] = check(x, d)
    if n_known != len(fields):
        for name in fields:
            if name not in schema.by_name:
                raise _fail(schema, name, "unknown field")
    payload = msgpack.packb(out, use_bin_type=True)
    if len(payload) > schema.max_bytes:
        raise _fail(schema, "<payload>", f"{len(payload)} bytes exceed {schema.max_bytes}")
    return payload


_SEQ = Field("seq", "int", bounds=(0, 2**63 - 1))
_STAMP_F = Field("stamp_ns", "int", bounds=(0, 2**63 - 1))


# --------------------------------------------------------------------------------------------------
# Decode
# --------------------------------------------------------------------------------------------------


def decode(schema: Schema, payload: bytes | bytearray | memoryview,
           dims: Mapping[str, int] | None = None) -> Message:
    """Parse and validate a payload.

    Parameters
    ----------
    schema : Schema
        Expected message type.
    payload : bytes-like
        The msgpack payload (e.g. ``sample.payload.to_bytes()``).
    dims : mapping, optional
        Expected symbolic dimensions, e.g. ``{"n": 3}``: a message with another size is rejected.

    Returns
    -------
    Message
        Read-only message with header and fields.

    Raises
    ------
    MessageError
        Payload too big, not msgpack, not a map, wrong version, missing/unknown field, wrong type,
        shape or size, non-finite value, out of bounds. The text names the schema and the field.
    """
    if len(payload) > schema.max_bytes:
        raise _fail(schema, "<payload>", f"{len(payload)} bytes exceed {schema.max_bytes}")
    try:
        raw = msgpack.unpackb(payload, raw=False, use_list=True, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types (ValueError, ExtraData, ...)
        raise _fail(schema, "<payload>", f"malformed msgpack ({type(exc).__name__}: {exc})") from None
    if type(raw) is not dict:
        raise _fail(schema, "<payload>", f"expected a map, got {type(raw).__name__}")
    v = raw.get("v")
    if v != schema.version or type(v) is not int:
        raise _fail(schema, "v", f"version {v!r}, expected {schema.version}")
    seq = raw.get("seq")
    stamp_ns = raw.get("stamp_ns")
    if type(seq) is not int or not 0 <= seq <= _MAX_INT:
        if seq is None:
            raise _fail(schema, "seq", "missing required field")
        _check_number(schema, _SEQ, seq)
    if type(stamp_ns) is not int or not 0 <= stamp_ns <= _MAX_INT:
        if stamp_ns is None:
            raise _fail(schema, "stamp_ns", "missing required field")
        _check_number(schema, _STAMP_F, stamp_ns)
    by_name = schema.by_name
    d = dict(dims) if dims else {}
    data: dict[str, Any] = {"v": v, "seq": seq, "stamp_ns": stamp_ns}
    if schema.dim_fields:
        _bind_int_dims(schema, raw, d)
    n_known = 3
    get = raw.get
    for name, required, check in _plan(schema, True):
        x = get(name)
        if x is None:
            if required:
                raise _fail(schema, name, "missing required field")
            data[name] = None
            if name in raw:
                n_known += 1
            continue
        n_known += 1
        data[name] = check(x, d)
    if n_known != len(raw):
        for name in raw:
            if name not in by_name and name not in HEADER:
                raise _fail(schema, str(name), "unknown field")
    return Message(schema, data)


def describe(schema: Schema) -> str:
    """A human-readable table of a schema's fields (for docs and the monitor's ``--schema``)."""
    lines = [f"{schema.name} v{schema.version}: {schema.doc}"]
    for f in schema.fields:
        shape = f"[{', '.join(map(str, f.shape))}]" if f.shape else ""
        opt = "" if f.required else " (optional)"
        unit = f" [{f.unit}]" if f.unit else ""
        lines.append(f"  {f.name}: {f.kind}{shape}{unit}{opt}  {f.doc}".rstrip())
    return "\n".join(lines)


__all__ = [
    "Field", "Schema", "Topic", "Message", "Sequencer", "encode", "decode", "describe", "key",
    "schema_of", "TOPICS", "SCHEMAS", "POSE", "POSE_TAG", "IMU_RAW", "VELOCITY", "VELOCITY_FLAGS",
    "WINCH_GOAL", "WINCH_STATE", "CONTROL_STATUS", "MODE_COMMAND", "MODE_ACTIONS", "TELEOP_COMMAND",
    "ESTOP", "TRUTH", "DEVICES", "FRAME", "SERVICE_STATUS", "SERVICE_STATES", "pose", "pose_tag",
    "imu_raw", "imu_velocity", "winch_goal", "winch_state", "control_status", "mode_cmd",
    "teleop_cmd", "sim_truth", "sim_devices", "sim_frame", "estop", "status", "all_status", "alive",
    "alive_all", "everything", "parse_alive",
]
