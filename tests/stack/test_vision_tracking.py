"""Tracking modes of the LED tracker and of the AprilTag detector against their full-frame searches."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from sim.render import AprilTagFrameRenderer, LedFrameRenderer, camera_from_world, downward_camera_pose, ground_tag_pose
from stack.vision.apriltag import AprilTagDetector
from stack.vision.camera import CameraModel, facing_plane
from stack.vision.leds import LedDetectorConfig, LedTracker
from stack.vision.pose import LedPoseEstimator, square_object_points

SIDE = 0.1
DIST = (-0.2, 0.05, 0.001, -0.001, 0.01)


def led_path(n: int, step_m: float = 0.002, dtheta: float = 0.004) -> list[np.ndarray]:
    return [np.array([0.5 + step_m * k, 0.45 + 0.5 * step_m * k, 0.1 + dtheta * k]) for k in range(n)]


# -- LEDs --------------------------------------------------------------------------------------


def test_tracking_gives_the_full_search_centroids_and_pose():
    cam = facing_plane(dist=DIST)
    ren = LedFrameRenderer(cam, SIDE, noise_std=2.0, seed=4)
    est = LedPoseEstimator(cam, SIDE)
    tracked, full = LedTracker(), LedTracker()
    modes = []
    for X in led_path(30):
        img = ren.render(X)
        a = tracked.detect(img)
        full.reset(theta_ref=float(X[2]))
        b = full.detect(img)
        assert a.ok and b.ok and b.mode == "full"
        modes.append(a.mode)
        # same pixels, same weights: the same centroids up to rounding
        assert np.abs(a.points_px - b.points_px).max() < 1e-9
        assert np.abs(a.points_px - ren.led_pixels(X)).max() < 0.2
        assert np.allclose(est.estimate(a.points_px).X, est.estimate(b.points_px).X, atol=1e-9)
    assert modes[0] == "full" and set(modes[1:]) == {"track"}
    assert tracked.tracking


def test_tracking_accuracy_over_a_noisy_distorted_path():
    cam = facing_plane(dist=DIST)
    ren = LedFrameRenderer(cam, SIDE, noise_std=3.0, seed=9)
    tracker = LedTracker()
    worst, n_track = 0.0, 0
    for k in range(200):
        a = 2 * math.pi * k / 200
        X = np.array([0.6 + 0.1 * math.cos(a), 0.48 + 0.1 * math.sin(a), 0.3 * math.sin(2 * a)])
        det = tracker.detect(ren.render(X))
        assert det.ok, det.reason
        n_track += det.mode == "track"
        worst = max(worst, float(np.abs(det.points_px - ren.led_pixels(X)).max()))
    assert n_track == 199
    assert worst < 0.2


def test_constant_velocity_prediction_follows_fast_motion():
    # 8 px per frame: without prediction the blob would reach the edge of a 21 px window
    cam = facing_plane()
    ren = LedFrameRenderer(cam, SIDE)
    tracker = LedTracker()
    px_per_m = cam.K[0, 0] / 1.2
    modes = []
    for k in range(12):
        X = np.array([0.4 + k * 8.0 / px_per_m, 0.48, 0.0])
        det = tracker.detect(ren.render(X))
        assert det.ok
        assert np.abs(det.points_px - ren.led_pixels(X)).max() < 0.2
        modes.append(det.mode)
    assert modes[0] == "full"
    assert modes[2:] == ["track"] * 10


def test_occluded_led_in_tracking_falls_back_and_reports_it():
    cam = facing_plane(dist=DIST)
    ren = LedFrameRenderer(cam, SIDE)
    tracker = LedTracker()
    X = np.array([0.6, 0.5, 0.0])
    assert tracker.detect(ren.render(X)).ok
    assert tracker.detect(ren.render(X)).mode == "track"
    lost = tracker.detect(ren.render(X, visible=(True, False, True, True)))
    assert not lost.ok and lost.points_px is None and lost.fallback
    assert lost.reason.startswith("blob_count") and lost.n_blobs == 3
    assert not tracking_state(tracker)
    # LEDs back: found by the full-frame search (nothing left to track), then tracked again
    back = tracker.detect(ren.render(X))
    assert back.ok and back.mode == "full" and not back.fallback
    assert tracker.detect(ren.render(X)).mode == "track"


def tracking_at(X) -> tuple[LedFrameRenderer, LedTracker]:
    """A renderer and a tracker that has locked on the LEDs at pose ``X`` (two frames)."""
    ren = LedFrameRenderer(facing_plane(), SIDE)
    tracker = LedTracker()
    for _ in range(2):
        assert tracker.detect(ren.render(X)).ok
    return ren, tracker


def tracking_state(tracker: LedTracker) -> bool:
    return tracker.tracking or tracker.roi is not None


def test_jumps_fall_back_to_roi_then_to_full_frame():
    cam = facing_plane(dist=DIST)
    ren = LedFrameRenderer(cam, SIDE)
    tracker = LedTracker()
    X = np.array([0.6, 0.5, 0.1])
    for _ in range(2):
        tracker.detect(ren.render(X))
    # 15 px: outside the 21 px windows, inside the ROI
    X2 = X + [15.0 * 1.2 / cam.K[0, 0], 0.0, 0.0]
    mid = tracker.detect(ren.render(X2))
    assert mid.ok and mid.mode == "roi" and mid.used_roi and not mid.fallback
    assert np.abs(mid.points_px - ren.led_pixels(X2)).max() < 0.2
    # far away: full frame, reported as a fallback
    X3 = np.array([0.2, 0.2, 0.05])
    far = tracker.detect(ren.render(X3))
    assert far.ok and far.mode == "full" and far.fallback and not far.used_roi
    assert np.abs(far.points_px - ren.led_pixels(X3)).max() < 0.2
    assert tracker.detect(ren.render(X3)).mode == "track"


@pytest.mark.parametrize("offset_px", [6, 10])
def test_spot_inside_a_tracking_window_is_not_averaged_in(offset_px):
    # a second bright spot near LED 0: inside its window (6 px) or on the window's edge (10 px)
    X = np.array([0.6, 0.5, 0.0])
    ren, tracker = tracking_at(X)
    frame = ren.render(X)
    u, v = (int(round(c)) for c in ren.led_pixels(X)[0])
    frame[v - 1 : v + 2, u + offset_px : u + offset_px + 2] = 255
    det = tracker.detect(frame)
    # tracking refuses the window; the ROI and the full frame see 5 blobs: lost, nothing guessed
    assert not det.ok and det.fallback and det.n_blobs == 5


def test_close_leds_shrink_the_windows():
    # a 4 cm square: about 17 px between LEDs, windows of 2 * 8 + 1 px
    cam = facing_plane(dist=DIST)
    ren = LedFrameRenderer(cam, 0.04)
    tracker = LedTracker()
    for X in led_path(6, step_m=0.001):
        det = tracker.detect(ren.render(X))
        assert det.ok
        assert np.abs(det.points_px - ren.led_pixels(X)).max() < 0.2
    assert det.mode == "track"
    assert tracker._win is not None and tracker._win.half < LedDetectorConfig().track_half_px


def test_leds_at_the_image_edge_then_out_of_view():
    cam = facing_plane()
    ren = LedFrameRenderer(cam, SIDE)
    tracker = LedTracker()
    for x in (0.0, -0.04, -0.07):
        tracker.detect(ren.render(np.array([x, 0.5, 0.0])))
    # LEDs 1 and 2 at u = 7 px: their windows would leave the image, the ROI finds them
    for _ in range(2):
        X = np.array([-0.1, 0.5, 0.0])
        det = tracker.detect(ren.render(X))
        assert det.ok and det.mode == "roi" and not det.fallback
        assert np.abs(det.points_px - ren.led_pixels(X)).max() < 0.2
    out = tracker.detect(ren.render(np.array([-0.3, 0.5, 0.0])))     # out of view
    assert not out.ok and out.fallback and out.reason.startswith("blob_count")
    again = tracker.detect(ren.render(np.array([0.3, 0.3, 0.0])))
    assert again.ok and again.mode == "full" and not again.fallback


# -- AprilTag ----------------------------------------------------------------------------------

TAG = 0.08


def tag_setup(distorted: bool = True):
    K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
    cam = CameraModel(K=K, dist=np.array(DIST if distorted else (0.0,) * 5))
    return cam, AprilTagFrameRenderer(cam, 7, TAG, noise_std=2.0, seed=5)


def tag_view(k: int, n: int = 20, height: float = 0.6) -> np.ndarray:
    ang = 2 * math.pi * k / n
    T_wc = downward_camera_pose(0.3 + 0.05 * math.cos(ang), 0.25 + 0.05 * math.sin(ang), height, 0.2 * math.sin(ang))
    return camera_from_world(T_wc, ground_tag_pose(0.3, 0.25, 0.2))


def true_corners(cam: CameraModel, cMo: np.ndarray) -> np.ndarray:
    uv, _ = cv2.projectPoints(square_object_points(TAG), cv2.Rodrigues(cMo[:3, :3])[0], cMo[:3, 3], cam.K, cam.dist)
    return uv.reshape(4, 2)


def test_tag_tracking_matches_the_full_frame_search():
    cam, ren = tag_setup()
    tracked, full = AprilTagDetector(cam.K, cam.dist, TAG), AprilTagDetector(cam.K, cam.dist, TAG)
    modes = []
    for k in range(20):
        cMo = tag_view(k)
        img = ren.render(cMo)
        a = tracked.find(img, 7)
        b = full.detect(img)[7]
        assert a is not None and b.mode == "full"
        modes.append(a.mode)
        truth = true_corners(cam, cMo)
        assert np.abs(a.corners_px - truth).max() < 0.5
        assert np.abs(a.corners_px - b.corners_px).max() < 0.1
        assert np.linalg.norm(a.cMo[:3, 3] - cMo[:3, 3]) < 5e-3
        assert np.linalg.norm(a.cMo[:3, 3] - b.cMo[:3, 3]) < 1e-3
    assert modes[0] == "decimated" and set(modes[1:]) == {"track"}


def test_tag_lost_then_reacquired_and_reset():
    cam, ren = tag_setup(distorted=False)
    det = AprilTagDetector(cam.K, cam.dist, TAG)
    assert det.find(ren.render(tag_view(0)), 7).mode == "decimated"
    assert det.find(ren.render(tag_view(1)), 7).mode == "track"
    assert det.find(ren.render(tag_view(1)), 3) is None               # another id: not there
    away = tag_view(0)
    away[:3, 3] += [1.0, 0.0, 0.0]                                     # out of view
    assert det.find(ren.render(away), 7) is None
    back = det.find(ren.render(tag_view(2)), 7)
    assert back is not None and back.mode == "decimated"
    # a jump of half the image: the region misses, the half-resolution search finds it
    jump = tag_view(2)
    jump[:3, 3] += [0.15, 0.0, 0.0]
    j = det.find(ren.render(jump), 7)
    assert j is not None and j.mode == "decimated"
    assert np.abs(j.corners_px - true_corners(cam, jump)).max() < 0.5
    det.reset()
    assert det.find(ren.render(jump), 7).mode == "decimated"


def test_tag_too_small_for_half_resolution_uses_the_full_frame(monkeypatch):
    cam, ren = tag_setup(distorted=False)
    det = AprilTagDetector(cam.K, cam.dist, TAG)
    monkeypatch.setattr(det, "_find_decimated", lambda frame, tag_id: None)
    cMo = tag_view(3)
    got = det.find(ren.render(cMo), 7)
    assert got is not None and got.mode == "full"
    assert np.abs(got.corners_px - true_corners(cam, cMo)).max() < 0.5
    assert det.find(ren.render(tag_view(4)), 7).mode == "track"


def test_tag_tracking_close_up():
    # ACROBOT's 50 mm tag 0.15 m below the camera: about 200 px wide
    K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
    cam = CameraModel(K=K, dist=np.zeros(5))
    ren = AprilTagFrameRenderer(cam, 0, 0.05, noise_std=2.0, seed=6)
    det = AprilTagDetector(cam.K, cam.dist, 0.05)
    modes = []
    for k in range(8):
        T_wc = downward_camera_pose(0.3 + 0.002 * k, 0.25, 0.15, 0.01 * k)
        cMo = camera_from_world(T_wc, ground_tag_pose(0.3, 0.25, 0.0))
        got = det.find(ren.render(cMo), 0)
        assert got is not None
        modes.append(got.mode)
        uv, _ = cv2.projectPoints(square_object_points(0.05), cv2.Rodrigues(cMo[:3, :3])[0], cMo[:3, 3], K, cam.dist)
        assert np.abs(got.corners_px - uv.reshape(4, 2)).max() < 0.5
    assert set(modes[1:]) == {"track"}


def test_big_blobs_widen_the_windows():
    # discs of 8 px radius (17 px across): windows of 2 * 13 + 1 px
    cam = facing_plane(dist=DIST)
    ren = LedFrameRenderer(cam, SIDE, shape="disc", radius_px=8.0)
    tracker = LedTracker()
    for X in led_path(5):
        det = tracker.detect(ren.render(X))
        assert det.ok
        assert np.abs(det.points_px - ren.led_pixels(X)).max() < 0.2
    assert det.mode == "track" and tracker._win.half > LedDetectorConfig().track_half_px


def test_pose_rejects_infinite_centroids():
    from stack.errors import NonFiniteInput

    est = LedPoseEstimator(facing_plane(), SIDE)
    pts = np.array([[300.0, 200.0], [260.0, 200.0], [260.0, 240.0], [300.0, 240.0]])
    assert np.isfinite(est.estimate(pts).X).all()
    pts[1, 0] = np.inf
    with pytest.raises(NonFiniteInput):
        est.estimate(pts)


def test_ring_shaped_blob_is_refused_by_tracking_and_by_the_search():
    X = np.array([0.6, 0.5, 0.0])
    ren, tracker = tracking_at(X)
    frame = ren.render(X)
    u, v = (int(round(c)) for c in ren.led_pixels(X)[2])
    frame[v - 4 : v + 5, u - 4 : u + 5] = 12                 # LED 2 replaced by a thin ring
    cv2.circle(frame, (u, v), 6, 255, 1)
    det = tracker.detect(frame)
    assert not det.ok and det.fallback and det.reason.startswith("blob_shape")
