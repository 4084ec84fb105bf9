"""Tests of icmplan.platform: the Care-O-bot 3 preset, the TOML platform file, bad input."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from conftest import make_platform, random_platform

from icmplan import InputError, Limits, Platform, Wheel, load_platform

# --------------------------------------------------------------------------- preset (SPEC §3)


def test_care_o_bot_3_geometry() -> None:
    p = Platform.care_o_bot_3()
    assert p.name == "care-o-bot-3"
    assert [w.name for w in p.wheels] == ["fl", "bl", "br", "fr"]
    np.testing.assert_array_equal(
        p.axes, [[0.235, 0.185], [-0.235, 0.185], [-0.235, -0.185], [0.235, -0.185]]
    )
    np.testing.assert_array_equal(p.radii, [0.075] * 4)
    np.testing.assert_array_equal(p.offsets, [0.022] * 4)
    assert [w.coupling for w in p.wheels] == [0.5] * 4
    assert p.n_wheels == 4
    # d_max = sqrt(0.235² + 0.185²) = sqrt(0.08945) = 0.29908... m
    assert p.d_max == pytest.approx(0.2991, abs=5e-5)
    assert p.d_max == pytest.approx(math.sqrt(0.08945), rel=1e-12)


def test_care_o_bot_3_limits_and_rate() -> None:
    p = Platform.care_o_bot_3()
    lim = p.limits
    assert (lim.steer_rate, lim.steer_accel) == (10.0, 40.0)
    # 12.267 rad/s and 25.6 rad/s² at the wheel times R = 0.075 m
    assert lim.drive_speed == pytest.approx(12.267 * 0.075, abs=1e-3)
    assert lim.drive_speed == 0.92
    assert lim.drive_accel == pytest.approx(25.6 * 0.075, abs=1e-9)
    assert (lim.max_translation, lim.max_rotation) == (1.1, 1.8)
    assert p.control_rate == 50.0
    assert p.dt == pytest.approx(0.02)


def test_care_o_bot_3_compensation_factor() -> None:
    """d/R − kappa = 0.022/0.075 − 0.5 = 0.29333 − 0.5 = −0.20667 (cob3 dFactorVel)."""
    p = Platform.care_o_bot_3()
    np.testing.assert_allclose(p.comp_factors, [-0.20666666666666667] * 4, rtol=1e-12)


def test_axes_is_a_copy() -> None:
    p = Platform.care_o_bot_3()
    a = p.axes
    a[0, 0] = 99.0
    assert p.axes[0, 0] == 0.235


def test_default_d_max_is_farthest_axis() -> None:
    p = make_platform([[0.3, 0.4], [-0.1, 0.0], [0.0, -0.2]])
    assert p.d_max == pytest.approx(0.5)
    q = make_platform([[0.3, 0.4], [-0.1, 0.0]], d_max=0.25)
    assert q.d_max == 0.25


def test_scaled_steering_divides_steering_limits() -> None:
    lim = Platform.care_o_bot_3().limits.scaled_steering(2.0)
    assert (lim.steer_rate, lim.steer_accel, lim.steer_jerk) == (5.0, 20.0, 200.0)
    assert (lim.drive_speed, lim.drive_accel) == (0.92, 1.92)


def test_repr_names_wheels_and_d_max() -> None:
    text = repr(Platform.care_o_bot_3())
    assert "care-o-bot-3" in text and "'fl'" in text and "d_max=0.2991" in text


# --------------------------------------------------------------------------- TOML file (SPEC §4)

SPEC_EXAMPLE = """\
name = "my-base"
d_max = 0.30            # optional, m
control_rate = 50.0     # optional, Hz

[limits]
steer_rate = 10.0       # rad/s
steer_accel = 40.0      # rad/s^2
drive_speed = 0.92      # m/s at the contact point
drive_accel = 1.92      # m/s^2
steer_jerk = 400.0      # optional, rad/s^3 (used by smoothing)
drive_jerk = 20.0       # optional, m/s^3
max_translation = 1.1   # optional, m/s: largest commanded |(vx, vy)|
max_rotation = 1.8      # optional, rad/s: largest commanded |omega|

[[wheels]]              # two or more
name = "fl"
x = 0.235
y = 0.185
offset = 0.022          # optional, default 0
radius = 0.075
coupling = 0.5          # optional, default 0

[[wheels]]
name = "br"
x = -0.235
y = -0.185
radius = 0.075
"""

MINIMAL = """\
name = "two"

[limits]
steer_rate = 1
steer_accel = 2
drive_speed = 3
drive_accel = 4

[[wheels]]
name = "a"
x = 0.3
y = 0
radius = 0.1

[[wheels]]
name = "b"
x = -0.4
y = 0
radius = 0.1
"""


def _write(tmp_path: Path, text: str, name: str = "platform.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_spec_example_file(tmp_path: Path) -> None:
    p = Platform.from_toml(_write(tmp_path, SPEC_EXAMPLE))
    assert p.name == "my-base" and p.d_max == 0.30 and p.control_rate == 50.0
    assert p.limits == Limits(10.0, 40.0, 0.92, 1.92, 400.0, 20.0, 1.1, 1.8)
    assert p.wheels[0] == Wheel("fl", 0.235, 0.185, radius=0.075, offset=0.022, coupling=0.5)
    # optional wheel keys default to 0
    assert p.wheels[1] == Wheel("br", -0.235, -0.185, radius=0.075, offset=0.0, coupling=0.0)


def test_optional_keys_take_defaults(tmp_path: Path) -> None:
    p = Platform.from_toml(_write(tmp_path, MINIMAL))
    assert p.d_max == pytest.approx(0.4)  # farthest steering axis
    assert p.control_rate == 50.0
    assert p.limits.max_translation is None and p.limits.max_rotation is None
    assert isinstance(p.wheels[0].y, float)  # TOML integers become floats


@pytest.mark.parametrize("seed", range(4))
def test_toml_round_trip_random(tmp_path: Path, seed: int) -> None:
    p = random_platform(np.random.default_rng(seed))
    if seed % 2:
        p = dataclasses.replace(p, d_max=0.123456789, control_rate=33.3)
    path = _write(tmp_path, p.to_toml())
    q = Platform.from_toml(path)
    assert q == p
    np.testing.assert_array_equal(q.axes, p.axes)


def test_toml_round_trip_care_o_bot(tmp_path: Path) -> None:
    p = Platform.care_o_bot_3()
    assert Platform.from_toml(_write(tmp_path, p.to_toml())) == p
    assert Platform.from_dict(p.to_dict()) == p


def test_toml_round_trip_awkward_names_and_no_command_limits(tmp_path: Path) -> None:
    lim = Limits(steer_rate=1e-5, steer_accel=1e20, drive_speed=0.1, drive_accel=0.2)
    p = dataclasses.replace(
        make_platform([[0.1, 0.0], [-0.1, 0.0]], limits=lim),
        name='quote " back \\ tab \t newline \n bell \x07 ümlaut',
    )
    q = Platform.from_toml(_write(tmp_path, p.to_toml()))
    assert q == p
    assert q.limits.max_translation is None


def test_load_platform_forms(tmp_path: Path) -> None:
    cob = Platform.care_o_bot_3()
    assert load_platform(None) == cob
    assert load_platform("care-o-bot-3") == cob
    assert load_platform(cob) is cob
    path = _write(tmp_path, MINIMAL)
    assert load_platform(path) == load_platform(str(path)) == Platform.from_toml(path)


# --------------------------------------------------------------------------- bad input (SPEC §8)


def _expect_error(match: str, fn: Callable[..., object], *args: object) -> str:
    with pytest.raises(InputError, match=match) as info:
        fn(*args)
    message = str(info.value)
    assert "\n" not in message, message
    return message


def _edit(text: str, old: str, new: str) -> str:
    assert old in text
    return text.replace(old, new, 1)


def _drop_last(text: str, line: str) -> str:
    head, sep, tail = text.rpartition(line)
    assert sep
    return head + tail


BAD_FILES = {
    "one_wheel": (
        MINIMAL[: MINIMAL.index('[[wheels]]\nname = "b"')],
        r"two or more wheels, got 1",
    ),
    "no_wheels": (
        _edit(MINIMAL[: MINIMAL.index("[[wheels]]")], 'name = "two"', 'name = "two"\nwheels = []'),
        r"two or more wheels, got 0",
    ),
    "coincident_axes": (
        _edit(MINIMAL, "x = -0.4", "x = 0.3"),
        r"wheels 'a' and 'b' have coincident steering axes",
    ),
    "zero_radius": (_edit(MINIMAL, "radius = 0.1", "radius = 0"), r"wheel 'a': 'radius'"),
    "negative_radius": (_edit(MINIMAL, "radius = 0.1", "radius = -0.1"), r"wheel 'a': 'radius'"),
    "zero_limit": (_edit(MINIMAL, "steer_rate = 1", "steer_rate = 0"), r"'steer_rate'"),
    "negative_limit": (_edit(MINIMAL, "drive_accel = 4", "drive_accel = -4"), r"'drive_accel'"),
    "nan_limit": (_edit(MINIMAL, "drive_speed = 3", "drive_speed = nan"), r"'drive_speed'"),
    "inf_limit": (_edit(MINIMAL, "steer_accel = 2", "steer_accel = inf"), r"'steer_accel'"),
    "zero_optional_limit": (
        _edit(MINIMAL, "drive_accel = 4", "drive_accel = 4\nmax_rotation = 0.0"),
        r"'max_rotation'",
    ),
    "string_limit": (_edit(MINIMAL, "steer_rate = 1", 'steer_rate = "fast"'), r"'steer_rate'"),
    "nan_position": (_edit(MINIMAL, "y = 0\nradius", "y = nan\nradius"), r"wheel 'a': 'y'"),
    "zero_d_max": (_edit(MINIMAL, 'name = "two"', 'name = "two"\nd_max = 0.0'), r"'d_max'"),
    "negative_control_rate": (
        _edit(MINIMAL, 'name = "two"', 'name = "two"\ncontrol_rate = -50'),
        r"'control_rate'",
    ),
    "unknown_top_key": (
        _edit(MINIMAL, 'name = "two"', 'name = "two"\ndmax = 0.3'),
        r"unknown key 'dmax'",
    ),
    "unknown_limits_key": (
        _edit(MINIMAL, "steer_rate = 1", "steer_rate = 1\nsteer_speed = 1"),
        r"\[limits\]: unknown key 'steer_speed'",
    ),
    "unknown_wheel_key": (
        _edit(MINIMAL, "radius = 0.1", "radius = 0.1\nradus = 0.1"),
        r"\[\[wheels\]\] #1: unknown key 'radus'",
    ),
    "missing_name": (_edit(MINIMAL, 'name = "two"\n', ""), r"missing key 'name'"),
    "missing_limits": (
        MINIMAL.replace(MINIMAL[MINIMAL.index("[limits]") : MINIMAL.index("[[wheels]]")], ""),
        r"missing key 'limits'",
    ),
    "missing_limit": (
        _edit(MINIMAL, "drive_accel = 4\n", ""),
        r"\[limits\]: missing key 'drive_accel'",
    ),
    "missing_wheel_radius": (
        _drop_last(MINIMAL, "radius = 0.1\n"),
        r"\[\[wheels\]\] #2: missing key 'radius'",
    ),
    "missing_wheel_x": (_edit(MINIMAL, "x = 0.3\n", ""), r"\[\[wheels\]\] #1: missing key 'x'"),
    "malformed_toml": (_edit(MINIMAL, "steer_rate = 1", "steer_rate = "), r"malformed TOML"),
    "limits_not_table": (
        'name = "x"\nlimits = 3\nwheels = []\n',
        r"'limits' must be a table",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_platform_file(tmp_path: Path, case: str) -> None:
    text, match = BAD_FILES[case]
    path = _write(tmp_path, text)
    message = _expect_error(match, Platform.from_toml, path)
    assert message.startswith(str(path)), message  # the file is named


def test_not_utf8_is_malformed(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes('name = "é"\n'.encode("latin-1"))
    _expect_error(r"malformed TOML: not UTF-8", Platform.from_toml, path)


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    _expect_error(r"nope\.toml: cannot read platform file", Platform.from_toml, path)
    _expect_error(r"nope\.toml: cannot read platform file", load_platform, str(path))


def test_directory_is_unreadable(tmp_path: Path) -> None:
    _expect_error(r"cannot read platform file", Platform.from_toml, tmp_path)


def test_preset_name_typo() -> None:
    message = _expect_error(r"'care-o-bot3' is neither a preset", load_platform, "care-o-bot3")
    assert "care-o-bot-3" in message  # the valid preset is offered


def test_programmatic_construction_is_checked() -> None:
    w = Wheel("a", 0.1, 0.0, radius=0.05)
    lim = Platform.care_o_bot_3().limits
    _expect_error(r"two or more wheels", Platform, "p", (w,), lim)
    _expect_error(r"coincident", Platform, "p", (w, dataclasses.replace(w, name="b")), lim)
    _expect_error(r"distinct", Platform, "p", (w, dataclasses.replace(w, x=-0.1)), lim)
    _expect_error(r"wheel 'a': 'radius'", Wheel, "a", 0.1, 0.0, 0.0)
    _expect_error(r"'steer_rate'", Limits, float("nan"), 1.0, 1.0, 1.0)
    _expect_error(r"'d_max'", Platform, "p", (w, dataclasses.replace(w, name="b", x=-0.1)), lim, -1)


def test_d_max_none_derives_it_and_zero_is_read_as_none(tmp_path: Path) -> None:
    """Issue 14.5: None (the default) derives d_max; 0.0, its former spelling, still does in
    Python; a file derives it when the key is absent and rejects 0."""
    cob = Platform.care_o_bot_3()
    derived = float(np.max(np.hypot(cob.axes[:, 0], cob.axes[:, 1])))
    assert cob.d_max == derived
    for d in (None, 0.0):
        p = Platform(cob.name, cob.wheels, cob.limits, d_max=d)
        assert isinstance(p.d_max, float) and p.d_max == derived and p == cob
    assert Platform(cob.name, cob.wheels, cob.limits, d_max=0.5).d_max == 0.5
    assert dataclasses.replace(cob, d_max=None).d_max == derived
    table = cob.to_dict()
    del table["d_max"]
    assert Platform.from_dict(table, "t").d_max == derived
    with pytest.raises(InputError, match="'d_max'"):
        Platform.from_dict({**table, "d_max": 0.0}, "t")
