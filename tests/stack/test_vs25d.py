"""2.5D visual servoing: features, interaction matrix, gains, and the closed loop on ACROBOT."""

import math

import numpy as np
import pytest

from sim.experiments import run_servo25d
from stack import geometry as geo
from stack.trajectory import FeatureLine, trajectory_time
from stack.vs25d import AdaptiveGain, L_omega, adjoint, desired_features, features, interaction_matrix

CDMO = geo.homogeneous(geo.rot_xyz(np.radians([-180.0, 0.0, -180.0])), [0.0, 0.0, 0.09])


def _random_cMo(rng):
    R = geo.axis_angle_matrix(rng.normal(size=3), rng.uniform(0.2, 2.5)) @ CDMO[:3, :3]
    return geo.homogeneous(R, [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.1, 0.6)])


def test_interaction_matrix_matches_finite_differences():
    rng = np.random.default_rng(0)
    for _ in range(25):
        cMo = _random_cMo(rng)
        v = rng.normal(size=6)
        h = 1e-6
        # the camera moves with twist v (its own frame): c(t)Mo = exp(v t)^-1 cMo
        s = lambda t: features(geo.inv_homogeneous(geo.se3_exp(v, t)) @ cMo, CDMO)
        num = (s(h) - s(-h)) / (2 * h)
        np.testing.assert_allclose(interaction_matrix(cMo, CDMO) @ v, num, atol=1e-6)


def test_printed_sign_of_eq12_is_wrong():
    """The erratum: with -theta/2 the third row of L_w no longer matches the derivative."""
    rng = np.random.default_rng(1)
    worst = 0.0
    for _ in range(10):
        R = geo.axis_angle_matrix(rng.normal(size=3), rng.uniform(0.5, 2.5))
        w = rng.normal(size=3)
        h = 1e-6
        num = (geo.theta_u(R @ geo.axis_angle_matrix(w, h * np.linalg.norm(w)))
               - geo.theta_u(R @ geo.axis_angle_matrix(w, -h * np.linalg.norm(w)))) / (2 * h)
        np.testing.assert_allclose(L_omega(R) @ w, num, atol=1e-6)
        tu = geo.theta_u(R)
        th = np.linalg.norm(tu)
        U = geo.skew(tu / th)
        sinc = lambda x: math.sin(x) / x
        printed = np.eye(3) - th / 2 * U + (1 - sinc(th) / sinc(th / 2) ** 2) * U @ U
        worst = max(worst, np.abs(printed @ w - num).max())
    assert worst > 0.1


def test_features_vanish_at_the_goal():
    s = features(CDMO, CDMO)
    np.testing.assert_allclose(s, desired_features(CDMO), atol=1e-12)
    Ls = interaction_matrix(CDMO, CDMO)
    assert np.linalg.matrix_rank(Ls) == 6


def test_adjoint_maps_camera_to_platform_twist():
    rng = np.random.default_rng(2)
    pTc = geo.homogeneous(geo.axis_angle_matrix(rng.normal(size=3), 1.0), rng.normal(size=3) * 0.1)
    v_c = rng.normal(size=6)
    h = 1e-6
    # camera moves by v_c in its frame; the platform (rigidly attached) moves by pTc exp(v_c t) cTp
    T = lambda t: pTc @ geo.se3_exp(v_c, t) @ geo.inv_homogeneous(pTc)
    dT = (T(h) - T(-h)) / (2 * h)
    v_p = np.array([dT[0, 3], dT[1, 3], dT[2, 3], dT[2, 1], dT[0, 2], dT[1, 0]])
    np.testing.assert_allclose(adjoint(pTc) @ v_c, v_p, atol=1e-7)


def test_adaptive_gain_eq34_corrected():
    g = AdaptiveGain(2.0, 0.4, 30.0)
    assert g(0.0) == pytest.approx(2.0)
    assert g(1e3) == pytest.approx(0.4)
    h = 1e-7
    assert (g(h) - g(0.0)) / h == pytest.approx(-30.0, rel=1e-4)   # slope at 0 is -slope_0 (decreasing)


def test_feature_line_goes_to_the_goal():
    s0, s1 = np.arange(6.0), np.zeros(6)
    line = FeatureLine(s0, s1, 4.0)
    np.testing.assert_allclose(line.sample(0.0)[0], s0)
    np.testing.assert_allclose(line.sample(2.0)[0], 0.5 * s0)
    np.testing.assert_allclose(line.sample(4.0)[0], s1)
    np.testing.assert_allclose(line.sample(5.0)[1], 0.0)
    assert trajectory_time(s0 - s1, np.ones(6)) == pytest.approx(5.0)


@pytest.mark.parametrize("controller", ["vs25d", "vs25d-tracking"])
def test_servo25d_unperturbed_converges_on_straight_lines(acrobot, controller):
    classic = run_servo25d(acrobot, "vs25d", "none")
    res = classic if controller == "vs25d" else run_servo25d(acrobot, controller, "none",
                                                             t_full=classic.duration_s)
    assert res.converged and res.final_error < acrobot.config["control"]["vs25d"]["threshold"]
    assert res.space_max_m < 0.01 and res.image_max_px < 10.0     # zake2020 VI-D, no perturbation
    assert res.space_mean_m < 0.002


def test_tracking_beats_classic_under_v1(acrobot):
    classic = run_servo25d(acrobot, "vs25d", "V1")
    track = run_servo25d(acrobot, "vs25d-tracking", "V1", t_full=classic.duration_s)
    assert classic.converged and track.converged
    # zake2020 VI-D: at least 3 times smaller deviations with trajectory tracking
    assert classic.image_mean_px > 3.0 * track.image_mean_px
    assert classic.space_max_m > 3.0 * track.space_max_m
    assert classic.space_mean_m > 3.0 * track.space_mean_m


def test_tag_setup_from_the_config_and_a_clear_error_without_it(acrobot, tmp_path):
    import re

    from stack import geometry as geo
    from stack import robot as robot_mod
    from stack.errors import ConfigError
    from stack.vs25d import tag_setup
    t = tag_setup(acrobot)
    # zake2020 VI-D: the desired pose puts the tag 9 cm in front of the camera, facing it
    np.testing.assert_allclose(t.cdMo[:3, 3], [0.0, 0.0, 0.09])
    np.testing.assert_allclose(t.cdMo[:3, :3], geo.rot_xyz(np.radians([-180.0, 0.0, -180.0])), atol=1e-12)
    # X_init closes the loop base -> platform -> camera -> tag
    bTp = geo.pose_vector_to_matrix(t.X_init)
    np.testing.assert_allclose(bTp @ t.pTc @ t.cMo_init, t.bTo, atol=1e-9)
    src = open(acrobot.source).read()
    cut = re.sub(r"^desired_tag_pose_m_deg = .*$", "", src, flags=re.M)
    p = tmp_path / "acrobot.toml"
    p.write_text(cut)
    with pytest.raises(ConfigError, match="control.vs25d.desired_tag_pose_m_deg"):
        tag_setup(robot_mod.load(p))
