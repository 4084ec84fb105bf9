"""The shared helpers of icmplan.kinematics (issue 14.3): one wrap, one canonical ICM, one branch
picker, one wheel-direction SVD. Expected values from the geometry, not from a second call."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from conftest import angle_mod_pi, platforms, random_platform, twists
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from icmplan.kinematics import (
    SINGULAR_SPEED,
    canonical_icm,
    flip_icm,
    icm_to_twist,
    nearest_branch,
    scaled_twist,
    steering_directions,
    twist_to_icm,
    wheel_direction,
    wheel_setpoints,
    wrap_angle,
)

PI = math.pi


def test_wrap_angle_is_half_open_at_minus_pi() -> None:
    a = np.array([PI, -PI, 3 * PI, -3 * PI, 0.0, 2 * PI + 0.25, -PI + 1e-3])
    np.testing.assert_allclose(wrap_angle(a), [PI, PI, PI, PI, 0.0, 0.25, -PI + 1e-3])
    assert isinstance(wrap_angle(-PI), float) and wrap_angle(-PI) == PI
    # One rounding step above pi: mod rounds up to 2·pi, which must not give −pi.
    assert wrap_angle(np.nextafter(PI, 4.0)) == PI


@given(st.floats(-50.0, 50.0))
def test_wrap_angle_keeps_the_angle(a: float) -> None:
    w = wrap_angle(a)
    assert -PI < w <= PI
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)


@given(twists(), st.floats(0.1, 1.0))
def test_flip_and_canonical_keep_the_twist(twist: np.ndarray, d_max: float) -> None:
    icm = np.asarray(twist_to_icm(twist, d_max))
    flipped = flip_icm(icm)
    np.testing.assert_allclose(icm_to_twist(flipped, d_max), twist, atol=1e-9)
    assert flipped[0] == -icm[0] and flipped[2] == -icm[2] and -PI < flipped[1] <= PI
    # The canonical form of either is the form twist_to_icm returns (rho ≥ 0, eqs. 7–9).
    for c in (canonical_icm(flipped), canonical_icm(icm)):
        assert c[0] >= 0.0 and -PI < c[1] <= PI and abs(c[2]) <= PI / 2
        np.testing.assert_allclose(icm_to_twist(c, d_max), twist, atol=1e-9)


def test_canonical_icm_is_vectorised_and_wraps_phi() -> None:
    icm = np.array([[-1.0, 0.5, 0.2], [2.0, 7.0, -0.1], [0.0, -PI, 0.0]])
    c = canonical_icm(icm)
    np.testing.assert_allclose(c, [[1.0, 0.5 - PI, -0.2], [2.0, 7.0 - 2 * PI, -0.1], [0, PI, 0]])
    assert icm[0, 0] == -1.0  # input untouched


@given(platforms(), twists(), st.lists(st.floats(-10.0, 10.0), min_size=6, max_size=6))
@settings(max_examples=60)
def test_nearest_branch_is_within_a_quarter_turn_on_the_wheel_line(
    platform: object, twist: np.ndarray, meas_list: list[float]
) -> None:
    from icmplan.platform import Platform

    assert isinstance(platform, Platform)
    w = platform.n_wheels
    meas = np.array(meas_list[:w])
    icm = np.asarray(twist_to_icm(twist, platform.d_max))
    s0, speed = steering_directions(platform, icm)
    assume(np.all((speed > 1e-6) | (speed <= SINGULAR_SPEED)))
    steer = nearest_branch(s0, speed, meas)
    moving = speed > SINGULAR_SPEED
    assert np.all(angle_mod_pi(steer[moving], s0[moving]) < 1e-9)
    assert np.all(np.abs(steer[moving] - meas[moving]) <= PI / 2 + 1e-9)
    np.testing.assert_array_equal(steer[~moving], meas[~moving])


def test_nearest_branch_numpy_and_casadi_agree() -> None:
    s0 = np.array([0.3, -2.0, 1.0, 0.0])
    speed = np.array([1.0, 0.5, 0.0, 2.0])
    meas = np.array([3.5, 7.0, 0.4, -3.0])
    expected = np.array([0.3 + PI, -2.0 + 3 * PI, 0.4, -PI])
    np.testing.assert_allclose(nearest_branch(s0, speed, meas), expected)
    sym = ca.SX.sym("s0", 4)
    f = ca.Function("f", [sym], [nearest_branch(sym, ca.DM(speed), ca.DM(meas))])
    np.testing.assert_allclose(np.asarray(f(s0)).ravel(), expected)


@pytest.mark.parametrize("seed", range(8))
def test_wheel_direction_recovers_the_motion_the_wheels_are_set_to(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p = random_platform(rng, n_wheels=int(rng.integers(3, 6)))
    twist = rng.uniform(-1.0, 1.0, 3)
    meas = rng.uniform(-PI, PI, p.n_wheels)
    steer, speed = wheel_setpoints(p, twist_to_icm(twist, p.d_max), meas)
    u, residual = wheel_direction(p, steer)
    tstar = np.asarray(scaled_twist(twist, p.d_max))
    direction = tstar / np.linalg.norm(tstar)
    assert residual < 1e-9
    assert math.isclose(float(np.linalg.norm(u)), 1.0)
    # The sign convention: the wheels roll forward on the whole.
    sign = 1.0 if float(np.sum(speed)) >= 0.0 else -1.0
    np.testing.assert_allclose(u, sign * direction, atol=1e-9)


def test_wheel_direction_residual_measures_disagreement() -> None:
    rng = np.random.default_rng(3)
    p = random_platform(rng, n_wheels=4)
    steer, _ = wheel_setpoints(p, twist_to_icm([0.3, 0.1, 0.4], p.d_max), np.zeros(4))
    steer = np.asarray(steer) + np.array([0.0, 0.2, 0.0, 0.0])
    _, residual = wheel_direction(p, steer)
    assert residual > 1e-3
