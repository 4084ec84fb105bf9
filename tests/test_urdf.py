"""Platforms from URDF/xacro (icmplan.urdf) and the Care-O-bot 4 preset."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from icmplan.cli import main
from icmplan.errors import InputError
from icmplan.platform import Platform, load_platform

ROOT = Path(__file__).resolve().parent.parent
SLALOM = str(ROOT / "problems" / "slalom.toml")

_urdf = pytest.mark.skipif(
    importlib.util.find_spec("yourdfpy") is None, reason="needs the ros extra (yourdfpy)"
)

# Care-O-bot 3's base as its public description has it (cob_description cob3_base): casters at
# (±0.235, ±0.185) m, 0.075 m up; the wheel cylinder radius 0.074792 m; here each wheel joint is
# 0.022 m to the side of its steering axis (the configured DistSteerAxisToDriveWheelCenter).
COB3_CASTERS = (("fl", 0.235, 0.185), ("bl", -0.235, 0.185), ("br", -0.235, -0.185),
                ("fr", 0.235, -0.185))  # fmt: skip
R_COB3 = 0.074792
D_COB3 = 0.022


def _caster(
    name: str,
    x: float,
    y: float,
    z: float = 0.075,
    *,
    side: float = -D_COB3,
    yaw: float = 0.0,
    wheel_axis: str = "0 1 0",
    steer_axis: str = "0 0 1",
    geometry: str = "cylinder",
    radius: float = R_COB3,
    parent: str = "base_link",
    steer_limit: str = '<limit effort="100" velocity="10.0"/>',
    drive_limit: str = '<limit effort="100" velocity="12.267"/>',
) -> str:
    if geometry == "cylinder":
        geo = f'<cylinder radius="{radius!r}" length="0.05"/>'
    else:
        geo = '<mesh filename="package://cob_description/meshes/wheel.stl"/>'
    # The cylinder's own axis is z: turn it onto the wheel axis (y in the wheel link's frame).
    return f"""
  <joint name="{name}_caster_rotation_joint" type="continuous">
    <origin xyz="{x!r} {y!r} {z!r}" rpy="0 0 {yaw!r}"/>
    <parent link="{parent}"/>
    <child link="{name}_caster_rotation_link"/>
    <axis xyz="{steer_axis}"/>
    {steer_limit}
  </joint>
  <link name="{name}_caster_rotation_link">
    <visual><geometry><box size="0.05 0.05 0.05"/></geometry></visual>
  </link>
  <joint name="{name}_caster_r_wheel_joint" type="continuous">
    <origin xyz="0 {side!r} 0" rpy="0 0 0"/>
    <parent link="{name}_caster_rotation_link"/>
    <child link="{name}_caster_r_wheel_link"/>
    <axis xyz="{wheel_axis}"/>
    {drive_limit}
  </joint>
  <link name="{name}_caster_r_wheel_link">
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry>{geo}</geometry>
    </collision>
  </link>"""


def _robot(body: str, name: str = "cob3_base", base: str = "base_link", footprint=True) -> str:
    foot = f"""
  <link name="base_footprint"/>
  <joint name="base_footprint_joint" type="fixed">
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <parent link="base_footprint"/>
    <child link="{base}"/>
  </joint>"""
    return f"""<?xml version="1.0"?>
<robot name="{name}">{foot if footprint else ""}
  <link name="{base}">
    <visual><geometry><mesh filename="package://cob_description/meshes/base.dae"/></geometry>
    </visual>
  </link>
  <!-- unrelated joints: a head pan about z, fixed sensor links -->
  <joint name="head_pan_joint" type="revolute">
    <origin xyz="0 0 1.2" rpy="0 0 0"/>
    <parent link="{base}"/>
    <child link="head_link"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="10" velocity="1.0"/>
  </joint>
  <link name="head_link"/>
  <joint name="head_cam_joint" type="fixed">
    <origin xyz="0.1 0 0.1" rpy="0 0.3 0"/>
    <parent link="head_link"/>
    <child link="head_cam_link"/>
  </joint>
  <link name="head_cam_link"/>
  <joint name="laser_front_joint" type="fixed">
    <origin xyz="0.32 0 0.1" rpy="0 0 0"/>
    <parent link="{base}"/>
    <child link="laser_front_link"/>
  </joint>
  <link name="laser_front_link"/>
{body}
</robot>
"""


def _cob3(**kw) -> str:
    return _robot("".join(_caster(n, x, y, **kw) for n, x, y in COB3_CASTERS))


def _write(tmp_path: Path, text: str, name: str = "robot.urdf") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


@_urdf
def test_cob3_base_recovers_axes_offsets_radii(tmp_path):
    p = load_platform(_write(tmp_path, _cob3()))
    assert [w.name for w in p.wheels] == ["fl", "bl", "br", "fr"]
    np.testing.assert_allclose(p.axes, [(x, y) for _, x, y in COB3_CASTERS], atol=1e-9)
    np.testing.assert_allclose(p.offsets, D_COB3, atol=1e-9)
    np.testing.assert_allclose(p.radii, R_COB3, atol=1e-9)
    assert p.joint_names[0][0] == "fl_caster_rotation_joint"
    assert p.joint_names[1][3] == "fr_caster_r_wheel_joint"
    np.testing.assert_allclose(p.steer_zeros, 0.0, atol=1e-12)
    assert p.limits.steer_rate == 10.0
    assert p.limits.drive_speed == pytest.approx(12.267 * R_COB3, abs=1e-12)
    # Bare description: accelerations from the ramp time (documented defaults).
    assert p.limits.steer_accel == pytest.approx(10.0 / 0.5)
    assert p.name == "cob3_base"


@_urdf
def test_offset_sign_follows_spec(tmp_path):
    # The wheel on the +y side of its axis at s = 0 is d < 0 (contact = axis + d·(sin s, −cos s)).
    p = load_platform(_write(tmp_path, _cob3(side=+D_COB3)))
    np.testing.assert_allclose(p.offsets, -D_COB3, atol=1e-12)


@_urdf
def test_turned_steering_frame_keeps_its_zero(tmp_path):
    # A steering joint turned by pi in the description, with its wheel on the other side: the
    # same geometry (axis + d·(sin s, −cos s)), but joint position 0 is s = pi.
    body = "".join(_caster(n, x, y, yaw=math.pi if n == "bl" else 0.0) for n, x, y in COB3_CASTERS)
    p = load_platform(_write(tmp_path, _robot(body)))
    np.testing.assert_allclose(p.offsets, D_COB3, atol=1e-9)
    zeros = p.steer_zeros
    assert abs(abs(zeros[1]) - math.pi) < 1e-9
    np.testing.assert_allclose(zeros[[0, 2, 3]], 0.0, atol=1e-12)
    # A mirrored wheel axis (0 -1 0) rolls along −x at joint 0 as well.
    p2 = load_platform(_write(tmp_path, _cob3(wheel_axis="0 -1 0", side=+D_COB3), "m.urdf"))
    np.testing.assert_allclose(np.abs(p2.steer_zeros), math.pi, atol=1e-9)
    np.testing.assert_allclose(p2.offsets, D_COB3, atol=1e-9)


@_urdf
def test_contact_point_matches_the_description_at_any_joint_angle(tmp_path):
    """The kinematic contact point (SPEC §2) at s = q + steer_zero is where the URDF's wheel is."""
    body = "".join(
        _caster(n, x, y, yaw=0.7 * k, side=(-1) ** k * D_COB3)
        for k, (n, x, y) in enumerate(COB3_CASTERS)
    )
    p = load_platform(_write(tmp_path, _robot(body)))
    for k, w in enumerate(p.wheels):
        for q in (0.0, 0.4, -2.0):
            yaw = 0.7 * k + q
            side = (-1) ** k * D_COB3
            want = np.array([w.x - side * math.sin(yaw), w.y + side * math.cos(yaw)])
            s = q + w.steer_zero
            got = np.array([w.x + w.offset * math.sin(s), w.y - w.offset * math.cos(s)])
            np.testing.assert_allclose(got, want, atol=1e-12)


@_urdf
def test_three_wheel_base_and_mesh_radius_from_footprint_height(tmp_path):
    wheels = (("fl", 0.12422, 0.21515), ("b", -0.24844, 0.0), ("fr", 0.12422, -0.21515))
    body = "".join(_caster(n, x, y, z=0.0782, side=0.0, geometry="mesh") for n, x, y in wheels)
    text = _robot(body, name="cob4_base")
    p = load_platform(_write(tmp_path, text))  # base_footprint: radius = wheel centre height
    assert p.n_wheels == 3
    np.testing.assert_allclose(p.axes, [(x, y) for _, x, y in wheels], atol=1e-9)
    np.testing.assert_allclose(p.radii, 0.0782, atol=1e-12)
    np.testing.assert_allclose(p.offsets, 0.0, atol=1e-12)
    # With base_link as the base frame the height tells nothing: an error, or a TOML radius.
    path = _write(tmp_path, text)
    with pytest.raises(InputError, match=r"no cylinder.*mesh only"):
        load_platform(path, base_link="base_link")
    toml = tmp_path / "cob4.toml"
    toml.write_text(
        'urdf = "robot.urdf"\nbase_link = "base_link"\nname = "cob4"\ncontrol_rate = 50.0\n'
        "[limits]\nsteer_accel = 17.0\ndrive_accel = 1.36\n"
        '[[wheels]]\nname = "fl"\nradius = 0.08\n[[wheels]]\nname = "b"\nradius = 0.08\n'
        "steer_neutral = -3.141592653589793\n"
        '[[wheels]]\nsteer_joint = "fr_caster_rotation_joint"\nradius = 0.08\n'
    )
    q = load_platform(toml)
    assert q.name == "cob4" and q.limits.steer_accel == 17.0 and q.limits.drive_accel == 1.36
    np.testing.assert_allclose(q.radii, 0.08)
    assert q.rest_steer == pytest.approx((0.0, -math.pi, 0.0))
    assert q.limits.drive_speed == pytest.approx(12.267 * 0.08)


@_urdf
def test_toml_overrides_coupling_and_limits(tmp_path):
    _write(tmp_path, _cob3())
    toml = tmp_path / "cob3.toml"
    toml.write_text(
        'urdf = "robot.urdf"\ncoupling = 0.5\n'
        "[limits]\nsteer_rate = 8.0\nsteer_accel = 40.0\ndrive_accel = 1.92\n"
        "max_translation = 1.1\n"
        '[[wheels]]\nname = "br"\noffset = 0.03\ncoupling = 0.25\n'
    )
    p = Platform.from_toml(toml)
    assert [w.coupling for w in p.wheels] == [0.5, 0.5, 0.25, 0.5]
    assert p.offsets[2] == 0.03 and p.offsets[0] == pytest.approx(D_COB3)
    assert p.limits.steer_rate == 8.0 and p.limits.max_translation == 1.1
    # The platform round-trips through its own TOML (joint names kept).
    again = tmp_path / "again.toml"
    again.write_text(p.to_toml())
    assert Platform.from_toml(again) == p


@_urdf
def test_xacro(tmp_path):
    pytest.importorskip("xacrodoc")
    macro = """<?xml version="1.0"?>
<robot xmlns:xacro="http://www.ros.org/wiki/xacro">
  <xacro:macro name="caster" params="name x y">
    <joint name="${name}_caster_rotation_joint" type="continuous">
      <origin xyz="${x} ${y} 0.075" rpy="0 0 0"/>
      <parent link="base_link"/>
      <child link="${name}_caster_rotation_link"/>
      <axis xyz="0 0 1"/>
      <limit effort="100" velocity="10.0"/>
    </joint>
    <link name="${name}_caster_rotation_link"/>
    <joint name="${name}_caster_r_wheel_joint" type="continuous">
      <origin xyz="0 ${-wheel_side} 0" rpy="0 0 0"/>
      <parent link="${name}_caster_rotation_link"/>
      <child link="${name}_caster_r_wheel_link"/>
      <axis xyz="0 1 0"/>
      <limit effort="100" velocity="12.267"/>
    </joint>
    <link name="${name}_caster_r_wheel_link">
      <collision>
        <origin xyz="0 0 0" rpy="${pi/2} 0 0"/>
        <geometry><cylinder radius="${wheel_radius}" length="0.05"/></geometry>
      </collision>
    </link>
  </xacro:macro>
</robot>
"""
    (tmp_path / "caster.xacro").write_text(macro)
    top = f"""<?xml version="1.0"?>
<robot name="cob3_xacro" xmlns:xacro="http://www.ros.org/wiki/xacro">
  <xacro:property name="wheel_radius" value="{R_COB3!r}"/>
  <xacro:property name="wheel_side" value="{D_COB3!r}"/>
  <xacro:property name="caster_offset_x" value="0.235"/>
  <xacro:property name="caster_offset_y" value="0.185"/>
  <xacro:include filename="caster.xacro"/>
  <link name="base_footprint"/>
  <joint name="base_joint" type="fixed">
    <parent link="base_footprint"/><child link="base_link"/>
  </joint>
  <link name="base_link"/>
  <xacro:caster name="fl" x="${{caster_offset_x}}" y="${{caster_offset_y}}"/>
  <xacro:caster name="bl" x="${{-caster_offset_x}}" y="${{caster_offset_y}}"/>
  <xacro:caster name="br" x="${{-caster_offset_x}}" y="${{-caster_offset_y}}"/>
  <xacro:caster name="fr" x="${{caster_offset_x}}" y="${{-caster_offset_y}}"/>
</robot>
"""
    p = load_platform(_write(tmp_path, top, "cob3.urdf.xacro"))
    np.testing.assert_allclose(p.axes, [(x, y) for _, x, y in COB3_CASTERS], atol=1e-9)
    np.testing.assert_allclose(p.offsets, D_COB3, atol=1e-9)
    np.testing.assert_allclose(p.radii, R_COB3, atol=1e-9)


@_urdf
@pytest.mark.parametrize(
    ("text", "match"),
    [
        (_robot(""), "no steerable wheels"),
        (_robot(_caster("fl", 0.2, 0.2)), "one steerable wheel"),
        (_cob3(steer_axis="0 0.2 1"), "off vertical"),
        (_cob3(steer_axis="0 0 -1"), "turns about −z"),
        (
            _robot(
                "".join(_caster(n, x, y, geometry="mesh") for n, x, y in COB3_CASTERS),
                "c",
                footprint=False,
            ),
            "no cylinder",
        ),
        (_cob3(steer_limit=""), "no <limit velocity>"),
        ("<robot name='x'><link name='a'>", "not a readable robot description"),
    ],
)
@_urdf
def test_bad_descriptions_one_line_exit_2(tmp_path, capsys, text, match):
    path = _write(tmp_path, text)
    with pytest.raises(InputError, match=match):
        load_platform(path)
    assert main(["sim", SLALOM, "--platform", str(path), "--controller", "raw"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("icmplan: error:") and "\n" not in err


@_urdf
def test_trailing_caster_is_refused(tmp_path):
    body = "".join(_caster(n, x, y) for n, x, y in COB3_CASTERS).replace(
        'xyz="0 -0.022 0"', 'xyz="0.03 -0.022 0"'
    )
    with pytest.raises(InputError, match="trailing caster"):
        load_platform(_write(tmp_path, _robot(body)))


@_urdf
def test_toml_unknown_keys_and_wheels(tmp_path):
    _write(tmp_path, _cob3())
    for text, match in (
        ('urdf = "robot.urdf"\nfoo = 1\n', "unknown key 'foo'"),
        ('urdf = "robot.urdf"\n[[wheels]]\nname = "xx"\n', "no wheel 'xx'"),
        ('urdf = "robot.urdf"\n[[wheels]]\nname = "fl"\nwidth = 1\n', "unknown key 'width'"),
        ('urdf = "missing.urdf"\n', "no such robot description"),
        ('urdf = "robot.urdf"\n[limits]\nsteer_rat = 1\n', "unknown key 'steer_rat'"),
    ):
        toml = tmp_path / "p.toml"
        toml.write_text(text)
        with pytest.raises(InputError, match=match):
            Platform.from_toml(toml)


@_urdf
def test_base_link_option(tmp_path):
    path = _write(tmp_path, _cob3())
    with pytest.raises(InputError, match="--base-link 'nope'"):
        load_platform(path, base_link="nope")
    assert load_platform(path, base_link="base_footprint").n_wheels == 4


# ----------------------------------------------------------------------------- Care-O-bot 4
def test_care_o_bot_4_preset():
    p = load_platform("care-o-bot-4")
    assert p == Platform.care_o_bot_4()
    assert [w.name for w in p.wheels] == ["fl", "b", "fr"]
    np.testing.assert_allclose(p.axes, [(0.12422, 0.21515), (-0.24844, 0.0), (0.12422, -0.21515)])
    assert p.limits.steer_rate == 12.0 and p.limits.steer_accel == 17.0
    assert p.wheels[1].steer_neutral == -math.pi and p.rest_steer == (0.0, -math.pi, 0.0)
    assert p.control_rate == 50.0
    assert p.joint_names[0] == (
        "fl_caster_rotation_joint",
        "b_caster_rotation_joint",
        "fr_caster_rotation_joint",
    )


@pytest.mark.parametrize("name", ["raw", "cartesian", "spherical", "pid", "cob", "greedy", "mpc"])
def test_every_controller_runs_on_care_o_bot_4(name):
    from icmplan.controllers import make_controller
    from icmplan.runfile import summarize
    from icmplan.scenario import load_scenario
    from icmplan.sim import simulate
    from icmplan.smoothing import RuckigSmoother

    p = Platform.care_o_bot_4()
    _, cmd = load_scenario(SLALOM).sample(p.dt)
    run = simulate(
        p,
        cmd[:75],
        make_controller(name, p),
        initial_steer=p.rest_steer,
        smoother=RuckigSmoother(p),
        scenario="slalom",
    )
    s = summarize(run)
    assert s["violations"] == 0, s
    assert np.all(np.isfinite(run.steer)) and np.all(np.isfinite(run.wheel_speed))
    assert run.steer[0, 1] == pytest.approx(-math.pi, abs=0.5)  # the back wheel starts at rest
    assert s["tracking_rms"] < 0.3


_SHORT = (
    'name = "short"\nduration = 1.5\n[commands]\ninterp = "linear"\n'
    "points = [[0.0, 0.0, 0.0, 0.0], [1.0, 0.5, 0.2, 0.6]]\n"
)


def test_planner_on_care_o_bot_4(tmp_path, capsys):
    from icmplan.runfile import load_run

    scen = tmp_path / "short.toml"
    scen.write_text(_SHORT)
    out = tmp_path / "plan.npz"
    assert main(["plan", str(scen), "--platform", "care-o-bot-4", "--out", str(out)]) == 0
    assert load_run(out).n_wheels == 3
    capsys.readouterr()


def test_compare_on_care_o_bot_4_short(tmp_path, capsys):
    scen = tmp_path / "short.toml"
    scen.write_text(_SHORT)
    out = tmp_path / "cmp"
    argv = ["compare", str(scen), "--platform", "care-o-bot-4", "--controllers", "raw,pid,mpc"]
    assert main([*argv, "--out", str(out)]) == 0
    assert "mpc" in capsys.readouterr().out


@pytest.mark.integration
def test_plan_pose_task_on_care_o_bot_4(tmp_path, capsys):
    out = tmp_path / "plan.npz"
    argv = ["plan", str(ROOT / "problems" / "p2p_translate.toml"), "--platform", "care-o-bot-4"]
    assert main([*argv, "--out", str(out)]) == 0


@pytest.mark.integration
def test_compare_slalom_on_care_o_bot_4(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", SLALOM, "--platform", "care-o-bot-4", "--out", str(out)]) == 0


def test_missing_extra_names_it(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "yourdfpy", None)
    path = tmp_path / "r.urdf"
    path.write_text("<robot name='r'/>")
    with pytest.raises(InputError, match=r"pip install 'icmplan\[ros\]'"):
        load_platform(path)
