"""Tests of icmplan.kinematics against identities derived by hand from paper eqs. 1–25.

Expected values come from the geometry written out in the tests (contact point = axis +
d·(sin s, −cos s), eqs. 13–14; rigid-body velocity of a point, eqs. 15–17), not from a second
call into the code under test.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from conftest import (
    TEST_LIMITS,
    angle_mod_pi,
    angles,
    make_platform,
    platforms,
    random_platform,
    twists,
    wrap_to_pi,
)
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from icmplan import Limits, Platform
from icmplan.kinematics import (
    SINGULAR_SPEED,
    axis_velocities,
    clamp_command,
    drive_command,
    estimate_twist,
    icm_to_twist,
    integrate_poses,
    planar_icm,
    polar_icm,
    scaled_twist,
    setpoint_jacobian,
    steering_directions,
    twist_to_icm,
    unscaled_twist,
    wheel_icm,
    wheel_rates,
    wheel_setpoints,
)

PI = math.pi
COB = Platform.care_o_bot_3()
FAST = settings(max_examples=60, deadline=None)


# --------------------------------------------------------------------------- hand-written geometry
def contact_points(platform: Platform, steer: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. 13–14: contact point = steering axis + d·(sin s, −cos s)."""
    xy, d = platform.axes, platform.offsets
    return xy[:, 0] + d * np.sin(steer), xy[:, 1] - d * np.cos(steer)


def point_velocity(twist: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Eqs. 15–16: velocity of the platform point (px, py), shape (..., W, 2)."""
    t = np.asarray(twist, dtype=float)
    vx, vy, w = t[..., 0:1], t[..., 1:2], t[..., 2:3]
    return np.stack([vx - w * py, vy + w * px], axis=-1)


def _flat(x: ca.DM) -> np.ndarray:
    """A CasADi DM as a flat numpy array."""
    return np.asarray(x, dtype=float).ravel()


def rolling_velocity(steer: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Velocity a wheel commands: speed along (cos s, sin s), shape (..., W, 2)."""
    return np.stack([speed * np.cos(steer), speed * np.sin(steer)], axis=-1)


# --------------------------------------------------------------------------- twist <-> ICM
@pytest.mark.parametrize(
    ("twist", "d_max", "icm"),
    [
        ((1.0, 0.0, 0.0), 0.3, (1.0, 0.0, 0.0)),
        ((0.0, 2.0, 0.0), 0.3, (2.0, PI / 2, 0.0)),
        ((-3.0, 0.0, 0.0), 0.3, (3.0, PI, 0.0)),
        ((3.0, -4.0, 0.0), 0.3, (5.0, math.atan2(-4.0, 3.0), 0.0)),
        ((0.0, 0.0, 2.0), 0.5, (1.0, 0.0, PI / 2)),  # rho = |omega|·d_max
        ((0.0, 0.0, -2.0), 0.5, (1.0, 0.0, -PI / 2)),
        # |v| = √2, omega·d_max = 2√2·0.5 = √2: rho = 2, theta = atan(1) = pi/4
        ((1.0, 1.0, 2.0 * math.sqrt(2.0)), 0.5, (2.0, PI / 4, PI / 4)),
        ((0.0, 0.0, 0.0), 0.3, (0.0, 0.0, 0.0)),
    ],
)
def test_twist_to_icm_hand_values(twist: tuple, d_max: float, icm: tuple) -> None:
    np.testing.assert_allclose(twist_to_icm(np.array(twist), d_max), icm, atol=1e-15)
    np.testing.assert_allclose(icm_to_twist(np.array(icm), d_max), twist, atol=1e-15)


def test_round_trip_vectorised_over_leading_dims() -> None:
    rng = np.random.default_rng(1)
    t = rng.normal(size=(4, 5, 3))
    icm = twist_to_icm(t, 0.37)
    assert icm.shape == (4, 5, 3)
    rho, phi, theta = icm[..., 0], icm[..., 1], icm[..., 2]
    assert np.all(rho >= 0)
    assert np.all(np.abs(phi) <= PI) and np.all(np.abs(theta) <= PI / 2)
    np.testing.assert_allclose(rho, np.linalg.norm(t * [1, 1, 0.37], axis=-1), rtol=1e-14)
    np.testing.assert_allclose(icm_to_twist(icm, 0.37), t, rtol=1e-13, atol=1e-15)


@FAST
@given(twists(), st.floats(0.05, 2.0))
def test_round_trip_property(twist: np.ndarray, d_max: float) -> None:
    back = icm_to_twist(twist_to_icm(twist, d_max), d_max)
    tol = 1e-13 * (1.0 + np.abs(twist).max())
    np.testing.assert_allclose(scaled_twist(back, d_max), scaled_twist(twist, d_max), atol=tol)


@FAST
@given(st.floats(0.01, 2.0), st.floats(-PI, PI), st.floats(-1.5, 1.5))
def test_negative_rho_is_the_reversed_twist(rho: float, phi: float, theta: float) -> None:
    """−t* has the same length, azimuth phi + pi and elevation −theta."""
    d_max = 0.3
    fwd = icm_to_twist(np.array([rho, phi, theta]), d_max)
    rev = icm_to_twist(np.array([-rho, phi, theta]), d_max)
    np.testing.assert_allclose(rev, -fwd, atol=1e-15)
    back = twist_to_icm(rev, d_max)
    assert back[0] == pytest.approx(rho, rel=1e-12)
    assert abs(wrap_to_pi(back[1] - (phi + PI))) < 1e-9
    assert back[2] == pytest.approx(-theta, abs=1e-12)


def test_scaled_twist_and_unscaled() -> None:
    np.testing.assert_allclose(scaled_twist(np.array([1.0, 2.0, 3.0]), 0.5), [1.0, 2.0, 1.5])
    t = np.arange(12.0).reshape(2, 2, 3)
    ts = scaled_twist(t, 0.25)
    assert ts.shape == (2, 2, 3)
    np.testing.assert_array_equal(ts[..., 2], t[..., 2] * 0.25)
    np.testing.assert_array_equal(ts[..., :2], t[..., :2])
    np.testing.assert_allclose(unscaled_twist(ts, 0.25), t)
    # rho is the length of the scaled twist (eq. 7)
    np.testing.assert_allclose(twist_to_icm(t, 0.25)[..., 0], np.linalg.norm(ts, axis=-1))


def test_bad_shapes_raise() -> None:
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        twist_to_icm(np.zeros((4, 2)), 0.3)
    with pytest.raises(ValueError, match="3-vector"):
        icm_to_twist(ca.SX.sym("x", 2), 0.3)


def test_planar_and_polar_icm_hand_values() -> None:
    # vx = 1, omega = 0.5: turning left about the point 2 m to the left (eq. 2)
    np.testing.assert_allclose(planar_icm(np.array([1.0, 0.0, 0.5])), [0.0, 2.0])
    np.testing.assert_allclose(planar_icm(np.array([0.0, 1.0, 0.5])), [-2.0, 0.0])
    # eq. 4: r = |v|/omega (signed), phi = atan2(vx, −vy)
    np.testing.assert_allclose(polar_icm(np.array([1.0, 0.0, 0.5])), [2.0, PI / 2])
    np.testing.assert_allclose(polar_icm(np.array([1.0, 0.0, -0.5])), [-2.0, PI / 2])
    assert np.all(np.isinf(planar_icm(np.array([1.0, 0.0, 0.0]))[1:]))


# --------------------------------------------------------------------------- the paper's claim
def test_theta_bounded_while_planar_icm_diverges() -> None:
    """Paper §III-B / Fig. 8: omega crosses zero with translation (0.5, 0.2) m/s.

    theta = atan(omega·d/|v|) has slope ≤ d/|v|, so a step of 1e-3 rad/s in omega moves it by
    at most 0.2991/0.5385·1e-3 = 5.6e-4 rad; rho is 1-Lipschitz in omega·d (≤ 3.0e-4 m/s per
    step). The planar ICM y = vx/omega is ±500 m one step either side of zero.
    """
    d_max = COB.d_max
    omega = np.linspace(-1.0, 1.0, 2001)
    t = np.stack([np.full_like(omega, 0.5), np.full_like(omega, 0.2), omega], axis=-1)
    icm = twist_to_icm(t, d_max)
    vt = math.hypot(0.5, 0.2)
    assert np.all(np.abs(icm[:, 2]) <= PI / 2)
    assert np.max(np.abs(np.diff(icm[:, 2]))) <= d_max / vt * 1e-3 * (1 + 1e-9)
    assert np.max(np.abs(np.diff(icm[:, 0]))) <= d_max * 1e-3 * (1 + 1e-9)
    np.testing.assert_allclose(icm[:, 1], math.atan2(0.2, 0.5))
    assert icm[1000, 2] == 0.0  # omega = 0 exactly: theta = 0, nothing special

    xy = planar_icm(t)
    assert np.isinf(xy[1000, 1])
    assert xy[999, 1] == pytest.approx(-500.0) and xy[1001, 1] == pytest.approx(500.0)
    finite = np.isfinite(xy).all(axis=-1)
    assert np.max(np.abs(np.diff(xy[finite, 1]))) > 999.0

    # and the wheels follow continuously, each step seeded by the previous setpoint
    steer = np.zeros(COB.n_wheels)
    path = []
    for q in icm:
        steer, _ = wheel_setpoints(COB, q, steer)
        path.append(steer)
    assert np.max(np.abs(np.diff(np.array(path), axis=0))) < 5e-3


# --------------------------------------------------------------------------- wheel setpoints
@FAST
@given(platforms(), twists(), st.data())
def test_setpoints_roll_without_side_slip(
    platform: Platform, twist: np.ndarray, data: st.DataObject
) -> None:
    """The commanded wheel velocity equals the rigid-body velocity at the chosen branch's
    contact point (eqs. 13–16, 22), and the branch is the one nearest the measured angle."""
    meas = data.draw(angles(platform.n_wheels))
    steer, speed = wheel_setpoints(platform, twist_to_icm(twist, platform.d_max), meas)
    assert steer.shape == speed.shape == (platform.n_wheels,)
    cx, cy = contact_points(platform, steer)
    # branch: s0 + k·pi nearest the measured angle (eq. 23, unwrapped)
    xy = platform.axes
    ax, ay = twist[0] - xy[:, 1] * twist[2], twist[1] + xy[:, 0] * twist[2]
    # A steering axis moving at most SINGULAR_SPEED counts as still (its angle undefined, the
    # measured one kept): there the wheel misses the rigid motion by that axis speed at most.
    singular = np.hypot(ax, ay) <= SINGULAR_SPEED
    err = np.abs(rolling_velocity(steer, speed) - point_velocity(twist, cx, cy))
    assert np.all(err <= np.where(singular, SINGULAR_SPEED, 0.0)[:, None] + 1e-12)
    moving = np.hypot(ax, ay) > 1e-6
    k = (steer - np.arctan2(ay, ax)) / PI
    np.testing.assert_allclose(k[moving], np.round(k[moving]), atol=1e-9)
    assert np.all(np.abs(steer - meas) <= PI / 2 + 1e-9)


@FAST
@given(platforms(), st.floats(-PI, PI), st.floats(0.01, 1.5), st.data())
def test_pure_translation_parallel_wheels_equal_speeds(
    platform: Platform,
    phi: float,
    u: float,
    data: st.DataObject,
) -> None:
    meas = data.draw(angles(platform.n_wheels))
    steer, speed = wheel_setpoints(platform, np.array([u, phi, 0.0]), meas)
    assert np.all(angle_mod_pi(steer, phi) < 1e-12)  # all parallel to the motion
    np.testing.assert_allclose(np.abs(speed), u, rtol=1e-12)  # equal speeds
    np.testing.assert_allclose(speed * np.cos(steer), u * math.cos(phi), atol=1e-12)
    np.testing.assert_allclose(speed * np.sin(steer), u * math.sin(phi), atol=1e-12)


@FAST
@given(platforms(), st.floats(0.05, 3.0), st.booleans(), st.data())
def test_turn_in_place_tangent_wheels(
    platform: Platform, rate: float, ccw: bool, data: st.DataObject
) -> None:
    """Wheels tangent to their circle about the origin; speed ω·r_c at the contact point.

    Along the tangent (−y, x)/r the axis moves at ω·r. On that branch the contact point
    axis + d·(sin s, −cos s) = axis + d·(x, y)/r lies at radius r + d: speed ω·r + ω·d. On
    the other branch it lies at r − d and rolls backwards: speed −ω·r + ω·d.
    """
    xy = platform.axes
    r = np.hypot(xy[:, 0], xy[:, 1])
    assume(r.min() > 0.01)
    omega = rate if ccw else -rate
    meas = data.draw(angles(platform.n_wheels))
    icm = twist_to_icm(np.array([0.0, 0.0, omega]), platform.d_max)
    steer, speed = wheel_setpoints(platform, icm, meas)
    tangent = np.arctan2(xy[:, 0], -xy[:, 1])
    assert np.all(angle_mod_pi(steer, tangent) < 1e-9)
    forward = np.round(np.cos(steer - tangent))  # +1 along (−y, x), −1 against it
    d = platform.offsets
    np.testing.assert_allclose(speed, omega * (forward * r + d), atol=1e-12)
    cx, cy = contact_points(platform, steer)
    outside = r > d  # where the contact point stays on the axis's side of the origin
    np.testing.assert_allclose(
        speed[outside], (forward * omega * np.hypot(cx, cy))[outside], atol=1e-12
    )
    # The other branch (measured angle half a turn away) has the other speed: ±ω·r + ω·d.
    steer2, speed2 = wheel_setpoints(platform, icm, steer + PI)
    np.testing.assert_allclose(steer2, steer + PI, atol=1e-12)
    np.testing.assert_allclose(speed2, omega * (-forward * r + d), atol=1e-12)
    np.testing.assert_allclose(speed + speed2, 2.0 * omega * d, atol=1e-12)


@FAST
@given(platforms(), st.floats(0.05, 3.0), st.booleans(), st.data())
def test_icm_on_a_steering_axis(
    platform: Platform, rate: float, ccw: bool, data: st.DataObject
) -> None:
    """ICM at axis i (vx = ω·y_i, vy = −ω·x_i, eq. 2): that axis stands still, the wheel keeps
    its measured angle and its contact point circles the axis at ω·d_i; the other wheels
    point across the line to axis i."""
    omega = rate if ccw else -rate
    i = data.draw(st.integers(0, platform.n_wheels - 1))
    meas = data.draw(angles(platform.n_wheels))
    xi, yi = platform.axes[i]
    icm = twist_to_icm(np.array([omega * yi, -omega * xi, omega]), platform.d_max)
    steer, speed = wheel_setpoints(platform, icm, meas)
    assert steer[i] == meas[i]
    assert speed[i] == pytest.approx(omega * platform.offsets[i], abs=1e-12)
    centred = make_platform(platform.axes, 0.0, d_max=platform.d_max)
    steer_c, speed_c = wheel_setpoints(centred, icm, meas)
    assert steer_c[i] == meas[i] and abs(speed_c[i]) < 1e-12
    others = np.arange(platform.n_wheels) != i
    rel = platform.axes - platform.axes[i]
    across = np.arctan2(rel[:, 0], -rel[:, 1])
    assert np.all(angle_mod_pi(steer[others], across[others]) < 1e-9)


def test_measured_angle_wraps_continuously() -> None:
    """Measured 7.0 rad (just past 2·pi); translation at 0.5 m/s.

    phi = 0.3: candidates 0.3 + 2pi = 6.583 (|Δ| = 0.417) → speed +0.5.
    phi = 2.0: 2 + pi = 5.142 (|Δ| 1.858) vs 2 + 2pi = 8.283 (|Δ| 1.283) → 8.283, +0.5.
    phi = −1.0: −1 + 2pi = 5.283 (|Δ| 1.717) vs −1 + 3pi = 8.425 (|Δ| 1.425) → 8.425, −0.5.
    """
    meas = np.full(COB.n_wheels, 7.0)
    for phi, expect_steer, expect_speed in (
        (0.3, 0.3 + 2 * PI, 0.5),
        (2.0, 2.0 + 2 * PI, 0.5),
        (-1.0, -1.0 + 3 * PI, -0.5),
    ):
        steer, speed = wheel_setpoints(COB, np.array([0.5, phi, 0.0]), meas)
        np.testing.assert_allclose(steer, expect_steer, atol=1e-12)
        np.testing.assert_allclose(speed, expect_speed, atol=1e-12)


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_steering_stays_unwrapped_over_three_turns(direction: float) -> None:
    phis = direction * np.linspace(0.0, 6 * PI, 601)
    steer = np.zeros(COB.n_wheels)
    path = []
    for phi in phis:
        steer, _ = wheel_setpoints(COB, np.array([0.5, phi, 0.2]), steer)
        path.append(steer)
    p = np.array(path)
    assert np.max(np.abs(np.diff(p, axis=0))) < 0.1  # no jumps by pi or 2pi
    assert np.all(np.abs(p[-1] - p[0] - direction * 6 * PI) < 0.5)


@FAST
@given(platforms(), st.floats(-PI, PI), st.floats(-PI / 2, PI / 2), st.data())
def test_standstill_keeps_measured_angles(
    platform: Platform, phi: float, theta: float, data: st.DataObject
) -> None:
    meas = data.draw(angles(platform.n_wheels))
    steer, speed = wheel_setpoints(platform, np.array([0.0, phi, theta]), meas)
    np.testing.assert_array_equal(steer, meas)
    np.testing.assert_array_equal(speed, 0.0)


@FAST
@given(platforms(), st.floats(0.01, 1.0), st.sampled_from([PI / 2, -PI / 2]), st.data())
def test_pure_rotation_ignores_phi(
    platform: Platform, rho: float, theta: float, data: st.DataObject
) -> None:
    meas = data.draw(angles(platform.n_wheels))
    ref = wheel_setpoints(platform, np.array([rho, 0.0, theta]), meas)
    # A measured angle exactly between the two branches is a tie that rounding may break
    # either way; away from ties the choice is unique.
    assume(np.all(np.abs(np.abs(ref[0] - meas) - PI / 2) > 1e-9))
    # theta = ±pi/2 in floating point leaves a translation of ~1e-17·rho; a steering axis
    # within 1e-3 m of the rotation centre turns that into a visible angle (ill-conditioned
    # geometry, not a phi dependence).
    assume(np.all(np.hypot(platform.axes[:, 0], platform.axes[:, 1]) > 1e-3))
    for phi in (-3.0, -1.0, 0.5, 2.0, PI):
        got = wheel_setpoints(platform, np.array([rho, phi, theta]), meas)
        np.testing.assert_allclose(got[0], ref[0], atol=1e-12)
        np.testing.assert_allclose(got[1], ref[1], atol=1e-12)


def test_wheel_setpoints_vectorised_over_leading_dims() -> None:
    rng = np.random.default_rng(2)
    p = random_platform(rng, 5)
    icm = twist_to_icm(rng.normal(size=(2, 3, 3)), p.d_max)
    meas = rng.uniform(-7, 7, size=(2, 3, 5))
    steer, speed = wheel_setpoints(p, icm, meas)
    assert steer.shape == speed.shape == (2, 3, 5)
    for j in np.ndindex(2, 3):
        s1, v1 = wheel_setpoints(p, icm[j], meas[j])
        np.testing.assert_array_equal(steer[j], s1)
        np.testing.assert_array_equal(speed[j], v1)
    # one measured vector broadcast against a batch of ICMs
    s2, _ = wheel_setpoints(p, icm, meas[0, 0])
    assert s2.shape == (2, 3, 5)


def test_care_o_bot_turn_in_place_branches() -> None:
    """Care-O-bot 3, omega = 0.5 rad/s, every wheel measured at 0.

    Wheel fl: axis (0.235, 0.185), r = sqrt(0.235² + 0.185²) = sqrt(0.08945) = 0.299082 m.
    Axis velocity ω·(−y, x) = (−0.0925, 0.1175) m/s, s0 = atan2(0.1175, −0.0925)
    = pi − atan(0.1175/0.0925) = pi − 0.903888 = 2.237705 rad. Candidates s0 + k·pi nearest 0:
    s0 − pi = −0.903888 (|Δ| = 0.90) beats s0 (|Δ| = 2.24). That branch rolls against the
    axis velocity and its contact point sits d inside the axis circle (radius r − d), so
    speed = −ω·r + ω·d = −0.5·0.299082 + 0.5·0.022 = −0.149541 + 0.011 = −0.138541 m/s.
    The other branch would give +ω·r + ω·d = +0.160541 m/s (radius r + d).
    By symmetry bl: s0 = atan2(−0.1175, −0.0925) = −2.237705, +pi → +0.903888, −0.138541;
    br: s0 = atan2(−0.1175, 0.0925) = −0.903888 itself, +0.160541; fr: +0.903888, +0.160541.
    """
    icm = twist_to_icm(np.array([0.0, 0.0, 0.5]), COB.d_max)
    s0, axis_speed = steering_directions(COB, icm)
    np.testing.assert_allclose(s0, [2.237705, -2.237705, -0.903888, 0.903888], atol=1e-6)
    np.testing.assert_allclose(axis_speed, 0.149541, atol=1e-6)
    steer, speed = wheel_setpoints(COB, icm, np.zeros(4))
    np.testing.assert_allclose(steer, [-0.903888, 0.903888, -0.903888, 0.903888], atol=1e-6)
    np.testing.assert_allclose(speed, [-0.138541, -0.138541, 0.160541, 0.160541], atol=1e-6)
    # fl's other branch (measured near s0)
    steer2, speed2 = wheel_setpoints(COB, icm, np.full(4, 2.0))
    assert steer2[0] == pytest.approx(2.237705, abs=1e-6)
    assert speed2[0] == pytest.approx(0.160541, abs=1e-6)
    ax, ay = axis_velocities(COB, np.array([0.0, 0.0, 0.5]))
    np.testing.assert_allclose([ax[0], ay[0]], [-0.0925, 0.1175], rtol=1e-12)


# --------------------------------------------------------------------------- least-squares inverse
@settings(max_examples=100, deadline=None)
@given(platforms(), twists(), st.data())
def test_estimate_twist_inverts_setpoints(
    platform: Platform, twist: np.ndarray, data: st.DataObject
) -> None:
    meas = data.draw(angles(platform.n_wheels))
    steer, speed = wheel_setpoints(platform, twist_to_icm(twist, platform.d_max), meas)
    est, residual = estimate_twist(platform, steer, speed)
    assert residual < 1e-9
    d = platform.d_max
    np.testing.assert_allclose(scaled_twist(est, d), scaled_twist(twist, d), atol=1e-9)


def test_estimate_twist_vectorised() -> None:
    rng = np.random.default_rng(3)
    p = random_platform(rng, 4)
    t = rng.normal(size=(50, 3))
    steer, speed = wheel_setpoints(p, twist_to_icm(t, p.d_max), rng.uniform(-7, 7, (50, 4)))
    est, residual = estimate_twist(p, steer.reshape(5, 10, 4), speed.reshape(5, 10, 4))
    assert est.shape == (5, 10, 3) and residual.shape == (5, 10)
    np.testing.assert_allclose(est.reshape(50, 3), t, atol=1e-9)
    assert residual.max() < 1e-9


def test_misaligned_wheel_gives_positive_residual() -> None:
    """Care-O-bot driving straight at 0.5 m/s: all wheels s = 0, v = 0.5. Turning the fl
    wheel by 0.1 rad asks for 0.5·sin(0.1) = 0.05 m/s sideways at one wheel; no rigid motion
    agrees, so the residual is positive (of the order of that mismatch)."""
    steer, speed = np.zeros(4), np.full(4, 0.5)
    est, residual = estimate_twist(COB, steer, speed)
    assert residual < 1e-12
    np.testing.assert_allclose(est, [0.5, 0.0, 0.0], atol=1e-12)
    bad = steer.copy()
    bad[0] = 0.1
    _, residual = estimate_twist(COB, bad, speed)
    assert 0.005 < residual < 0.05
    # all four turned together is consistent again (translation at 0.1 rad)
    _, residual = estimate_twist(COB, np.full(4, 0.1), speed)
    assert residual < 1e-12
    # a wrong speed on one wheel is a mismatch too
    _, residual = estimate_twist(COB, steer, np.array([0.6, 0.5, 0.5, 0.5]))
    assert residual > 0.01


# --------------------------------------------------------------------------- wheel ICM (eqs. 18–20)
@FAST
@given(platforms(), twists(), st.data())
def test_wheel_icm_back_transforms_to_contact_point_velocity(
    platform: Platform,
    twist: np.ndarray,
    data: st.DataObject,
) -> None:
    """Eqs. 18–20 then 10–12 give the rigid-body velocity at the contact point (eqs. 13–17),
    for any steering angles; at the setpoint angles eq. 19 is the steering direction mod pi."""
    n = platform.n_wheels
    d_max = platform.d_max
    icm = twist_to_icm(twist, d_max)
    any_steer = data.draw(angles(n))
    for steer in (any_steer, wheel_setpoints(platform, icm, any_steer)[0]):
        w_icm = wheel_icm(platform, icm, steer)
        assert w_icm.shape == (n, 3)
        assert np.all(w_icm[:, 0] >= 0)
        back = icm_to_twist(w_icm, d_max)
        cx, cy = contact_points(platform, steer)
        np.testing.assert_allclose(back[:, :2], point_velocity(twist, cx, cy), atol=1e-12)
        np.testing.assert_allclose(back[:, 2] * d_max, twist[2] * d_max, atol=1e-12)
    v = point_velocity(twist, cx, cy)
    moving = np.hypot(v[:, 0], v[:, 1]) > 1e-6
    assert np.all(angle_mod_pi(w_icm[moving, 1], steer[moving]) < 1e-6)


def test_wheel_icm_vectorised() -> None:
    rng = np.random.default_rng(4)
    p = random_platform(rng, 3)
    icm = twist_to_icm(rng.normal(size=(7, 3)), p.d_max)
    steer = rng.uniform(-4, 4, (7, 3))
    w = wheel_icm(p, icm, steer)
    assert w.shape == (7, 3, 3)
    np.testing.assert_allclose(w[5], wheel_icm(p, icm[5], steer[5]))


# --------------------------------------------------------------------------- Jacobians (eq. 25)
@FAST
@given(platforms(), twists(), twists(), st.data())
def test_jacobian_matches_central_differences(
    platform: Platform,
    twist: np.ndarray,
    rate: np.ndarray,
    data: st.DataObject,
) -> None:
    d_max = platform.d_max
    icm = twist_to_icm(twist, d_max)
    xy = platform.axes
    axis_speed = np.hypot(twist[0] - xy[:, 1] * twist[2], twist[1] + xy[:, 0] * twist[2])
    assume(icm[0] > 0.1 and axis_speed.min() > 0.05 and abs(icm[2]) < 1.5)
    steer, _ = wheel_setpoints(platform, icm, data.draw(angles(platform.n_wheels)))
    q = rate / np.linalg.norm(rate) if np.linalg.norm(rate) > 0 else np.array([1.0, 0, 0])
    h = 1e-6
    sp, vp = wheel_setpoints(platform, icm + h * q, steer)
    sm, vm = wheel_setpoints(platform, icm - h * q, steer)
    steer_rate, speed_rate = wheel_rates(platform, icm, q, steer)
    np.testing.assert_allclose(steer_rate, (sp - sm) / (2 * h), rtol=1e-5, atol=1e-6)
    # FD moves the steering too; AD holds it: equal because ∂v/∂s = 0 on the constraint
    np.testing.assert_allclose(speed_rate, (vp - vm) / (2 * h), rtol=1e-5, atol=1e-6)
    ds, dv = setpoint_jacobian(platform)(icm, steer)
    assert ds.shape == dv.shape == (platform.n_wheels, 3)


def test_wheel_rates_pure_translation_hand_values() -> None:
    """At theta = 0, phi = 0.4, rho = 0.5: every wheel rolls along phi, so phi_dot turns every
    wheel at phi_dot and rho_dot changes every speed by ±rho_dot. theta_dot adds omega =
    rho·theta_dot/d_max, which adds ω·(−y_i, x_i) to axis i: the steering turns at
    (x_i·cos phi + y_i·sin phi)·theta_dot/d_max."""
    phi = 0.4
    icm = np.array([0.5, phi, 0.0])
    steer, speed = wheel_setpoints(COB, icm, np.array([0.0, 0.0, PI, PI]))
    sign = np.sign(speed)
    np.testing.assert_array_equal(sign, [1, 1, -1, -1])
    s_rate, v_rate = wheel_rates(COB, icm, [0.2, 0.3, 0.0], steer)
    np.testing.assert_allclose(s_rate, 0.3, atol=1e-12)
    np.testing.assert_allclose(v_rate, 0.2 * sign, atol=1e-12)
    s_rate, _ = wheel_rates(COB, icm, [0.0, 0.0, 0.7], steer)
    x, y = COB.axes[:, 0], COB.axes[:, 1]
    np.testing.assert_allclose(
        s_rate, (x * math.cos(phi) + y * math.sin(phi)) * 0.7 / COB.d_max, atol=1e-12
    )


def test_wheel_rates_from_standstill_are_finite() -> None:
    """At rho = 0 the direction of each wheel still follows (phi, theta): starting to roll along
    phi = 0.4 at rho_dot = 0.2 with phi_dot = 0.3 turns every wheel at 0.3 rad/s and speeds it
    up at cos(phi − s)·rho_dot = 0.2 m/s² (s = phi). The same as the limit rho -> 0+."""
    icm = np.array([0.0, 0.4, 0.0])
    steer = np.full(4, 0.4)
    s_rate, v_rate = wheel_rates(COB, icm, [0.2, 0.3, 0.0], steer)
    np.testing.assert_allclose(s_rate, 0.3, atol=1e-12)
    np.testing.assert_allclose(v_rate, 0.2, atol=1e-12)
    s_small, v_small = wheel_rates(COB, [1e-9, 0.4, 0.0], [0.2, 0.3, 0.0], steer)
    np.testing.assert_allclose(s_rate, s_small, atol=1e-12)
    np.testing.assert_allclose(v_rate, v_small, atol=1e-12)
    # with theta moving too, still finite (the rho column of ds/dicm is zero)
    ds, _ = setpoint_jacobian(COB)(icm, steer)
    assert np.all(np.isfinite(np.asarray(ds))) and np.all(np.asarray(ds)[:, 0] == 0.0)


def test_wheel_rates_undefined_on_a_steering_axis() -> None:
    """ICM on the fl steering axis: that wheel's direction, hence its rate, is undefined (NaN,
    documented); the other wheels' rates are finite."""
    x, y = COB.axes[0]
    icm = twist_to_icm(np.array([0.5 * y, -0.5 * x, 0.5]), COB.d_max)
    steer, _ = wheel_setpoints(COB, icm, np.zeros(4))
    s_rate, v_rate = wheel_rates(COB, icm, [0.0, 0.1, 0.1], steer)
    assert np.isnan(s_rate[0]) and np.all(np.isfinite(s_rate[1:]))
    assert np.all(np.isfinite(v_rate))


# --------------------------------------------------------------------------- numpy == CasADi
@settings(max_examples=25, deadline=None)
@given(platforms(), twists(), st.data())
def test_numpy_and_casadi_agree(platform: Platform, twist: np.ndarray, data: st.DataObject) -> None:
    n = platform.n_wheels
    d_max = platform.d_max
    meas = data.draw(angles(n))
    rate = data.draw(angles(n, -5.0, 5.0))
    t_sym = ca.SX.sym("t", 3)
    i_sym = ca.SX.sym("icm", 3)
    m_sym = ca.SX.sym("meas", n)
    v_sym = ca.SX.sym("v", n)
    r_sym = ca.SX.sym("r", n)
    f_icm = ca.Function("f_icm", [t_sym], [twist_to_icm(t_sym, d_max)])
    f_twist = ca.Function("f_twist", [i_sym], [icm_to_twist(i_sym, d_max)])
    f_set = ca.Function("f_set", [i_sym, m_sym], list(wheel_setpoints(platform, i_sym, m_sym)))
    f_drive = ca.Function("f_drive", [v_sym, r_sym], [drive_command(platform, v_sym, r_sym)])
    f_scaled = ca.Function("f_scaled", [t_sym], [scaled_twist(t_sym, d_max)])

    icm = twist_to_icm(twist, d_max)
    np.testing.assert_allclose(_flat(f_icm(twist)), icm, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(
        _flat(f_twist(icm)), icm_to_twist(icm, d_max), rtol=1e-14, atol=1e-15
    )
    np.testing.assert_allclose(_flat(f_scaled(twist)), scaled_twist(twist, d_max))
    steer, speed = wheel_setpoints(platform, icm, meas)
    s_ca, v_ca = f_set(icm, meas)
    np.testing.assert_allclose(_flat(s_ca), steer, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(_flat(v_ca), speed, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(
        _flat(f_drive(speed, rate)), drive_command(platform, speed, rate), rtol=1e-14
    )
    # a DM (not a symbol) goes the CasADi way too, with a numpy measured vector
    s_dm, _ = wheel_setpoints(platform, ca.DM(icm), meas)
    np.testing.assert_allclose(_flat(s_dm), steer, rtol=1e-14, atol=1e-14)


# --------------------------------------------------------------------------- drive command
def test_drive_command_care_o_bot_factor() -> None:
    """dFactorVel = d/R − kappa = 0.022/0.075 − 0.5 = −0.2066667 (reference/cob3_params.json
    'factor_vel'). v = 0.3 m/s, ṡ = 2 rad/s: 0.3/0.075 + 2·(−0.2066667) = 4 − 0.4133333."""
    np.testing.assert_allclose(COB.comp_factors, -0.20666666666666667, rtol=1e-12)
    np.testing.assert_allclose(drive_command(COB, np.full(4, 0.3), np.zeros(4)), 4.0)
    np.testing.assert_allclose(drive_command(COB, np.full(4, 0.3), np.full(4, 2.0)), 3.5866667)
    np.testing.assert_allclose(drive_command(COB, np.zeros(4), np.ones(4)), -0.2066667, 1e-6)


def test_drive_command_vectorised_random_platform() -> None:
    rng = np.random.default_rng(5)
    p = random_platform(rng, 3)
    v = rng.normal(size=(6, 3))
    sr = rng.normal(size=(6, 3))
    r = np.array([w.radius for w in p.wheels])
    f = np.array([w.offset / w.radius - w.coupling for w in p.wheels])
    np.testing.assert_allclose(drive_command(p, v, sr), v / r + f * sr, rtol=1e-14)


# --------------------------------------------------------------------------- poses
@pytest.mark.parametrize("twist", [(0.4, 0.1, 0.8), (0.0, -0.3, -1.5), (0.2, 0.2, 2e-9)])
def test_integrate_poses_circle(twist: tuple) -> None:
    """A constant twist with ω ≠ 0 circles the world ICM c = p0 + R(h0)·(−vy/ω, vx/ω) with
    radius |v|/|ω|; after time t the pose is (c + R(ω t)(p0 − c), h0 + ω t)."""
    vx, vy, w = twist
    dt, n = 0.02, 200
    x0, y0, h0 = 1.0, -2.0, 0.7
    poses = integrate_poses(np.tile(twist, (n, 1)), dt, (x0, y0, h0))
    assert poses.shape == (n, 3)
    ch, sh = math.cos(h0), math.sin(h0)
    cx = x0 + ch * (-vy / w) - sh * (vx / w)
    cy = y0 + sh * (-vy / w) + ch * (vx / w)
    t = dt * np.arange(1, n + 1)
    ca_, sa_ = np.cos(w * t), np.sin(w * t)
    ex = cx + ca_ * (x0 - cx) - sa_ * (y0 - cy)
    ey = cy + sa_ * (x0 - cx) + ca_ * (y0 - cy)
    scale = max(1.0, math.hypot(vx, vy) / abs(w))
    np.testing.assert_allclose(poses[:, 0], ex, atol=1e-12 * scale)
    np.testing.assert_allclose(poses[:, 1], ey, atol=1e-12 * scale)
    np.testing.assert_allclose(poses[:, 2], h0 + w * t, atol=1e-12)
    if abs(w) > 1e-3:
        radius = np.hypot(poses[:, 0] - cx, poses[:, 1] - cy)
        np.testing.assert_allclose(radius, math.hypot(vx, vy) / abs(w), rtol=1e-12)


def test_integrate_poses_straight_line() -> None:
    dt, n = 0.05, 40
    poses = integrate_poses(np.tile([0.3, -0.4, 0.0], (n, 1)), dt, (2.0, 1.0, PI / 2))
    t = dt * np.arange(1, n + 1)
    # heading pi/2: body x is world y, body y is world −x
    np.testing.assert_allclose(poses[:, 0], 2.0 + 0.4 * t, atol=1e-12)
    np.testing.assert_allclose(poses[:, 1], 1.0 + 0.3 * t, atol=1e-12)
    np.testing.assert_allclose(poses[:, 2], PI / 2)


def test_integrate_poses_vectorised_equals_loop() -> None:
    rng = np.random.default_rng(6)
    tw = rng.normal(size=(60, 3))
    tw[::7, 2] = 0.0
    tw[3::11, 2] = 1e-12
    pose0 = np.array([0.5, 0.2, -1.0])
    poses = integrate_poses(tw, 0.02, pose0)
    pose = pose0
    for k in range(len(tw)):
        pose = integrate_poses(tw[k : k + 1], 0.02, pose)[0]
        np.testing.assert_allclose(poses[k], pose, atol=1e-12)


# --------------------------------------------------------------------------- command limits
def test_clamp_command_scales_rho_keeps_icm() -> None:
    """Care-O-bot limits 1.1 m/s and 1.8 rad/s: the factor is the smaller of 1.1/|v| and
    1.8/|ω| (if below 1). (2.2, 0, 0.9): 0.5 from translation; (0.3, 0.4, 3.6): 0.5 from
    rotation; (1.1·0.6, 1.1·0.8, −1.8): exactly on both limits, unscaled."""
    cmds = np.array(
        [
            [2.2, 0.0, 0.9],
            [0.3, 0.4, 3.6],
            [0.66, 0.88, -1.8],
            [0.0, 0.0, 0.0],
            [0.0, 0.0, -7.2],
            [-3.3, 0.0, 3.6],
        ]
    )
    out, scaled = clamp_command(COB, cmds)
    expect = np.array(
        [
            [1.1, 0.0, 0.45],
            [0.15, 0.2, 1.8],
            [0.66, 0.88, -1.8],
            [0.0, 0.0, 0.0],
            [0.0, 0.0, -1.8],
            [-1.1, 0.0, 1.2],  # 1.1/3.3 = 1/3 < 1.8/3.6 = 1/2
        ]
    )
    np.testing.assert_allclose(out, expect, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(scaled, [True, True, False, False, True, True])
    icm_in, icm_out = twist_to_icm(cmds, COB.d_max), twist_to_icm(out, COB.d_max)
    np.testing.assert_allclose(icm_out[:, 1:], icm_in[:, 1:], atol=1e-12)
    assert np.all(icm_out[:, 0] <= icm_in[:, 0] + 1e-15)


def test_clamp_command_vectorised_and_unbounded() -> None:
    cmds = np.array([[[2.2, 0.0, 0.0], [0.1, 0.0, 0.0]]])
    out, scaled = clamp_command(COB, cmds)
    assert out.shape == (1, 2, 3) and scaled.shape == (1, 2)
    np.testing.assert_array_equal(scaled, [[True, False]])
    free = make_platform([[0.2, 0.0], [-0.2, 0.0]])  # TEST_LIMITS: no command limits
    assert TEST_LIMITS.max_translation is None
    out, scaled = clamp_command(free, cmds)
    np.testing.assert_array_equal(out, cmds)
    assert not scaled.any()
    only_rot = free.with_limits(Limits(1, 1, 1, 1, max_rotation=0.5))
    out, scaled = clamp_command(only_rot, np.array([5.0, 0.0, 1.0]))
    np.testing.assert_allclose(out, [2.5, 0.0, 0.5])
    assert bool(scaled)
