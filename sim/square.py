"""The begey2019 square experiment in-process: control laws, sensing and estimation against the physics.

One deterministic loop steps the physics of the TRUE robot (sim/planar_plant.py with the XM430 drive
loops for planar robots, sim/physics.py otherwise) at 1 kHz and, like the real stack, the sensors:

- the camera exposes a frame every 1/camera_rate s; its pose (the true pose at exposure plus noise) is
  available ``processing_s`` later, so a 100 Hz controller sees it 0..2 ms + processing late (the
  paper's 0..2 ms vision delay);
- the IMU samples the specific force and angular rate at imu_rate with white noise and bias, and feeds
  the velocity estimator: the paper's (``velocity="imu"``: integrated, high-pass-filtered), the
  vision-IMU complementary observer (``"observer"``) or, for reference, the true velocity (``"truth"``);
- the controller runs at ``control_rate_hz`` on the freshest pose and velocity, or once per new pose
  (``event_mode``), and its winch goals drive the winch loops.

Errors are measured on the TRUE pose against the reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from stack.control import DVS, IKC, KVS, Measurements
from stack.estimation import ComplementaryObserver, ImuVelocityEstimator
from stack.trajectory import Square

from .physics import CablePlant

__all__ = ["ModelErrors", "Sensing", "SquareResult", "run_square", "IDEAL_SENSING", "REALISTIC_SENSING",
           "REALISTIC_ERRORS", "make_law", "square_of"]


@dataclass(frozen=True)
class ModelErrors:
    """Differences between the simulated (true) robot and the controller's model."""

    stiffness_scale: float = 1.0      # true k_s / model k_s
    points_std_m: float = 0.0         # std of the offsets of exit and anchor points (m)
    seed: int = 0

    def true_robot(self, robot):
        rng = np.random.default_rng(self.seed)
        n, d = robot.n_cables, robot.dim
        return robot.perturbed(exit_offsets=self.points_std_m * rng.normal(size=(n, d)),
                               anchor_offsets=self.points_std_m * rng.normal(size=(n, d)),
                               stiffness_scale=self.stiffness_scale)


@dataclass(frozen=True)
class Sensing:
    """Camera, IMU and velocity estimation of the experiment."""

    camera_rate_hz: float = 500.0
    processing_s: float = 3e-4        # frame exposure -> pose available
    pose_noise_m: float = 0.0
    angle_noise_rad: float = 0.0
    imu_rate_hz: float = 1000.0
    accel_noise: float = 0.0          # (m/s^2)/sqrt(Hz)
    gyro_noise: float = 0.0           # (rad/s)/sqrt(Hz)
    imu_bandwidth_hz: float = 94.0    # DLPF 2
    accel_bias: tuple = (0.0, 0.0)    # in-plane IMU axes (m/s^2)
    gyro_bias: float = 0.0            # rad/s, not removed by the estimator (residual)
    velocity: str = "truth"           # truth | imu | observer
    highpass_hz: float | None = None  # default: the robot's [imu].highpass_cutoff_Hz
    crossover_hz: float = 2.0         # observer
    winch_rate_hz: float | None = None  # the winch service's bus cycle (None: goals applied at once)
    winch_delay_s: float = 0.0        # goal read -> written on the bus


IDEAL_SENSING = Sensing()
# the stack's own timing: the winch service applies the freshest goal every 5 ms, about 1.5 ms later
# begey2019's setup: 500 fps camera with 0.1 mm / 0.5 mrad pose noise, MPU-9150 noise densities and a
# residual accelerometer bias of a few mg, the paper's integrated + high-pass velocity; the IMU sampled at
# 500 Hz as configs/pisaro2.toml [imu] rate_hz
REALISTIC_SENSING = Sensing(pose_noise_m=1e-4, angle_noise_rad=5e-4, imu_rate_hz=500.0, accel_noise=0.0039,
                            gyro_noise=8.7e-5, accel_bias=(0.02, -0.03), gyro_bias=2e-4, velocity="imu",
                            winch_rate_hz=200.0, winch_delay_s=0.0015)
REALISTIC_ERRORS = ModelErrors(stiffness_scale=0.9, points_std_m=0.003, seed=1)


@dataclass
class SquareResult:
    controller: str
    rms_mm: float
    mean_angle_mrad: float
    max_mm: float
    tension_min_N: float
    tension_max_N: float
    clamps: int
    settings: dict = field(default_factory=dict)
    t: np.ndarray = field(repr=False, default=None)
    X: np.ndarray = field(repr=False, default=None)
    X_ref: np.ndarray = field(repr=False, default=None)

    def summary(self) -> dict:
        out = {"controller": self.controller, "rms_mm": self.rms_mm, "mean_angle_mrad": self.mean_angle_mrad,
               "max_mm": self.max_mm, "tension_min_N": self.tension_min_N, "tension_max_N": self.tension_max_N,
               "clamps": self.clamps}
        out.update(self.settings)
        return out


def square_of(robot, settle_s: float = 0.5) -> Square:
    cfg = robot.config["trajectory"]
    return Square(center=tuple(cfg["square_center"]), side_m=cfg["square_side_m"],
                  speed_mps=cfg["square_speed_mps"], start_s=settle_s)


def make_law(name, robot, square, **kw):
    if name == "dvs":
        return DVS.from_config(robot, square, **kw)
    if name == "kvs":
        return KVS.from_config(robot, square, **kw)
    if name == "ikc":
        return IKC(robot, square, duration=square.start_s + square.duration + 5.0, **kw)
    raise ValueError(f"unknown square controller {name!r} (dvs, kvs, ikc)")


def _plant(true, model, X0, dt):
    l2_0 = model.free_lengths(X0, model.static_tensions(X0))
    X0_true = true.elastostatic_pose(l2_0, guess=X0)
    if true.planar:
        from .planar_plant import PlanarCablePlant
        return PlanarCablePlant(true, dt=dt, X0=X0_true, l2_0=l2_0)
    return CablePlant(true, dt=dt, X0=X0_true, l2_0=l2_0)


def run_square(robot, controller: str = "dvs", errors: ModelErrors = ModelErrors(),
               sensing: Sensing = IDEAL_SENSING, control_rate_hz: float = 100.0, event_mode: bool = False,
               sim_dt: float = 1e-3, settle_s: float = 0.5, tail_s: float = 1.0, law_kwargs=None,
               label: str | None = None) -> SquareResult:
    """One run of the square; see the module docstring."""
    if not robot.planar:
        raise ValueError("the square experiment is planar (begey2019)")
    law_kwargs = dict(law_kwargs or {})
    square = square_of(robot, settle_s)
    law = make_law(controller, robot, square, **law_kwargs)
    true = errors.true_robot(robot)
    plant = _plant(true, robot, square.sample(0.0)[0], sim_dt)
    rng = np.random.default_rng(errors.seed + 1000)
    s = sensing
    imu_cfg = robot.config.get("imu") or {}
    hp = s.highpass_hz or imu_cfg.get("highpass_cutoff_Hz", 0.3)
    est = ImuVelocityEstimator(hp, s.imu_rate_hz) if s.velocity == "imu" else None
    obs = ComplementaryObserver(crossover_hz=s.crossover_hz) if s.velocity == "observer" else None
    X = np.array(plant.X, float)
    if est:
        est.reset(theta=X[2])
    if obs:
        obs.reset(X)
    g = robot.gravity
    sig_a = s.accel_noise * math.sqrt(s.imu_bandwidth_hz)
    sig_w = s.gyro_noise * math.sqrt(s.imu_bandwidth_hz)
    cam_period = 1.0 / s.camera_rate_hz
    imu_period = 1.0 / s.imu_rate_hz
    ctrl_period = 1.0 / control_rate_hz
    pending: list[tuple[float, float, np.ndarray]] = []    # (available at, exposure time, pose)
    goal_latest = None                                     # the law's last goal (the winch service's input)
    goal_queue: list[tuple[float, np.ndarray]] = []        # (written at, goal) on the bus
    next_winch = 0.0
    winch_period = None if s.winch_rate_hz is None else 1.0 / s.winch_rate_hz
    pose = X.copy()
    pose_new = False
    next_cam = next_imu = next_ctrl = 0.0
    Xd_prev = np.array(plant.Xdot, float)
    vel = np.zeros(3)
    T = settle_s + square.duration + tail_s
    hist_t, hist_X, hist_ref, hist_tau = [], [], [], []
    clamps = 0
    t = 0.0
    while t < T - 1e-12:
        # ---- sensors at time t
        X = np.array(plant.X, float)
        Xd = np.array(plant.Xdot, float)
        if t >= next_cam - 1e-12:
            next_cam += cam_period
            noise = np.array([s.pose_noise_m, s.pose_noise_m, s.angle_noise_rad]) * rng.normal(size=3)
            pending.append((t + s.processing_s, t, X + noise))
        while pending and pending[0][0] <= t + 1e-12:
            _, t_exp, p = pending.pop(0)
            pose, pose_new = p, True
            if obs:
                obs.update_pose(t_exp, p)
            if est:
                est.set_theta(p[2])
        if t >= next_imu - 1e-12:
            next_imu += imu_period
            a = (Xd - Xd_prev) / sim_dt
            c, sn = math.cos(X[2]), math.sin(X[2])
            ax, az = a[0], a[1] + g
            f = (c * ax + sn * az + s.accel_bias[0] + sig_a * rng.normal(),
                 -sn * ax + c * az + s.accel_bias[1] + sig_a * rng.normal(), 0.0)
            w = (0.0, 0.0, Xd[2] + s.gyro_bias + sig_w * rng.normal())
            if est:
                vel = np.array(est.update(t, f, w))
            elif obs:
                vel = np.array(obs.update_imu(t, f, w))
        if s.velocity == "truth":
            vel = Xd
        # ---- control
        run_now = (pose_new and event_mode) or (not event_mode and t >= next_ctrl - 1e-12)
        if run_now:
            next_ctrl += ctrl_period
            pose_new = False
            cmd = law.step(t, Measurements(X=pose.copy(), Xdot=np.array(vel, float), l2=np.array(plant.l2, float)))
            clamps += int(cmd.clamped)
            goal_latest = np.array(cmd.l2_goal, float)
            if winch_period is None:
                goal_queue.append((t, goal_latest))
        if winch_period is not None and t >= next_winch - 1e-12:
            next_winch += winch_period
            if goal_latest is not None:
                goal_queue.append((t + s.winch_delay_s, goal_latest))
        while goal_queue and goal_queue[0][0] <= t + 1e-12:
            goal = goal_queue.pop(0)[1]
            plant.set_goal_l2(goal) if hasattr(plant, "set_goal_l2") else plant.set_goal(goal)
        # ---- physics
        Xd_prev = Xd
        plant.step()
        t = plant.t
        hist_t.append(t)
        hist_X.append(np.array(plant.X, float))
        hist_ref.append(square.sample(t)[0])
        tau = plant.tensions
        hist_tau.append(np.array(tau() if callable(tau) else tau, float))
    t_arr, Xh, ref, tau = map(np.array, (hist_t, hist_X, hist_ref, hist_tau))
    sel = t_arr >= settle_s
    e = ref[sel] - Xh[sel]
    pos = np.linalg.norm(e[:, :2], axis=1)
    settings = {"label": label or controller, "velocity": s.velocity, "event_mode": event_mode,
                "control_rate_hz": control_rate_hz}
    settings.update({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in law_kwargs.items()})
    return SquareResult(controller=label or controller, rms_mm=float(np.sqrt(np.mean(pos**2)) * 1e3),
                        mean_angle_mrad=float(np.mean(np.abs(e[:, 2])) * 1e3), max_mm=float(pos.max() * 1e3),
                        tension_min_N=float(tau.min()), tension_max_N=float(tau.max()), clamps=clamps,
                        settings=settings, t=t_arr, X=Xh, X_ref=ref)
