"""Factories for test platforms and twists, shared by the test modules.

Plain functions (``make_platform``, ``random_platform``) for seeded tests and hypothesis
strategies (``platforms``, ``twists``) for property tests. Import them with
``from conftest import ...`` (pytest puts ``tests/`` on ``sys.path``).
"""

from __future__ import annotations

import numpy as np
from hypothesis import assume
from hypothesis import strategies as st
from numpy.typing import ArrayLike

from icmplan import Limits, Platform, Wheel

#: Limits for generated platforms; the kinematics tests never reach them.
TEST_LIMITS = Limits(steer_rate=10.0, steer_accel=40.0, drive_speed=1.0, drive_accel=2.0)

#: Smallest distance between two generated steering axes, m: more than twice the largest
#: generated offset, so no two contact points meet (which would make a 2-wheel base singular).
MIN_AXIS_SEPARATION = 0.12


def make_platform(
    axes: ArrayLike,
    offsets: ArrayLike = 0.0,
    radii: ArrayLike = 0.05,
    couplings: ArrayLike = 0.0,
    *,
    d_max: float = 0.0,
    limits: Limits = TEST_LIMITS,
    name: str = "test",
) -> Platform:
    """A platform with steering axes ``axes`` (W, 2), m; scalars apply to every wheel."""
    xy = np.asarray(axes, dtype=float).reshape(-1, 2)
    n = len(xy)
    d = np.broadcast_to(np.asarray(offsets, dtype=float), (n,))
    r = np.broadcast_to(np.asarray(radii, dtype=float), (n,))
    k = np.broadcast_to(np.asarray(couplings, dtype=float), (n,))
    wheels = tuple(
        Wheel(f"w{i}", float(xy[i, 0]), float(xy[i, 1]), float(r[i]), float(d[i]), float(k[i]))
        for i in range(n)
    )
    return Platform(name, wheels, limits, d_max=d_max)


def _separated(xy: np.ndarray) -> bool:
    diff = xy[:, None, :] - xy[None, :, :]
    dist = np.hypot(diff[..., 0], diff[..., 1]) + np.eye(len(xy))
    return bool(dist.min() >= MIN_AXIS_SEPARATION)


def random_platform(
    rng: np.random.Generator, n_wheels: int | None = None, max_offset: float = 0.05
) -> Platform:
    """A platform of 2–6 wheels, steering axes in the square |x|, |y| ≤ 0.7 m.

    Offsets uniform in [0, max_offset], radii in [0.03, 0.15] m, couplings in [−1, 1].
    """
    n = int(rng.integers(2, 7)) if n_wheels is None else n_wheels
    while True:
        xy = rng.uniform(-0.7, 0.7, size=(n, 2))
        if _separated(xy):
            break
    return make_platform(
        xy,
        offsets=rng.uniform(0.0, max_offset, n),
        radii=rng.uniform(0.03, 0.15, n),
        couplings=rng.uniform(-1.0, 1.0, n),
    )


_coord = st.floats(-0.7, 0.7)


@st.composite
def platforms(
    draw: st.DrawFn, min_wheels: int = 2, max_wheels: int = 6, max_offset: float = 0.05
) -> Platform:
    """Hypothesis strategy: random platforms as :func:`random_platform` describes."""
    n = draw(st.integers(min_wheels, max_wheels))
    xy = np.array(draw(st.lists(st.tuples(_coord, _coord), min_size=n, max_size=n)))
    assume(_separated(xy))
    offsets = draw(st.lists(st.floats(0.0, max_offset), min_size=n, max_size=n))
    radii = draw(st.lists(st.floats(0.03, 0.15), min_size=n, max_size=n))
    couplings = draw(st.lists(st.floats(-1.0, 1.0), min_size=n, max_size=n))
    return make_platform(xy, offsets, radii, couplings)


@st.composite
def twists(draw: st.DrawFn, max_speed: float = 1.5, max_rate: float = 3.0) -> np.ndarray:
    """Hypothesis strategy: a twist ``(vx, vy, omega)``, m/s and rad/s, shape (3,).

    Components below 1e-12 in magnitude are drawn as 0: below about 1e-154 the CasADi path's
    ``sqrt(x² + y²)`` underflows where numpy's ``hypot`` does not (hypothesis found a twist of
    1e-208 m/s whose theta the two paths gave as pi/2 and 0), a difference no robot sees."""
    v = st.floats(-max_speed, max_speed)
    t = np.array([draw(v), draw(v), draw(st.floats(-max_rate, max_rate))])
    return np.where(np.abs(t) < 1e-12, 0.0, t)


def angles(n: int, low: float = -10.0, high: float = 10.0) -> st.SearchStrategy[np.ndarray]:
    """Hypothesis strategy: ``n`` unwrapped angles, rad, shape (n,)."""
    return st.lists(st.floats(low, high), min_size=n, max_size=n).map(np.array)


def wrap_to_pi(a: np.ndarray | float) -> np.ndarray:
    """Angle(s) mapped to [−pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def angle_mod_pi(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray:
    """|a − b| modulo pi, in [0, pi/2]: zero when a and b are the same wheel axle line."""
    d = (np.asarray(a) - np.asarray(b)) % np.pi
    return np.minimum(d, np.pi - d)
