"""A secure deployment ([services.tls]): TLS with mutual authentication and access control by identity.

The winch and control services run as processes (the Dynamixel bus emulated in its own process) with a
private copy of configs/pisaro2.toml plus a ``[services.tls]`` table; the certificates are made in the
test's directory by :mod:`services.certs` (a CA, one certificate per identity, plus a ``mallory``
certificate from the same CA whose CN has no rights and a ``control`` certificate from another CA).
From the test process:

(1) sessions without a client certificate, with a certificate of another CA, or over plain TCP get no
    link: of N winch goals, N "arm" commands and N e-stops none has any effect, and they receive nothing;
(2) valid certificates with the wrong identity (monitor, camera, mallory) put N winch goals each: 0 applied,
    the winches do not move; the same procedure as "control" is applied (authorised traffic flows);
(3) mode commands only from operators (camera, mallory: 0 of N arm the controller; the monitor arms it and
    starts teleoperation), teleop commands only from "teleop" (monitor, camera, mallory: the control's goals
    do not change by a single bit over N commands each; "teleop": they move);
(4) an e-stop from any authenticated peer (mallory) is honoured by both services.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from stack import messages, transport
from stack.clock import now_ns

from ..conftest import CONFIGS, ROOT
from .stackutil import private_config, terminate

pytest.importorskip("dynamixel_sdk")
pytest.importorskip("zenoh")

from services import certs  # noqa: E402

if not certs.openssl_available():
    pytest.skip("the openssl command is needed to make the test certificates", allow_module_level=True)

ACL = CONFIGS / "zenoh" / "secure" / "acl.json5"
IDENTITIES = ("winch", "control", "teleop", "monitor", "camera", "mallory")
N = 40                  # messages per trial
WAIT_S = 30.0
M_PER_TICK = 0.03 * 2 * np.pi / 4096


def until(latest, pred, timeout_s: float = WAIT_S) -> bool:
    """Wait until ``latest`` holds a message for which ``pred(msg)`` is true."""
    return latest.wait_until(lambda: latest.get() is not None and bool(pred(latest.get())), timeout_s)


class Secure:
    """The running services and the test's sessions, one per identity."""

    def __init__(self, robot, procs, logs, sessions, emulator):
        self.robot, self.procs, self.logs, self.sessions, self.emulator = robot, procs, logs, sessions, emulator
        name, dims = robot.name, {"n": robot.n_cables}
        mon = sessions["monitor"]
        self.state = transport.Latest(mon, messages.winch_state(name), messages.WINCH_STATE, dims=dims)
        self.winch_status = transport.Latest(mon, messages.status(name, "winch"), messages.SERVICE_STATUS)
        self.control_status = transport.Latest(mon, messages.control_status(name), messages.CONTROL_STATUS,
                                               dims=dims, on_message=self._on_control_status)
        self.goals_seen: list[np.ndarray] = []
        self.goal_sub = transport.Latest(mon, messages.winch_goal(name), messages.WINCH_GOAL, dims=dims,
                                         on_message=lambda rec: self.goals_seen.append(np.array(rec.msg.l2)))
        self.armed_seen = 0
        self.closing: list = [self.state, self.winch_status, self.control_status, self.goal_sub]

    def _on_control_status(self, rec):
        self.armed_seen += bool(rec.msg.armed)

    def publisher(self, who, key, schema, session=None):
        """A publisher on the session of identity ``who`` (closed with the fixture), or on ``session``."""
        dims = {"n": self.robot.n_cables, "dof": self.robot.dof}
        pub = transport.Publisher(session or self.sessions[who], key, schema, dims=dims, drop=False)
        if session is None:
            self.closing.append(pub)
        return pub

    def winch_counter(self, name: str, after_ns: int | None = None) -> int:
        """A winch status counter, from a status published after ``after_ns`` (wall clock) if given."""
        if after_ns is not None:
            ok = until(self.winch_status, lambda m: m.stamp_ns > after_ns)
            assert ok, self.log("winch")
        return int(self.winch_status.get().counters.get(name, 0))

    def position(self) -> np.ndarray:
        msg = self.state.wait_new(WAIT_S)
        assert msg is not None, self.log("winch")
        return np.array(msg.position_m)

    def paced(self, n: int, send) -> None:
        """``send(k)`` n times, once per new winch state (200 Hz): every message is fresh when it lands."""
        for k in range(n):
            assert self.state.wait_new(WAIT_S) is not None, self.log("winch")
            send(k)

    def log(self, name: str) -> str:
        p = self.logs[name]
        return p.read_text()[-3000:] if p.exists() else ""

    def close(self):
        for x in reversed(self.closing):
            x.close()


def _start(name, cfg, log, env):
    return subprocess.Popen([sys.executable, "-m", f"services.{name}", "--config", str(cfg), "--sim"],
                            cwd=str(ROOT), env=env, stdout=log, stderr=subprocess.STDOUT)


@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    from contextlib import ExitStack

    from services.common import zenoh_config_for
    from sim.dynamixel.server import BusServerProcess
    from stack import robot as robot_mod

    tmp = tmp_path_factory.mktemp("secure")
    certs_dir = tmp / "certs"
    certs.make_certs(certs_dir, IDENTITIES)
    certs.make_ca(tmp / "other-ca")
    certs.make_identity(tmp / "other-ca", "control")            # a forged "control" from another CA
    cfg = private_config(tmp)
    cfg.write_text(cfg.read_text() + f'\n[services.tls]\ncerts_dir = "{certs_dir}"\nacl = "{ACL}"\n')
    run_dir = tmp / "run"
    run_dir.mkdir(exist_ok=True)
    robot = robot_mod.load(cfg)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    logs = {n: tmp / f"{n}.log" for n in ("winch", "control")}
    procs = {}
    with ExitStack() as stack:
        emulator = stack.enter_context(BusServerProcess([1, 2, 3], 1_000_000, link=str(run_dir / "dynamixel"),
                                                        seed=3))
        sessions = {who: stack.enter_context(transport.open_session(zenoh_config_for(robot, who, listen=False)))
                    for who in ("monitor", "control", "teleop", "camera", "mallory")}
        s = Secure(robot, procs, logs, sessions, emulator)
        s.certs_dir, s.other_ca = certs_dir, tmp / "other-ca"
        try:
            for name in ("winch", "control"):
                procs[name] = _start(name, cfg, stack.enter_context(open(logs[name], "w")), env)
            assert until(s.winch_status, lambda m: m.state == "running"), s.log("winch")
            assert s.control_status.wait_new(WAIT_S) is not None, s.log("control")
            yield s
        finally:
            terminate(*procs.values())
            s.close()


@pytest.fixture(scope="module")
def secure_config(tmp_path_factory):
    """(plain config, secure config, certs dir): the same private copy of pisaro2.toml without and with
    [services.tls]; certificates for control and monitor only."""
    tmp = tmp_path_factory.mktemp("plan")
    plain = private_config(tmp)
    certs.make_certs(tmp / "certs", ("control", "monitor"))
    secure = tmp / "secure.toml"
    secure.write_text(plain.read_text() + f'\n[services.tls]\ncerts_dir = "certs"\nacl = "{ACL}"\n')
    return plain, secure, tmp / "certs"


def _json(cfg) -> dict:
    import json
    return json.loads(str(cfg))


def test_plan_without_tls_is_unchanged_and_with_tls_is_tls_only(secure_config):
    from services.common import zenoh_config_for
    from stack import robot as robot_mod

    plain, secure, certs_dir = secure_config
    p = _json(zenoh_config_for(robot_mod.load(plain), "control"))
    assert all(e.startswith("tcp/") for e in p["listen"]["endpoints"] + p["connect"]["endpoints"])
    assert p["access_control"]["enabled"] is False and p["transport"]["link"]["tls"]["enable_mtls"] is None
    s = _json(zenoh_config_for(robot_mod.load(secure), "control"))
    assert [e.replace("tls/", "tcp/", 1) for e in s["listen"]["endpoints"]] == p["listen"]["endpoints"]
    assert [e.replace("tls/", "tcp/", 1) for e in s["connect"]["endpoints"]] == p["connect"]["endpoints"]
    tls = s["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    assert tls["listen_certificate"] == tls["connect_certificate"] == str(certs_dir.resolve() / "control.pem")
    assert tls["root_ca_certificate"] == str(certs_dir.resolve() / "ca.pem")
    assert s["transport"]["link"]["protocols"] == ["tls"]
    assert s["access_control"]["enabled"] is True and s["access_control"]["default_permission"] == "deny"


def test_missing_identity_or_plain_protocol_is_a_config_error(secure_config, tmp_path):
    from services.common import zenoh_config_for
    from stack import robot as robot_mod
    from stack.errors import ConfigError

    _, secure, _ = secure_config
    with pytest.raises(ConfigError, match=r"winch\.pem"):
        zenoh_config_for(robot_mod.load(secure), "winch")
    with pytest.raises(ConfigError, match="tcp/ or tls/"):
        certs.secure_endpoint("udp/127.0.0.1:7447")


def _outsider(secure, kind: str):
    """A session that is not part of the deployment: no client certificate, another CA's, or plain TCP."""
    eps = dict(secure.robot.config["services"]["endpoints"])
    targets = [eps["winch"], eps["control"]]
    tls = {"transport/link/tls/root_ca_certificate": str(secure.certs_dir / "ca.pem")}
    if kind == "tcp":
        return transport.make_config(None, mode="peer", connect=targets)
    connect = [certs.secure_endpoint(e) for e in targets]
    if kind == "other-ca":
        d = secure.other_ca
        for end in ("listen", "connect"):
            tls[f"transport/link/tls/{end}_certificate"] = str(d / "control.pem")
            tls[f"transport/link/tls/{end}_private_key"] = str(d / "control.key")
        tls["transport/link/tls/enable_mtls"] = True
    return transport.make_config(None, mode="peer", connect=connect, overrides=tls)


def test_sessions_without_a_deployment_certificate_get_no_link(secure):
    name = secure.robot.name
    here = secure.position()
    applied0 = secure.winch_counter("goals_applied")
    holds0 = secure.winch_counter("estop_holds")
    armed0 = secure.armed_seen
    for kind in ("no-client-cert", "other-ca", "tcp"):
        with transport.open_session(_outsider(secure, kind)) as s:
            got = []
            sub = transport.Latest(s, messages.winch_state(name), messages.WINCH_STATE,
                                   on_message=lambda rec: got.append(rec.msg.seq))
            goal = secure.publisher(kind, messages.winch_goal(name), messages.WINCH_GOAL, session=s)
            mode = secure.publisher(kind, messages.mode_cmd(name), messages.MODE_COMMAND, session=s)
            estop = secure.publisher(kind, messages.estop(name), messages.ESTOP, session=s)

            def send(k):
                goal.put(stamp_ns=now_ns(), l2=list(here + 0.001), mode="position")
                mode.put(mode="", action="arm", args={})
                estop.put(source=kind, reason="outsider", engaged=True)

            secure.paced(N, send)
            assert list(s.info.peers_zid()) == [], kind
            assert got == [], kind                 # the monitor received N winch states meanwhile
            for x in (goal, mode, estop, sub):
                x.close()
    t_end = now_ns()
    assert secure.winch_counter("goals_applied", after_ns=t_end) == applied0
    assert secure.winch_counter("estop_holds") == holds0
    np.testing.assert_allclose(secure.position(), here, atol=M_PER_TICK)
    assert until(secure.control_status, lambda m: m.stamp_ns > t_end)
    assert secure.armed_seen == armed0 == 0
    assert secure.control_status.get().hold_cause == "start-up"


def _goal_trial(secure, who) -> tuple[int, np.ndarray]:
    """``who`` puts N position goals 1 mm from where the winches are: (goals applied, displacement)."""
    name = secure.robot.name
    here = secure.position()
    pub = secure.publisher(who, messages.winch_goal(name), messages.WINCH_GOAL)
    applied0 = secure.winch_counter("goals_applied", after_ns=now_ns())
    target = here + np.array([0.001, -0.001, 0.001])
    secure.paced(N, lambda k: pub.put(stamp_ns=now_ns(), l2=list(target), mode="position"))
    applied = secure.winch_counter("goals_applied", after_ns=now_ns()) - applied0
    return applied, secure.position() - here


def test_only_control_may_drive_the_winches(secure):
    for who in ("monitor", "camera", "mallory"):
        applied, moved = _goal_trial(secure, who)
        assert applied == 0, f"{who}: {applied} of {N} goals applied"
        np.testing.assert_allclose(moved, 0.0, atol=M_PER_TICK)
    applied, moved = _goal_trial(secure, "control")
    assert applied > 0, secure.log("winch")       # competes with the control service's own hold goals
    np.testing.assert_allclose(moved, [0.001, -0.001, 0.001], atol=2 * M_PER_TICK)


def _wait_settled(secure, k: int = 10) -> np.ndarray:
    """The control's goal once it stays identical over ``k`` messages."""
    def settled():
        g = secure.goals_seen[-k:]
        return len(g) == k and all(np.array_equal(x, g[0]) for x in g)

    assert secure.goal_sub.wait_until(settled, WAIT_S), secure.log("control")
    return secure.goals_seen[-1].copy()


def test_mode_commands_from_operators_teleop_commands_from_teleop_only(secure):
    name = secure.robot.name
    status = secure.control_status
    for who in ("camera", "mallory"):
        pub = secure.publisher(who, messages.mode_cmd(name), messages.MODE_COMMAND)
        secure.paced(N, lambda k: pub.put(mode="", action="arm", args={}))
    t_end = now_ns()
    assert until(status, lambda m: m.stamp_ns > t_end)
    assert secure.armed_seen == 0                      # none of 2 N arm commands was taken
    op = secure.publisher("monitor", messages.mode_cmd(name), messages.MODE_COMMAND)
    secure.paced(5, lambda k: op.put(mode="", action="arm", args={}))
    assert until(status, lambda m: m.armed), secure.log("control")
    op.put(mode="teleop", action="start", args={})
    assert until(status, lambda m: m.mode == "teleop"), secure.log("control")
    try:
        vel = [0.02, 0.0, 0.0]                          # 2 cm/s along x
        for who in ("monitor", "camera", "mallory"):
            goal0 = _wait_settled(secure)
            n0 = len(secure.goals_seen)
            pub = secure.publisher(who, messages.teleop_cmd(name), messages.TELEOP_COMMAND)
            secure.paced(N, lambda k: pub.put(vel=vel, buttons=[], deadman=True))
            assert secure.goal_sub.wait_until(lambda: len(secure.goals_seen) > n0 + 10, WAIT_S)
            moved = max(float(np.max(np.abs(g - goal0))) for g in secure.goals_seen[n0:])
            assert moved == 0.0, f"{who}: teleop commands moved the goal by {moved} m"
            assert status.get().mode == "teleop" and status.get().armed
        goal0 = _wait_settled(secure)
        n0 = len(secure.goals_seen)
        pub = secure.publisher("teleop", messages.teleop_cmd(name), messages.TELEOP_COMMAND)
        secure.paced(N, lambda k: pub.put(vel=vel, buttons=[], deadman=True))
        pub.put(vel=[0.0, 0.0, 0.0], buttons=[], deadman=False)
        moved = max(float(np.max(np.abs(g - goal0))) for g in secure.goals_seen[n0:])
        assert moved > 0.001, secure.log("control")   # N commands at 200 Hz: about 4 mm of x
    finally:
        op.put(mode="hold", action="hold", args={})
    assert until(status, lambda m: m.mode == "hold")


def test_estop_from_any_authenticated_peer(secure):
    name = secure.robot.name
    status = secure.control_status
    op = secure.publisher("monitor", messages.mode_cmd(name), messages.MODE_COMMAND)
    op.put(mode="", action="arm", args={})
    assert until(status, lambda m: m.armed), secure.log("control")
    holds0 = secure.winch_counter("estop_holds", after_ns=now_ns())
    estop = secure.publisher("mallory", messages.estop(name), messages.ESTOP)
    estop.put(source="mallory", reason="test e-stop", engaged=True)
    assert until(status, lambda m: "e-stop" in m.hold_cause and not m.armed)
    assert "test e-stop" in status.get().hold_cause
    t = now_ns()
    assert until(secure.winch_status, lambda m: m.stamp_ns > t and m.counters.get("estop_holds", 0) > holds0)
    release = secure.publisher("monitor", messages.estop(name), messages.ESTOP)
    release.put(source="monitor", reason="release", engaged=False)


def test_services_stop_cleanly(secure):
    for name, p in secure.procs.items():
        p.send_signal(signal.SIGTERM)
    for name, p in secure.procs.items():
        assert p.wait(10) == 0, secure.log(name)
