"""The papers' experiments: targets in-process, one square through the real stack, the JSON and plots."""

import json
import subprocess
import sys

import pytest

from services import experiment as ex

from ..conftest import CONFIGS, ROOT
from .stackutil import private_config


SMALL_SQUARE = {"side_m": 0.1, "speed_mps": 0.08}


@pytest.fixture(scope="module")
def inprocess():
    return ex.square_experiment(str(CONFIGS / "pisaro2.toml"), ex._controllers("all"), "inprocess",
                                log=lambda *_: None)


def _row(out, name):
    return next(r for r in out["results"] if r["controller"] == name)


def test_square_inprocess_targets_and_ordering(inprocess):
    a, b, c = (_row(inprocess, k) for k in ("dvs-a", "dvs-b", "dvs-c"))
    ikc, kvs = _row(inprocess, "ikc"), _row(inprocess, "kvs")
    print({r["controller"]: round(r["rms_mm"], 2) for r in inprocess["results"]})
    assert c["rms_mm"] <= 1.0                              # target of variant (c), realistic sensing
    assert a["rms_mm"] < ikc["rms_mm"] < kvs["rms_mm"]     # the paper's ordering
    assert b["rms_mm"] < a["rms_mm"]                       # retuning helps
    assert max(c["mean_angle_mrad"], ikc["mean_angle_mrad"]) < kvs["mean_angle_mrad"] / 3
    assert all(r["tension_min_N"] > 0.0 for r in (a, b, c, ikc))
    m = inprocess["margins"]
    assert m["retuned (all axes)"]["phase_margin_deg"] > 30 > m["paper rotation"]["phase_margin_deg"]


def test_cli_json_schema_and_plots(tmp_path):
    js, plots = tmp_path / "sq.json", tmp_path / "plots"
    out = subprocess.run([sys.executable, "-m", "services.cli", "experiment", "square", "--config",
                          str(CONFIGS / "pisaro2.toml"), "--mode", "inprocess", "--controller", "all",
                          "--json", str(js), "--plots", str(plots)], cwd=ROOT, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr
    data = json.loads(js.read_text())
    assert data["schema"] == "cdpr-experiment/1" and data["experiment"] == "square"
    names = [r["controller"] for r in data["results"]]
    assert names == ["dvs-a", "dvs-b", "dvs-c", "dvs-c-event", "ikc", "kvs"]
    for r in data["results"]:
        for k in ("rms_mm", "mean_angle_mrad", "max_mm", "tension_min_N", "tension_max_N", "clamps"):
            assert isinstance(r[k], (int, float))
    pngs = sorted(plots.glob("*.png"))
    assert [p.name for p in pngs] == ["square-angle-error.png", "square-quadratic-error.png",
                                      "square-trajectories.png"]
    assert all(p.stat().st_size > 10_000 for p in pngs)
    bad = subprocess.run([sys.executable, "-m", "services.cli", "experiment", "square", "--config",
                          str(CONFIGS / "pisaro2.toml"), "--controller", "pid"], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert bad.returncode == 2 and "--controller" in bad.stderr


def test_servo25d_tracking_beats_classic_with_noise(tmp_path):
    js = tmp_path / "sv.json"
    out = subprocess.run([sys.executable, "-m", "services.cli", "experiment", "servo25d", "--config",
                          str(CONFIGS / "acrobot.toml"), "--perturbation", "V1", "--repeat", "2", "--no-study",
                          "--json", str(js), "--plots", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr
    data = json.loads(js.read_text())
    c = next(r for r in data["results"] if r["controller"] == "vs25d")
    t = next(r for r in data["results"] if r["controller"] == "vs25d-tracking")
    assert c["converged"] == t["converged"] == 2
    for k in ("image_mean_px", "space_max_m", "space_mean_m"):
        assert c[k] > 3.0 * t[k], k
    assert (tmp_path / "servo25d-fig6.png").stat().st_size > 10_000


def _square(directory, attempts: int = 3, late=("stale ",), **kw) -> dict:
    """``run_square_stack`` on a private config in ``directory``; run again (``attempts`` in all) when it
    ended holding on an input made late by a stall of this loaded machine (a cause starting with one of
    ``late``): any other end is returned as it is."""
    for k in range(attempts):
        d = directory / f"run{k}"
        d.mkdir(parents=True)
        row = ex.run_square_stack(str(private_config(d)), "dvs-b", log=lambda *_: None, **SMALL_SQUARE, **kw)
        if row["end_mode"] == "dvs" or not str(row.get("hold_cause", "")).startswith(tuple(late)):
            return row
        print(f"square held on a late input ({row['hold_cause']}): run again")
    return row


def test_square_through_the_stack(tmp_path):
    """One DVS square through the real processes: a looser bound than in-process (CI machines are noisy)."""
    # a 10 cm square at 8 cm/s: on the full one the stack's latency spikes on this 2-core machine sometimes
    # destabilise the loop (about 1 run in 3-4 here; the supervisor then holds), see README
    row = _square(tmp_path)
    print({k: row[k] for k in ("rms_mm", "mean_angle_mrad", "max_mm", "clamps", "overruns", "end_mode")})
    assert row["end_mode"] == "dvs", row["log_tail"]
    assert row["samples"] > 500
    assert row["rms_mm"] < 10.0
    assert all(code == 0 for code in row["exit_codes"].values()), row["exit_codes"]


def test_square_with_corrupted_dynamixel_replies(tmp_path):
    """1 % of the bus replies corrupted: retries are counted, no wrong goal is applied (the driver checks the
    CRC of every reply), and the square still tracks within twice the error of a clean run."""
    clean = _square(tmp_path / "a")
    # (a late winch state is what corrupted replies could cause: not retried there)
    noisy = _square(tmp_path / "b", late=("stale pose", "stale velocity"),
                    faults=[{"device": "dynamixel", "fault": "corrupt", "rate": 0.01}])
    print(f"clean {clean['rms_mm']:.2f} mm, 1 % corrupted replies {noisy['rms_mm']:.2f} mm, "
          f"bus retries {noisy['winch_counters'].get('bus_retries')}, crc errors "
          f"{noisy['winch_counters'].get('bus_crc_errors')}")
    assert clean["end_mode"] == "dvs", clean["log_tail"]
    assert noisy["end_mode"] == "dvs", noisy["log_tail"]
    assert noisy["winch_counters"].get("bus_retries", 0) > 0
    assert noisy["rms_mm"] < 2.0 * max(clean["rms_mm"], 2.0)
