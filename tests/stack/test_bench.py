"""``cdpr bench``: the quick run writes every figure with numbers, baselines and ratios (no timing asserts)."""

from __future__ import annotations

import json
import math
import os

import pytest

from stack.bench import run as bench_run
from stack.bench import system
from stack.bench.figures import figure

FIELDS = ("name", "value", "unit", "baseline", "baseline_value", "ratio", "target", "met")


def test_figure_ratio_direction_target_and_non_finite():
    f = figure("a", "latency", 50.0, "us", "slow path", 200.0, "<= 100")
    assert f["ratio"] == pytest.approx(4.0) and f["met"] is True
    g = figure("b", "real-time factor", 20.0, "x", "numpy plant", 4.0, ">= 30")
    assert g["ratio"] == pytest.approx(5.0) and g["met"] is False
    h = figure("c", "missing", math.nan, "us", "x", 1.0, "<= 1")
    assert h["value"] is None and h["ratio"] is None and h["met"] is None
    assert figure("d", "info", 1, "copies", "tcp", 4)["met"] is None


def test_goal_matched_to_newest_pose_published_before_its_tick():
    # poses: (exposure, publish, recv, valid); goals: (stamp, recv, mode)
    poses = [(1000, 1500, 1600, True), (3000, 3400, 3500, True), (5000, 5600, 5700, False)]
    goals = [(3450, 4000, "position"), (1700, 2500, "hold"), (5700, 6000, "position"), (900, 950, "hold")]
    lat = system._latencies(poses, goals, max_gap_ns=1000)
    # first goal -> pose 2, second -> pose 1; third matches an invalid pose, fourth has none
    assert lat.shape == (2, 4)
    assert lat[0] * 1e9 == pytest.approx([400, 50, 1000, 550])
    assert lat[1] * 1e9 == pytest.approx([500, 200, 1500, 800])


def test_private_config_sets_event_mode_ports_and_run_dir(tmp_path):
    from stack import robot as robot_mod

    path = system.private_config(tmp_path, event_mode=True)
    r = robot_mod.load(path)
    svc = r.config["services"]
    assert svc["control"]["event_mode"] is True and svc["winch"]["event_driven"] is True
    assert svc["run_dir"] == str(tmp_path / "run")
    assert all(not ep.endswith(":7451") for ep in svc["endpoints"].values())
    assert system.private_config(tmp_path, event_mode=False).read_text().count("event_mode = false") == 1


def test_quick_run_writes_every_figure(tmp_path, capsys):
    out = tmp_path / "bench.json"
    before = os.environ.get("ZENOH_RUNTIME")
    rc = bench_run.main(["--quick", "--samples", "10", "--json", str(out)])
    assert os.environ.get("ZENOH_RUNTIME") == before      # the run's setting is not left for later children
    printed = capsys.readouterr().out
    data = json.loads(out.read_text())
    assert rc == 0, data["errors"]
    assert data["errors"] == {} and data["meta"]["quick"] is True
    figs = {f["key"]: f for f in data["figures"]}
    missing = [k for k in bench_run.QUICK_KEYS if k not in figs]
    assert not missing, missing
    assert not any(k.startswith(("e2e.", "stack.")) for k in figs)      # only in the full run
    for key, f in figs.items():
        for field in FIELDS:
            assert field in f, (key, field)
        for field in ("value", "baseline_value", "ratio"):
            assert isinstance(f[field], (int, float)) and math.isfinite(f[field]), (key, field, f[field])
        assert f["baseline"] and f["unit"]
        if f["target"] is not None:
            assert isinstance(f["met"], bool), key
        assert f["name"] in printed
    assert data["meta"]["targets"] == sum(f["target"] is not None for f in figs.values())


def test_socket_floor_receives_every_message_and_reports_a_dead_sender(monkeypatch):
    from stack import bench_messages as bm

    lat = bm.run_socket(50, 1e-3)
    assert len(lat) == 50 and all(0.0 < x < 5.0 for x in lat)   # one-way, same host clock
    real_popen = bm.subprocess.Popen

    def dead_sender(cmd, **kw):
        return real_popen([cmd[0], "-c", "raise SystemExit(3)"], **kw)

    monkeypatch.setattr(bm.subprocess, "Popen", dead_sender)
    with pytest.raises(RuntimeError, match="exited with 3 before it connected"):
        bm.run_socket(50, 1e-3, timeout_s=30.0)
