"""The whole stack (`cdpr up --sim`: sim, router, winch, imu, camera, control) in secure mode: every link
TLS with mutual authentication, the access rules of configs/zenoh/secure/acl.json5. The launcher sees every
service's liveliness (the router included), the operator ("monitor" identity) arms and starts DVS and the
winch goals move; an e-stop from it holds everything."""

from __future__ import annotations

import time

import numpy as np
import pytest

from services.launcher import Stack
from stack import robot as robot_mod

from ..conftest import CONFIGS
from .test_faults import Rig

pytest.importorskip("zenoh")
from services import certs  # noqa: E402

if not certs.openssl_available():
    pytest.skip("the openssl command is needed to make the test certificates", allow_module_level=True)


class SecureRig(Rig):
    def __init__(self, tmp_path):
        super().__init__(tmp_path, tolerant=True)
        certs.make_certs(tmp_path / "certs", certs.DEFAULT_NAMES)
        acl = CONFIGS / "zenoh" / "secure" / "acl.json5"
        self.cfg.write_text(self.cfg.read_text()
                            + f'\n[services.tls]\ncerts_dir = "{tmp_path / "certs"}"\nacl = "{acl}"\n')
        self.robot = robot_mod.load(self.cfg)
        self.stack = Stack(self.cfg, sim=True, log=self.lines.append)


def test_the_whole_stack_runs_dvs_over_mutual_tls(tmp_path):
    r = SecureRig(tmp_path)
    try:
        r.start()
        t0 = r.start_dvs()
        time.sleep(1.0)
        g = [x for x in r.goals.snapshot() if x[1] >= t0]
        moved = float(np.ptp(np.array([x[2] for x in g]), axis=0).max())
        rate = (len(g) - 1) / max(1e-9, (g[-1][1] - g[0][1]) * 1e-9)
        poses = [p for p in r.poses.snapshot() if p[1] >= t0]
        pose_rate = (len(poses) - 1) / max(1e-9, (poses[-1][1] - poses[0][1]) * 1e-9)
        t_e = time.time_ns()
        r.estop.put(source="monitor", engaged=True, reason="secure test")
        h = r.wait_hold_goal(t_e)
        cause = r.hold_cause_after(t_e)
        print(f"\nsecure stack: goals at {rate:.0f} Hz, poses at {pose_rate:.0f} Hz over TLS; winch goals moved "
              f"{1e3 * moved:.1f} mm; "
              f"e-stop hold {1e-6 * (r.goals.snapshot()[h][1] - t_e):.1f} ms after it ({cause!r})")
        assert moved > 0.5e-3 and "e-stop" in cause
        # 100 Hz and 500 Hz nominal; a loaded machine renders (so exposes) fewer frames: 124 Hz was seen elsewhere
        assert rate > 50 and pose_rate > 100
        assert not any("Error" in ln and "tls" in ln.lower() for ln in r.lines), "\n".join(r.lines[-30:])
    except BaseException:
        print("\n".join(r.lines[-60:]))
        raise
    finally:
        codes = r.close()
    assert all(c == 0 for c in codes.values()), codes
