"""The one limit test: |x| > limit·(1 + rtol), per row; the motor speed with its compensation."""

from __future__ import annotations

import numpy as np

from icmplan.checks import VIOLATION_RTOL, motor_speed, over_limit


def test_over_limit_counts_rows_beyond_the_tolerance_only() -> None:
    lim = 2.0
    rows = np.array(
        [
            [0.0, 2.0],  # at the limit
            [-2.0 * (1 + 0.5 * VIOLATION_RTOL), 1.0],  # within the tolerance
            [0.0, -2.0 * (1 + 2.0 * VIOLATION_RTOL)],  # over it, negative side
            [np.nan, 0.0],  # NaN is not a violation
        ]
    )
    np.testing.assert_array_equal(over_limit(rows, lim), [False, False, True, False])
    assert bool(over_limit(rows[2], lim)) and over_limit(rows[2], lim).shape == ()
    np.testing.assert_array_equal(over_limit(rows, lim, rtol=0.0), [False, True, True, False])
    assert over_limit(np.zeros((0, 4)), lim).shape == (0,)


def test_motor_speed_adds_the_steering_compensation() -> None:
    radii = np.array([0.1, 0.05])
    comp = np.array([0.5, -1.0])
    speed = np.array([[1.0, 1.0]])
    rate = np.array([[2.0, 4.0]])
    np.testing.assert_allclose(motor_speed(radii, comp, speed, rate), [[1.1, 0.8]])
