"""Platforms from a robot description: URDF (``yourdfpy``) or xacro (``xacrodoc``), no ROS needed.

A wheel module is a steering joint (revolute or continuous, axis vertical in the base frame,
fixed to the base through fixed joints only) with a drive joint below it (revolute or
continuous, axis horizontal, only fixed joints in between and no moving joint under it).
From the description at zero joint positions, in the base frame:

- steering axis ``(x, y)``: the steering joint's origin;
- ``steer_zero``: the rolling direction at steering-joint position 0, ``atan2`` of
  ``drive axis × z`` (a wheel axis ``0 1 0`` rolls along +x: 0; ``0 -1 0``: pi);
- offset ``d``: the drive joint's horizontal distance from the steering axis, signed as in
  SPEC §2 (contact point = axis + d·(sin s, −cos s)); a wheel ahead of or behind its axis
  along the rolling direction (a trailing caster) is not modelled and is an error;
- radius: the largest cylinder (or sphere) of the wheel link, collision before visual, whose
  axis is the drive axis; for a mesh-only wheel, the wheel centre's height above the base
  frame when that frame is a footprint on the ground (``*footprint*``), else an error unless a
  platform TOML gives the radius;
- limits: steering rate = the smallest steering joint ``<limit velocity>``, drive speed = the
  smallest drive joint ``<limit velocity>`` times its radius.

What a description does not hold comes from a platform TOML that names it (``urdf = "..."``,
relative to the TOML file; see :func:`platform_from_toml_table`). Loaded bare (``--platform
robot.urdf``), accelerations default to reaching the rate limit in :data:`RAMP_TIME` s and jerks
to reaching the acceleration in a tenth of that; the control rate to 50 Hz.
"""

from __future__ import annotations

import contextlib
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from icmplan.errors import InputError

__all__ = [
    "RAMP_TIME",
    "WheelJoints",
    "find_wheel_modules",
    "platform_table",
    "platform_table_from_toml",
]

#: Bare description: accelerations reach the velocity limit in this time, s (jerks in a tenth).
RAMP_TIME = 0.5
#: An axis counts as vertical (horizontal) within this angle of z (of the plane), rad.
AXIS_TOL = 1e-3
#: A drive joint further than this along its rolling direction from the steering axis, m, is a
#: trailing caster, which the kinematics do not model.
TRAIL_TOL = 1e-6

_ROTATIONAL = ("revolute", "continuous")
_SUFFIXES = (
    "_caster_rotation_joint",
    "_rotation_joint",
    "_steering_joint",
    "_steer_joint",
    "_steer",
    "_joint",
)
_ROS_EXTRA = "pip install 'icmplan[ros]'"


@dataclass(frozen=True)
class WheelJoints:
    """One wheel module found in a description, base frame, zero joint positions.

    Attributes
    ----------
    steer_joint, drive_joint, wheel_link : str
    x, y : float
        Steering-axis position, m.
    steer_zero : float
        Rolling direction at steering position 0, rad.
    offset : float
        Signed lateral offset d, m (SPEC §2).
    radius : float or None
        From the wheel link's geometry (or the centre height over a footprint frame); None
        when the description does not tell.
    steer_rate_limit, drive_rate_limit : float or None
        The joints' ``<limit velocity>``, rad/s (None when absent or 0).
    """

    steer_joint: str
    drive_joint: str
    wheel_link: str
    x: float
    y: float
    steer_zero: float
    offset: float
    radius: float | None
    steer_rate_limit: float | None
    drive_rate_limit: float | None


def _read_robot(path: Path) -> Any:
    """The yourdfpy URDF of a ``.urdf`` or ``.xacro`` file (xacro expanded by xacrodoc)."""
    try:
        import yourdfpy
    except ImportError:
        raise InputError(f"{path}: reading a URDF needs yourdfpy: {_ROS_EXTRA}") from None
    if not path.is_file():
        raise InputError(f"{path}: no such robot description")
    try:
        if path.suffix.lower() == ".xacro":
            try:
                from xacrodoc import XacroDoc
            except ImportError:
                raise InputError(f"{path}: reading xacro needs xacrodoc: {_ROS_EXTRA}") from None
            # The bundled xacro resolves a relative <xacro:include> against the working
            # directory, not the including file's: run it from the file's folder.
            with contextlib.chdir(path.resolve().parent):
                data = XacroDoc.from_file(str(path.resolve())).to_urdf_string().encode("utf-8")
        else:
            data = path.read_bytes()
        # yourdfpy falls back to a forgiving parse of broken XML; a description must parse.
        from lxml import etree

        etree.fromstring(data)
        source: Any = io.BytesIO(data)
        robot = yourdfpy.URDF.load(
            source,
            build_scene_graph=False,
            build_collision_scene_graph=False,
            load_meshes=False,
            load_collision_meshes=False,
        )
    except InputError:
        raise
    except Exception as exc:  # lxml, xacro and yourdfpy raise many kinds; all mean bad input
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise InputError(f"{path}: not a readable robot description ({msg})") from None
    if not robot.joint_map and not robot.link_map:
        raise InputError(f"{path}: the robot description has no links")
    return robot


def _axis(joint: Any) -> np.ndarray:
    a = np.asarray(joint.axis if joint.axis is not None else (1.0, 0.0, 0.0), dtype=float)
    n = float(np.linalg.norm(a))
    if not math.isfinite(n) or n == 0.0:
        raise InputError(f"joint '{joint.name}': axis must be a nonzero vector")
    return a / n


def _origin(joint: Any) -> np.ndarray:
    return np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=float)


def _velocity_limit(joint: Any) -> float | None:
    lim = getattr(joint, "limit", None)
    v = getattr(lim, "velocity", None) if lim is not None else None
    if v is None or not math.isfinite(float(v)) or float(v) <= 0.0:
        return None
    return float(v)


def _wheel_radius(robot: Any, link_name: str, t_link: np.ndarray, axis: np.ndarray) -> float | None:
    """Largest cylinder/sphere radius of a link whose axis is the drive axis (collision first)."""
    link = robot.link_map.get(link_name)
    if link is None:
        return None
    for shapes in (link.collisions, link.visuals):
        best = None
        for shape in shapes or ():
            g = shape.geometry
            if g is None:
                continue
            if g.sphere is not None:
                r = float(g.sphere.radius)
            elif g.cylinder is not None:
                t = t_link @ (np.eye(4) if shape.origin is None else np.asarray(shape.origin))
                if abs(abs(float(t[:3, 2] @ axis)) - 1.0) > AXIS_TOL:
                    continue  # a hub or a bar across the wheel, not its tyre
                r = float(g.cylinder.radius)
            else:
                continue
            if math.isfinite(r) and r > 0 and (best is None or r > best):
                best = r
        if best is not None:
            return best
    return None


def _root(robot: Any, where: str) -> str:
    children = {j.child for j in robot.joint_map.values()}
    roots = [name for name in robot.link_map if name not in children]
    if len(roots) != 1:
        raise InputError(f"{where}: the description must have one root link, got {roots}")
    return str(roots[0])


def choose_base_link(robot: Any, base_link: str | None, where: str) -> str:
    """``base_link`` if given (must exist), else base_footprint, base_link or the root."""
    links = robot.link_map
    if base_link is not None:
        if base_link not in links:
            raise InputError(f"{where}: --base-link '{base_link}' is not a link of the description")
        return base_link
    for name in ("base_footprint", "base_link"):
        if name in links:
            return name
    return _root(robot, where)


def find_wheel_modules(robot: Any, base: str, where: str) -> tuple[list[WheelJoints], list[str]]:
    """The wheel modules of a description in the frame of link ``base``.

    Returns the modules (in document order of their steering joints) and the names of drive
    joints that no steering joint turns (fixed wheels: not part of the model).

    Raises InputError for a steering joint whose axis is not vertical (or points down) and for
    a drive joint off its steering axis along the rolling direction.
    """
    joints = robot.joint_map
    parent_joint = {j.child: j for j in joints.values()}
    root = _root(robot, where)
    # Link poses relative to the root at zero joint positions, then in the base frame.
    pose: dict[str, np.ndarray] = {root: np.eye(4)}
    children: dict[str, list[Any]] = {}
    for j in joints.values():
        children.setdefault(j.parent, []).append(j)
    stack = [root]
    while stack:
        link = stack.pop()
        for j in children.get(link, ()):
            if j.child not in pose:
                pose[j.child] = pose[link] @ _origin(j)
                stack.append(j.child)
    if base not in pose:
        raise InputError(f"{where}: link '{base}' is not connected to the root")
    inv = np.linalg.inv(pose[base])

    def frame(j: Any) -> np.ndarray:  # joint frame in the base frame
        return inv @ pose[j.parent] @ _origin(j)

    def moving_ancestor(link: str) -> Any:
        """The nearest non-fixed joint above ``link`` below ``base`` (None: rigid to base)."""
        while link != base and link in parent_joint:
            j = parent_joint[link]
            if j.type != "fixed":
                return j
            link = j.parent
        return None

    def below_base(link: str) -> bool:
        while link != base:
            if link not in parent_joint:
                return False
            link = parent_joint[link].parent
        return True

    def has_moving_below(link: str) -> bool:
        todo = [link]
        while todo:
            for j in children.get(todo.pop(), ()):
                if j.type != "fixed":
                    return True
                todo.append(j.child)
        return False

    z = np.array([0.0, 0.0, 1.0])
    modules: list[WheelJoints] = []
    fixed_wheels: list[str] = []
    for d in joints.values():
        if d.type not in _ROTATIONAL or not below_base(d.child):
            continue
        fd = frame(d)
        a_d = fd[:3, :3] @ _axis(d)
        if abs(float(a_d @ z)) > math.sin(AXIS_TOL) or has_moving_below(d.child):
            continue
        s = moving_ancestor(d.parent)
        if s is None:
            fixed_wheels.append(d.name)
            continue
        if s.type not in _ROTATIONAL or moving_ancestor(s.parent) is not None:
            continue  # on an arm, a head or a suspension: not a wheel module of the base
        fs = frame(s)
        a_s = fs[:3, :3] @ _axis(s)
        tilt = math.degrees(math.acos(min(1.0, abs(float(a_s @ z)))))
        if tilt > math.degrees(AXIS_TOL):
            raise InputError(
                f"{where}: steering joint '{s.name}' (above wheel joint '{d.name}') has an axis "
                f"{tilt:.3g}° off vertical in '{base}'; icmplan needs vertical steering axes"
            )
        if float(a_s @ z) < 0:
            raise InputError(
                f"{where}: steering joint '{s.name}' turns about −z; write its axis as 0 0 1 "
                "(and negate its positions) so steering angles are counter-clockwise"
            )
        h = a_d - (a_d @ z) * z
        h /= np.linalg.norm(h)
        f = np.cross(h, z)  # rolling direction for a positive drive rate
        s0 = math.atan2(float(f[1]), float(f[0]))
        r = fd[:3, 3] - fs[:3, 3]
        trail = float(r[0] * f[0] + r[1] * f[1])
        if abs(trail) > TRAIL_TOL:
            raise InputError(
                f"{where}: wheel joint '{d.name}' sits {trail:+.4g} m along its rolling "
                f"direction from steering axis '{s.name}' (a trailing caster); icmplan models "
                "a lateral offset only"
            )
        offset = float(r[0] * math.sin(s0) - r[1] * math.cos(s0))
        radius = _wheel_radius(robot, d.child, fd, a_d)
        if radius is None and "footprint" in base and fd[2, 3] > 0:
            radius = float(fd[2, 3])  # mesh-only wheel: centre height over the ground frame
        modules.append(
            WheelJoints(
                steer_joint=str(s.name),
                drive_joint=str(d.name),
                wheel_link=str(d.child),
                x=float(fs[0, 3]),
                y=float(fs[1, 3]),
                steer_zero=s0,
                offset=offset,
                radius=radius,
                steer_rate_limit=_velocity_limit(s),
                drive_rate_limit=_velocity_limit(d),
            )
        )
    order = {name: i for i, name in enumerate(joints)}
    modules.sort(key=lambda m: order[m.steer_joint])
    return modules, fixed_wheels


def _wheel_names(modules: list[WheelJoints]) -> list[str]:
    for suffix in _SUFFIXES:
        names = [m.steer_joint.removesuffix(suffix) or m.steer_joint for m in modules]
        if all(m.steer_joint.endswith(suffix) for m in modules) and len(set(names)) == len(names):
            return names
    return [m.steer_joint for m in modules]


_OVERRIDE_KEYS = {"name", "steer_joint", "radius", "offset", "coupling", "steer_neutral"}
_TOML_KEYS = {"urdf", "base_link", "name", "d_max", "control_rate", "coupling", "limits", "wheels"}


def build_table(
    robot: Any,
    where: str,
    *,
    base_link: str | None = None,
    name: str | None = None,
    limits: dict[str, Any] | None = None,
    wheels: list[dict[str, Any]] | None = None,
    coupling: float = 0.0,
    control_rate: float = 50.0,
    d_max: float | None = None,
) -> dict[str, Any]:
    """The platform table (SPEC §4, as :meth:`Platform.from_dict` takes it) of a loaded
    description plus overrides (the TOML's tables, see module doc).

    Long: one pass over the wheel modules that takes every field from the description or its
    override and names the joint in each error; split, each piece would need the same context.
    """
    base = choose_base_link(robot, base_link, where)
    modules, fixed = find_wheel_modules(robot, base, where)
    if not modules:
        extra = f" (fixed wheel joints: {', '.join(fixed)})" if fixed else ""
        raise InputError(
            f"{where}: no steerable wheels: no vertical steering joint with a wheel joint "
            f"below it under '{base}'{extra}"
        )
    if len(modules) < 2:
        raise InputError(
            f"{where}: one steerable wheel ('{modules[0].steer_joint}'); a base needs two or more"
        )
    names = _wheel_names(modules)
    by_key: dict[str, int] = {}
    for i, (n, m) in enumerate(zip(names, modules, strict=True)):
        by_key[n] = by_key[m.steer_joint] = i
    per_wheel: list[dict[str, Any]] = [{} for _ in modules]
    for k, w in enumerate(wheels or []):
        here = f"{where}: [[wheels]] #{k + 1}"
        if not isinstance(w, dict):
            raise InputError(f"{here} must be a table")
        for key in w:
            if key not in _OVERRIDE_KEYS:
                raise InputError(f"{here}: unknown key '{key}'")
        match = w.get("steer_joint", w.get("name"))
        if not isinstance(match, str):
            raise InputError(f"{here}: give the wheel's 'name' or 'steer_joint' (a string)")
        if match not in by_key:
            known = ", ".join(f"{n} ({m.steer_joint})" for n, m in zip(names, modules, strict=True))
            raise InputError(f"{here}: no wheel '{match}' in the description (wheels: {known})")
        per_wheel[by_key[match]] = {
            k2: v for k2, v in w.items() if k2 not in ("name", "steer_joint")
        }
    built = []
    for n, m, o in zip(names, modules, per_wheel, strict=True):
        radius = o.get("radius", m.radius)
        if radius is None:
            raise InputError(
                f"{where}: wheel joint '{m.drive_joint}': link '{m.wheel_link}' has no cylinder "
                f"to read the radius from (mesh only) and '{base}' is not a footprint frame on "
                "the ground; give it in a platform TOML (urdf = ..., [[wheels]] radius = ...)"
            )
        if isinstance(radius, bool) or not isinstance(radius, int | float) or radius <= 0:
            raise InputError(f"{where}: wheel '{n}': 'radius' must be positive, got {radius!r}")
        built.append(
            {
                "name": n,
                "x": m.x,
                "y": m.y,
                "radius": radius,
                "offset": o.get("offset", m.offset),
                "coupling": o.get("coupling", coupling),
                "steer_joint": m.steer_joint,
                "drive_joint": m.drive_joint,
                "steer_zero": m.steer_zero,
                "steer_neutral": o.get("steer_neutral", 0.0),
            }
        )
    lim = dict(limits or {})
    if "steer_rate" not in lim:
        rates = [m.steer_rate_limit for m in modules]
        if any(r is None for r in rates):
            missing = next(m.steer_joint for m in modules if m.steer_rate_limit is None)
            raise InputError(
                f"{where}: steering joint '{missing}' has no <limit velocity>; give "
                "[limits] steer_rate in a platform TOML"
            )
        lim["steer_rate"] = min(r for r in rates if r is not None)
    if "drive_speed" not in lim:
        speeds = []
        for m, wheel in zip(modules, built, strict=True):
            if m.drive_rate_limit is None:
                raise InputError(
                    f"{where}: wheel joint '{m.drive_joint}' has no <limit velocity>; give "
                    "[limits] drive_speed in a platform TOML"
                )
            speeds.append(m.drive_rate_limit * float(wheel["radius"]))
        lim["drive_speed"] = min(speeds)
    for rate, acc, jerk in (
        ("steer_rate", "steer_accel", "steer_jerk"),
        ("drive_speed", "drive_accel", "drive_jerk"),
    ):
        if acc not in lim and isinstance(lim[rate], int | float):
            lim[acc] = float(lim[rate]) / RAMP_TIME
        if jerk not in lim and isinstance(lim[acc], int | float):
            lim[jerk] = float(lim[acc]) / (0.1 * RAMP_TIME)
    table: dict[str, Any] = {
        "name": name if name is not None else str(robot.robot.name or Path(where).stem),
        "control_rate": control_rate,
        "limits": lim,
        "wheels": built,
    }
    if d_max is not None:  # absent: the platform derives it
        table["d_max"] = d_max
    return table


def platform_table(path: str | Path, *, base_link: str | None = None) -> dict[str, Any]:
    """The platform table of a ``.urdf`` or ``.xacro`` file alone (defaults as in the module
    doc); :func:`icmplan.platform.load_platform` builds the Platform from it."""
    p = Path(path)
    return build_table(_read_robot(p), str(p), base_link=base_link)


def platform_table_from_toml(data: dict[str, Any], path: Path) -> dict[str, Any]:
    """A platform TOML with ``urdf = "robot.urdf"`` (relative to the TOML file)::

    urdf = "robot.urdf"          # or .xacro
    base_link = "base_footprint" # optional
    name = "my-base"             # optional, default: the robot's name
    control_rate = 50.0          # optional, Hz
    coupling = 0.5               # optional, every wheel's kappa
    d_max = 0.3                  # optional
    [limits]                     # any of the [limits] keys; these replace the URDF's
    steer_accel = 40.0
    [[wheels]]                   # optional per-wheel overrides, by name or steer_joint
    steer_joint = "bl_caster_rotation_joint"
    radius = 0.075               # also: offset, coupling, steer_neutral (rad)
    """
    where = str(path)
    for key in data:
        if key not in _TOML_KEYS:
            raise InputError(f"{where}: unknown key '{key}'")
    urdf = data["urdf"]
    if not isinstance(urdf, str) or not urdf:
        raise InputError(f"{where}: 'urdf' must be a file name (relative to the TOML file)")
    for key in ("base_link", "name"):
        if key in data and not isinstance(data[key], str):
            raise InputError(f"{where}: '{key}' must be a string")
    limits = data.get("limits", {})
    if not isinstance(limits, dict):
        raise InputError(f"{where}: 'limits' must be a table")
    wheels = data.get("wheels", [])
    if not isinstance(wheels, list):
        raise InputError(f"{where}: 'wheels' must be an array of tables [[wheels]]")
    for key in ("coupling", "control_rate", "d_max"):
        v = data.get(key, 0.0)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise InputError(f"{where}: '{key}' must be a number, got {v!r}")
    if "d_max" in data and data["d_max"] <= 0:
        raise InputError(f"{where}: 'd_max' must be positive, got {data['d_max']!r}")
    robot = _read_robot(path.parent / urdf)
    return build_table(
        robot,
        where,
        base_link=data.get("base_link"),
        name=data.get("name"),
        limits=limits,
        wheels=wheels,
        coupling=float(data.get("coupling", 0.0)),
        control_rate=data.get("control_rate", 50.0),
        d_max=float(data["d_max"]) if "d_max" in data else None,
    )
