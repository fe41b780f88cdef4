"""Benchmark of the vision pipeline (not a test): prints median and p99 per frame in microseconds.

Run: ``python -m stack.vision.bench [--frames 500] [--noise 2.0]``

- LED pose, tracking mode: :class:`~stack.vision.leds.LedTracker` following the LEDs from frame to
  frame (one window per predicted LED; the path the camera service runs at the camera rate) +
  IPPE_SQUARE (:class:`~stack.vision.pose.LedPoseEstimator`).
- LED pose, full-frame search: the same with the tracking state reset before every frame (the
  re-acquisition path, taken only when tracking fails).
- LED pose, baseline: :class:`~stack.vision.leds.BaselineLedDetector` (SimpleBlobDetector) +
  SOLVEPNP_ITERATIVE.
- AprilTag 36h11 detection + pose per VGA frame (:class:`~stack.vision.apriltag.AprilTagDetector`):
  :meth:`~stack.vision.apriltag.AprilTagDetector.find` tracking the tag (the camera service's call),
  the re-acquisition path (``reset()`` before every frame), and as baseline the full-resolution
  whole-frame search with the default detector parameters
  (:meth:`~stack.vision.apriltag.AprilTagDetector.detect`).
- LED frame rendering into a preallocated buffer (:class:`sim.render.LedFrameRenderer`).

The paths compared are timed in blocks of 50 consecutive frames, the blocks of each path in turn
(tracking on frames 0-49, full search on 0-49, baseline on 0-49, tracking on 50-99, ...): within a
block a path runs back-to-back with warm caches, as in a loop doing only this; across blocks load
changes of a shared machine hit every path alike. Accuracy: the largest
centroid (corner) error of each frame against the rendered truth.

LED frames are rendered beforehand along a 21 cm circle (with a +-0.05 rad rotation) on a 1.2 m x
0.96 m board, seen by the default camera (:func:`~stack.vision.camera.facing_plane`) with moderate lens
distortion: one turn per 500 frames, about 0.55 px of motion per frame (more than the 0.1 px per
frame of the robot at 0.11 m/s seen at 500 Hz). Tag frames: a camera 0.6 m above an 80 mm tag moving
on a 10 cm circle, one turn per 100 frames (about 10 px per frame) with a +-0.3 rad yaw. Trackers are
warmed up on the first frames played backwards, so the timed run starts tracking at frame 0.
"""

from __future__ import annotations

import argparse
import collections
import math
import time

import numpy as np


LED_PATH_PERIOD = 500
"""Frames per turn of the LED path (the path's motion per frame does not depend on the frame count)."""
TAG_PATH_PERIOD = 100
"""Frames per turn of the tag path."""


def _stats(samples_ns: list[int]) -> tuple[float, float]:
    a = np.asarray(samples_ns, dtype=np.float64) / 1e3
    return float(np.median(a)), float(np.percentile(a, 99))


def _time(fn, n: int) -> tuple[float, float]:
    out = []
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn(i)
        out.append(clock() - t0)
    return _stats(out)


def _time_interleaved(fns: dict, indices, block: int = 50) -> dict[str, tuple[float, float]]:
    """Time every ``fns[name](i)`` for i in ``indices``: each function back-to-back over a block of
    ``block`` frames, the functions' blocks in turn, so load changes hit every function alike."""
    out: dict[str, list[int]] = {k: [] for k in fns}
    clock = time.perf_counter_ns
    items = list(fns.items())
    indices = list(indices)
    for b0 in range(0, len(indices), block):
        chunk = indices[b0:b0 + block]
        for name, fn in items:
            dst = out[name]
            for i in chunk:
                t0 = clock()
                fn(i)
                dst.append(clock() - t0)
    return {k: _stats(v) for k, v in out.items()}


def _warm_then_timed(n: int, warm: int = 50) -> tuple[list[int], range]:
    """Warm-up indices (``warm - 1`` down to 0: the path played backwards, ending on frame 0) and the
    timed ones (0 to n - 1), so a tracker goes on from frame 0 without a jump."""
    return list(range(min(warm, n) - 1, -1, -1)), range(n)


def led_frames(frames: int, noise: float, led_side_m: float):
    """``(camera, renderer, frames, truth)``: rendered LED frames along the benchmark path."""
    from sim.render import LedFrameRenderer
    from stack.vision.camera import facing_plane

    cam = facing_plane(dist=(-0.2, 0.05, 0.001, -0.001, 0.0))
    ren = LedFrameRenderer(cam, led_side_m, noise_std=noise, seed=1)
    w = 2 * math.pi / LED_PATH_PERIOD
    path = [np.array([0.6 + 0.105 * math.cos(w * i), 0.48 + 0.105 * math.sin(w * i), 0.05 * math.sin(2 * w * i)])
            for i in range(frames)]
    imgs = [ren.render(X).copy() for X in path]
    truth = [ren.led_pixels(X) for X in path]
    return cam, ren, path, imgs, truth


def tag_frames(n: int, noise: float, tag_size_m: float = 0.08):
    """``(camera, frames, truth corners (4, 2) px)`` of the AprilTag benchmark (tag id 7)."""
    import cv2

    from sim.render import AprilTagFrameRenderer, camera_from_world, downward_camera_pose, ground_tag_pose
    from stack.vision.camera import CameraModel
    from stack.vision.pose import square_object_points

    K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
    tcam = CameraModel(K=K, dist=np.array([-0.2, 0.05, 0.001, -0.001, 0.0]))
    ren = AprilTagFrameRenderer(tcam, 7, tag_size_m, noise_std=noise, seed=2)
    imgs, truth = [], []
    obj = square_object_points(tag_size_m)
    for i in range(n):
        ang = 2 * math.pi * i / TAG_PATH_PERIOD
        T_wc = downward_camera_pose(0.3 + 0.1 * math.cos(ang), 0.25 + 0.1 * math.sin(ang), 0.6, 0.3 * math.sin(ang))
        cMo = camera_from_world(T_wc, ground_tag_pose(0.3, 0.25, 0.2))
        imgs.append(ren.render(cMo).copy())
        uv, _ = cv2.projectPoints(obj, cv2.Rodrigues(cMo[:3, :3])[0], cMo[:3, 3], K, tcam.dist)
        truth.append(uv.reshape(4, 2))
    return tcam, imgs, truth


def measure(frames: int = 500, noise: float = 2.0, led_side_m: float = 0.1) -> dict:
    """Every benchmark: timings ``(median_us, p99_us)``, per-frame errors (px) and search modes.

    Keys: ``led_track``, ``led_full``, ``led_baseline``, ``render_noise``, ``render_quiet``,
    ``tag_track``, ``tag_reacq``, ``tag_baseline`` (timings); ``led_err_track``, ``led_err_full``,
    ``led_err_baseline``, ``tag_err_track``, ``tag_err_baseline`` (lists of px); ``led_modes``,
    ``tag_modes`` (counts of :attr:`mode` of the tracking paths, ``"lost"`` when not found);
    ``led_frames``, ``tag_frames`` (counts).
    """
    from sim.render import LedFrameRenderer
    from stack.vision.apriltag import AprilTagDetector
    from stack.vision.leds import BaselineLedDetector, LedTracker
    from stack.vision.pose import LedPoseEstimator

    cam, ren, path, imgs, truth = led_frames(frames, noise, led_side_m)
    out: dict = {"led_frames": frames}
    tracker, full_tracker = LedTracker(), LedTracker()
    fast = LedPoseEstimator(cam, led_side_m)
    baseline, iterative = BaselineLedDetector(), LedPoseEstimator(cam, led_side_m, method="iterative")
    errs: dict[str, list[float]] = {"track": [], "full": [], "baseline": []}
    modes: collections.Counter = collections.Counter()
    record = [False]

    def step(det, key: str, est, i: int) -> None:
        if det.ok:
            est.estimate(det.points_px)
        if record[0]:
            if det.ok:
                errs[key].append(float(np.abs(det.points_px - truth[i]).max()))
            if key == "track":
                modes[det.mode if det.ok else "lost"] += 1

    def track_step(i: int) -> None:
        step(tracker.detect(imgs[i]), "track", fast, i)

    def full_step(i: int) -> None:
        full_tracker.reset()
        step(full_tracker.detect(imgs[i]), "full", fast, i)

    def base_step(i: int) -> None:
        step(baseline.detect(imgs[i]), "baseline", iterative, i)

    steps = {"led_track": track_step, "led_full": full_step, "led_baseline": base_step}
    warm, timed = _warm_then_timed(frames)
    _time_interleaved(steps, warm)
    record[0] = True
    out.update(_time_interleaved(steps, timed))
    out["led_err_track"], out["led_err_full"], out["led_err_baseline"] = errs["track"], errs["full"], errs["baseline"]
    out["led_modes"] = dict(modes)

    buf = np.empty((480, 640), np.uint8)
    out["render_noise"] = _time(lambda i: ren.render(path[i], out=buf), frames)
    quiet = LedFrameRenderer(cam, led_side_m)
    out["render_quiet"] = _time(lambda i: quiet.render(path[i], out=buf), frames)

    n_tag = max(20, frames // 5)
    tcam, timgs, ttruth = tag_frames(n_tag, noise)
    tags, reacq, base_tags = (AprilTagDetector(tcam.K, tcam.dist, 0.08) for _ in range(3))
    terr: dict[str, list[float]] = {"track": [], "baseline": []}
    tmodes: collections.Counter = collections.Counter()

    def tag_track(i: int) -> None:
        d = tags.find(timgs[i], 7)
        tmodes[d.mode if d is not None else "lost"] += 1
        if d is not None:
            terr["track"].append(float(np.abs(d.corners_px - ttruth[i]).max()))

    def tag_reacq(i: int) -> None:
        reacq.reset()
        reacq.find(timgs[i], 7)

    def tag_base(i: int) -> None:
        d = base_tags.detect(timgs[i]).get(7)
        if d is not None:
            terr["baseline"].append(float(np.abs(d.corners_px - ttruth[i]).max()))

    tag_steps = {"tag_track": tag_track, "tag_reacq": tag_reacq, "tag_baseline": tag_base}
    warm, timed = _warm_then_timed(n_tag, warm=10)
    _time_interleaved(tag_steps, warm)
    terr["track"].clear()
    terr["baseline"].clear()
    tmodes.clear()
    out.update(_time_interleaved(tag_steps, timed))
    out["tag_err_track"], out["tag_err_baseline"] = terr["track"], terr["baseline"]
    out["tag_modes"] = dict(tmodes)
    out["tag_frames"] = n_tag
    return out


NAMES = {
    "led_track": "led tracking (windows + IPPE_SQUARE)",
    "led_full": "led full-frame search (+ IPPE_SQUARE)",
    "led_baseline": "led baseline (SimpleBlob + ITERATIVE)",
    "render_noise": "render LED frame (noise)",
    "render_quiet": "render LED frame (no noise)",
    "tag_track": "apriltag tracking (ROI) + pose",
    "tag_reacq": "apriltag re-acquisition (half-res) + pose",
    "tag_baseline": "apriltag full frame, default params",
}


def _med(x) -> float:
    return float(np.median(x)) if len(x) else math.nan


def run(frames: int = 500, noise: float = 2.0, led_side_m: float = 0.1) -> dict[str, tuple[float, float]]:
    """Run every benchmark and print a table; returns ``{name: (median_us, p99_us)}`` (see :data:`NAMES`)."""
    m = measure(frames, noise, led_side_m)
    res = {NAMES[k]: m[k] for k in NAMES}
    print(f"{'benchmark':44s} {'median us':>10s} {'p99 us':>10s}")
    for name, (med, p99) in res.items():
        print(f"{name:44s} {med:10.1f} {p99:10.1f}")
    print(f"baseline / tracking (medians): {m['led_baseline'][0] / m['led_track'][0]:.1f}x; "
          f"baseline / full-frame search: {m['led_baseline'][0] / m['led_full'][0]:.1f}x")
    print(f"median max centroid error: tracking {_med(m['led_err_track']):.3f} px, full search "
          f"{_med(m['led_err_full']):.3f} px, baseline {_med(m['led_err_baseline']):.3f} px (noise {noise} grey levels)")
    print(f"LED search modes over {frames} frames: {m['led_modes']}")
    print(f"apriltag: {m['tag_modes']} over {m['tag_frames']} frames; median max corner error: tracking "
          f"{_med(m['tag_err_track']):.3f} px, baseline {_med(m['tag_err_baseline']):.3f} px")
    return res


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=500, help="frames per benchmark")
    p.add_argument("--noise", type=float, default=2.0, help="sensor noise std (grey levels)")
    args = p.parse_args(argv)
    run(frames=args.frames, noise=args.noise)


if __name__ == "__main__":
    main()
