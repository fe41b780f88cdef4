"""Figures computed in this process: vision per frame, control-law steps, simulator physics.

- LED detection + pose per 640x480 frame (:func:`stack.vision.bench.measure`): the tracker in tracking
  mode (the camera service's per-frame path, which the targets are for) and with the full-frame search
  forced, + IPPE_SQUARE, against SimpleBlobDetector + SOLVEPNP_ITERATIVE; centroid accuracy against the
  rendered truth (:meth:`sim.render.LedFrameRenderer.led_pixels`) in both modes.
- AprilTag 36h11 detection + pose per VGA frame (same run): tracking and re-acquisition against the
  whole-frame search with default detector parameters; corner accuracy against the rendered truth.
- Control law ``step`` per tick: DVS (begey2019) on configs/pisaro2.toml, 2.5D VS (zake2020) on
  configs/acrobot.toml; baseline: the IKC replay of the same robot (precomputed kinetostatic table,
  linear interpolation: the open-loop law both papers compare against), i.e. what closing the loop costs.
- Physics real-time factor at 1 kHz (:func:`sim.plant_bench.measure`; ACROBOT's
  :class:`sim.physics.KinematicPlant` timed here); baseline: :class:`sim.physics.CablePlant` (numpy
  ODE integration of the elastic-cable model) on the same robot.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from .figures import figure, median, p99

__all__ = ["vision", "control_laws", "physics", "CONFIGS"]

CONFIGS = Path(__file__).resolve().parents[2] / "configs"

LED_SIDE_M = 0.1
NOISE = 2.0
ACROBOT_FRAME_PERIOD_S = 1.0 / 60.0
"""configs/acrobot.toml [camera].rate_hz = 60: the frame budget of the AprilTag pipeline."""


def _centroid_errors(frames: int, noise: float = NOISE) -> tuple[list[float], list[float]]:
    """Max centroid error per frame (px) of the ROI tracker and of the SimpleBlobDetector baseline."""
    from sim.render import LedFrameRenderer
    from stack.vision.camera import facing_plane
    from stack.vision.leds import BaselineLedDetector, LedTracker

    cam = facing_plane(dist=(-0.2, 0.05, 0.001, -0.001, 0.0))
    ren = LedFrameRenderer(cam, LED_SIDE_M, noise_std=noise, seed=3)
    rng = np.random.default_rng(3)
    tracker, base = LedTracker(), BaselineLedDetector()
    fast_err, base_err = [], []
    for _ in range(frames):
        X = np.array([0.6 + rng.uniform(-0.1, 0.1), 0.48 + rng.uniform(-0.1, 0.1), rng.uniform(-0.05, 0.05)])
        img = ren.render(X)
        truth = ren.led_pixels(X)
        tracker.reset()
        d = tracker.detect(img)
        if d.ok:
            fast_err.append(float(np.abs(d.points_px - truth).max()))
        b = base.detect(img)
        if b.ok:
            base_err.append(float(np.abs(b.points_px - truth).max()))
    return fast_err, base_err


def vision(frames: int) -> list[dict]:
    """LED pose per frame (tracking and full-frame search), centroid accuracy, AprilTag pose per frame."""
    from stack.vision import bench

    m = bench.measure(frames=frames, noise=NOISE, led_side_m=LED_SIDE_M)
    track, full, base = m["led_track"], m["led_full"], m["led_baseline"]
    fe, be = _centroid_errors(max(10, frames // 5))
    base_name = "SimpleBlobDetector + solvePnP ITERATIVE (stack.vision.leds.BaselineLedDetector)"
    modes = ", ".join(f"{k} {v}" for k, v in sorted(m["led_modes"].items()))
    cond = (f"{frames} rendered 640x480 frames (4 LEDs, noise {NOISE} grey levels, lens distortion, about 0.55 px "
            "of motion per frame); paths timed in blocks of 50 frames in turn (stack.vision.bench)")
    track_note = (f"tracking mode (windows around the predicted LEDs; the path services/camera.py runs on every "
                  f"frame at the 500 Hz of configs/pisaro2.toml, which the target is for); search modes: {modes}. Full-frame search: median "
                  f"{full[0]:.0f} us, p99 {full[1]:.0f} us (vision.led_full_median). {cond}")
    tag_track, tag_reacq, tag_base = m["tag_track"], m["tag_reacq"], m["tag_baseline"]
    tmodes = ", ".join(f"{k} {v}" for k, v in sorted(m["tag_modes"].items()))
    tag_cond = (f"{m['tag_frames']} rendered VGA frames, 80 mm tag 0.6 m away, about 10 px of motion per frame; "
                f"ACROBOT frame period (60 Hz) {ACROBOT_FRAME_PERIOD_S * 1e6:.0f} us")
    tag_base_name = ("whole frame at full resolution, default cv2.aruco parameters + SUBPIX "
                     "(AprilTagDetector.detect, the former per-frame path)")
    return [
        figure("vision.led_median", "LED detection + pose per 640x480 frame, tracking mode, median", track[0], "us",
               base_name, base[0], "<= 100", track_note),
        figure("vision.led_p99", "LED detection + pose per 640x480 frame, tracking mode, p99", track[1], "us",
               base_name, base[1], "<= 250", track_note),
        figure("vision.led_full_median", "LED detection + pose per 640x480 frame, full-frame search (re-acquisition), "
               "median", full[0], "us", base_name, base[0], None,
               f"tracking state reset before every frame: the path taken only when tracking fails; p99 "
               f"{full[1]:.0f} us (baseline p99 {base[1]:.0f} us). {cond}"),
        figure("vision.centroid_error", "LED centroid error vs rendered truth, full-frame search (median over frames "
               "of the max over LEDs)", median(fe), "px", "SimpleBlobDetector centroids", median(be), "< 0.2",
               f"{len(fe)} frames at random poses, full-frame search each; "
               f"worst frame {max(fe, default=math.nan):.3f} px"),
        figure("vision.centroid_error_track", "LED centroid error vs rendered truth, tracking mode (median over frames "
               "of the max over LEDs)", median(m["led_err_track"]), "px", "SimpleBlobDetector centroids, same frames",
               median(m["led_err_baseline"]), "< 0.2",
               f"{len(m['led_err_track'])} frames of the timed path; worst frame "
               f"{max(m['led_err_track'], default=math.nan):.3f} px"),
        figure("vision.apriltag_median", "AprilTag 36h11 detection + pose per VGA frame, tracking (find), median",
               tag_track[0], "us", tag_base_name, tag_base[0], "<= 1500",
               f"AprilTagDetector.find following the tag (region around the last corners; the camera service's "
               f"call); search modes: {tmodes}; p99 {tag_track[1]:.0f} us (baseline {tag_base[1]:.0f} us); "
               f"re-acquisition {tag_reacq[0]:.0f} us (vision.apriltag_reacq_median). {tag_cond}"),
        figure("vision.apriltag_reacq_median", "AprilTag detection + pose per VGA frame, re-acquisition "
               "(half-resolution search + full-resolution region), median", tag_reacq[0], "us", tag_base_name,
               tag_base[0], None, f"tracking state reset before every frame; p99 {tag_reacq[1]:.0f} us. {tag_cond}"),
        figure("vision.apriltag_corner_error", "AprilTag corner error vs rendered truth, tracking (median over frames "
               "of the max over corners)", median(m["tag_err_track"]), "px", tag_base_name + ", same frames",
               median(m["tag_err_baseline"]), "< 0.5",
               f"{len(m['tag_err_track'])} frames found of {m['tag_frames']}; worst frame "
               f"{max(m['tag_err_track'], default=math.nan):.3f} px (baseline "
               f"{max(m['tag_err_baseline'], default=math.nan):.3f} px)"),
    ]


def _time_steps(law, measure, n: int, dt: float) -> list[float]:
    out = []
    clock = time.perf_counter
    for k in range(n):
        m = measure(k)
        t0 = clock()
        law.step(k * dt, m)
        out.append(clock() - t0)
    return out


class _Reference:
    """A law whose ``step`` is its numpy reference path (``step_reference``), for the notes."""

    def __init__(self, law):
        self.step = law.step_reference


class _Still:
    """Trajectory standing at one pose (for the IKC baseline of the 2.5D VS)."""

    def __init__(self, X):
        self.X = np.asarray(X, float)

    def sample(self, t):
        z = np.zeros_like(self.X)
        return self.X, z, z


def control_laws(steps: int) -> list[dict]:
    """Per-tick compute of DVS (PiSaRo2) and 2.5D VS (ACROBOT) against the IKC replay."""
    from sim.experiments import acrobot_setup
    from stack import geometry as geo
    from stack import robot as robot_mod
    from stack.control.base import Measurements
    from stack.control.dvs import DVS
    from stack.control.ikc import IKC
    from stack.control.vs25d import VS25D
    from stack.trajectory import Square

    p = robot_mod.load(CONFIGS / "pisaro2.toml")
    dt = 1.0 / p.config["control"]["rate_hz"]
    X0 = np.asarray(p.home_pose, float)
    sq = Square(center=tuple(X0 + np.array([0.105, 0.105, 0.0])), side_m=0.21, speed_mps=0.11, start_s=0.5)
    dvs = DVS.from_config(p, sq)
    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, 1e-4, (steps, p.dof))

    def m_dvs(k):
        Xs, Xsd, _ = sq.sample(k * dt)
        return Measurements(X=Xs + noise[k], Xdot=Xsd, l2=None)

    for k in range(20):                                  # warm-up
        dvs.step(k * dt, m_dvs(k))
    dvs.reset()
    t_dvs = _time_steps(dvs, m_dvs, steps, dt)
    dvs.reset()
    t_dvs_ref = _time_steps(_Reference(dvs), m_dvs, steps, dt)
    ikc = IKC(p, sq, duration=sq.start_s + sq.duration + 1.0)
    t_ikc = _time_steps(ikc, lambda k: Measurements(), steps, dt)

    a = robot_mod.load(CONFIGS / "acrobot.toml")
    dta = 1.0 / a.config["control"]["rate_hz"]
    pTc, _, cdMo, cMo0, Xa = acrobot_setup(a)
    vs = VS25D.from_config(a, cdMo, pTc, Xa)
    l2a = a.cable_lengths(Xa)

    def m_vs(k):
        # the tag moving slowly in the image, as during the servo
        s = k / max(1, steps)
        cMo = cMo0 @ geo.homogeneous(geo.rot_xyz(np.array([0.0, 0.0, 0.2 * s])), [0.01 * s, -0.01 * s, 0.0])
        return Measurements(cMo=cMo, o=cMo[:2, 3] / cMo[2, 3], l2=l2a)

    for k in range(20):
        vs.step(k * dta, m_vs(k))
    vs.reset()
    t_vs = _time_steps(vs, m_vs, steps, dta)
    ikc_a = IKC(a, _Still(Xa), duration=2.0)
    t_ikc_a = _time_steps(ikc_a, lambda k: Measurements(), steps, dta)
    base = "IKC replay of the same robot (precomputed kinetostatic table, interpolated): the open-loop law"
    return [
        figure("control.dvs_median", "DVS step per tick (configs/pisaro2.toml, 21 cm square), median",
               median(t_dvs) * 1e6, "us", base, median(t_ikc) * 1e6, "<= 100",
               f"{steps} ticks; p99 {p99(t_dvs) * 1e6:.0f} us; ratio < 1: closing the loop costs more "
               f"than replaying a table; numpy reference path (DVS.step_reference) median "
               f"{median(t_dvs_ref) * 1e6:.0f} us, p99 {p99(t_dvs_ref) * 1e6:.0f} us"),
        figure("control.vs25d_median", "2.5D VS step per tick (configs/acrobot.toml), median",
               median(t_vs) * 1e6, "us", base, median(t_ikc_a) * 1e6, "<= 200",
               f"{steps} ticks; p99 {p99(t_vs) * 1e6:.0f} us"),
    ]


def physics(steps: int, repeat: int) -> list[dict]:
    """Real-time factors at 1 kHz of the PiSaRo2 and ACROBOT plants against the numpy CablePlant."""
    from sim import plant_bench
    from sim.experiments import acrobot_setup
    from sim.physics import CablePlant, KinematicPlant
    from stack import robot as robot_mod

    p = robot_mod.load(CONFIGS / "pisaro2.toml")
    res = plant_bench.measure(p, steps=steps, repeat=repeat)
    a = robot_mod.load(CONFIGS / "acrobot.toml")
    Xa = acrobot_setup(a)[4]

    def best(make, n, method="step"):
        b = math.inf
        for _ in range(repeat):
            plant = make()
            step = getattr(plant, method)
            g0 = np.array(plant.goal, float)
            t0 = time.perf_counter()
            for k in range(n):
                if k % 10 == 0:
                    plant.set_goal(g0 + 1e-3 * math.sin(2 * math.pi * k * 1e-3))
                step()
            b = min(b, (time.perf_counter() - t0) / n)
        return b

    kin = best(lambda: KinematicPlant(a, Xa, dt=1e-3), steps)
    kin_ref = best(lambda: KinematicPlant(a, Xa, dt=1e-3), max(50, steps // 3), "step_reference")
    cab = best(lambda: CablePlant(a, 1e-3, X0=Xa), max(50, steps // 10))
    return [
        figure("physics.pisaro2_rtf", "PiSaRo2 PlanarCablePlant (XM430 drives) real-time factor at 1 kHz",
               1e-3 / res["planar_xm430"], "x", "sim.physics.CablePlant(winch='loop') on PiSaRo2",
               1e-3 / res["cableplant_loop"], ">= 30",
               f"sim.plant_bench.measure, {steps} steps, best of {repeat}"),
        figure("physics.acrobot_rtf", "ACROBOT KinematicPlant real-time factor at 1 kHz", 1e-3 / kin, "x",
               "sim.physics.CablePlant on ACROBOT", 1e-3 / cab, ">= 10",
               f"{steps} steps, best of {repeat}; pseudo-inverse reference step "
               f"(KinematicPlant.step_reference): {1e-3 / kin_ref:.1f}x"),
    ]
