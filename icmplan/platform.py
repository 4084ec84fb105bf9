"""Platform model: wheel modules, actuator limits, presets and the TOML platform file (SPEC §§2–4).

Robot frame as in REP-103 (x forward, y left, z up), SI units, angles counter-clockwise.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from icmplan.errors import InputError

__all__ = [
    "MAX_CONTROL_RATE",
    "MAX_GEOMETRY",
    "MIN_AXIS_DISTANCE",
    "Limits",
    "Platform",
    "Wheel",
    "load_platform",
]

#: Largest |x|, |y|, |offset| and radius of a wheel, m: beyond it the kinematics' squares
#: overflow long before (1e154) and no base is that large.
MAX_GEOMETRY = 1e3
#: Two steering axes closer than this, m, are one module (1 mm: no two modules fit closer).
MIN_AXIS_DISTANCE = 1e-3
#: Fastest control cycle, Hz.
MAX_CONTROL_RATE = 1e4


def _positive(where: str, name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(f"{where}: '{name}' must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v <= 0.0:
        raise InputError(f"{where}: '{name}' must be positive and finite, got {value!r}")
    return v


def _finite(where: str, name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(f"{where}: '{name}' must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise InputError(f"{where}: '{name}' must be finite, got {value!r}")
    return v


def _geometry(where: str, name: str, value: float) -> float:
    if abs(value) > MAX_GEOMETRY:
        raise InputError(
            f"{where}: '{name}' = {value:g} m is out of range (at most {MAX_GEOMETRY:g} m)"
        )
    return value


@dataclass(frozen=True)
class Wheel:
    """One steerable standard wheel module.

    Attributes
    ----------
    name : str
        Label used in plots and tables (``"fl"``).
    x, y : float
        Steering-axis position, m, robot frame.
    radius : float
        Wheel radius R, m.
    offset : float
        Lateral offset d between steering axis and contact point, m (paper eqs. 13–14: contact
        point = axis + d·(sin s, −cos s) at steering angle s). 0 for a centred wheel.
    coupling : float
        Steer–drive gear coupling kappa, wheel rad per steering rad (Care-O-bot 3: 0.5).
    steer_joint, drive_joint : str
        The robot's joint names (URDF, joint states in a bag); "" = ``<name>_steer_joint`` and
        ``<name>_drive_joint`` (see :attr:`Platform.joint_names`).
    steer_zero : float
        Steering angle s (rolling direction, SPEC §2) at steering-joint position 0, rad: the
        joint position is ``s − steer_zero``. Nonzero when the description turns the steering
        joint's frame or its drive axis (a wheel axis ``0 -1 0`` rolls along −x: pi). The
        kinematics use s only; this maps s to the robot's own joint positions.
    steer_neutral : float
        The robot's steering-joint position at rest (after homing), rad (Care-O-bot 4's back
        wheel: −pi). Runs start there when the scenario gives no initial angles.
    """

    name: str
    x: float
    y: float
    radius: float
    offset: float = 0.0
    coupling: float = 0.0
    steer_joint: str = ""
    drive_joint: str = ""
    steer_zero: float = 0.0
    steer_neutral: float = 0.0

    def __post_init__(self) -> None:
        where = f"wheel '{self.name}'"
        for name in ("x", "y", "offset"):
            v = _geometry(where, name, _finite(where, name, getattr(self, name)))
            object.__setattr__(self, name, v)
        r = _geometry(where, "radius", _positive(where, "radius", self.radius))
        object.__setattr__(self, "radius", r)
        object.__setattr__(self, "coupling", _finite(where, "coupling", self.coupling))
        object.__setattr__(self, "steer_zero", _finite(where, "steer_zero", self.steer_zero))
        object.__setattr__(
            self, "steer_neutral", _finite(where, "steer_neutral", self.steer_neutral)
        )
        for key in ("steer_joint", "drive_joint"):
            if not isinstance(getattr(self, key), str):
                raise InputError(f"{where}: '{key}' must be a string")

    @property
    def comp_factor(self) -> float:
        """Drive compensation ``d/R − kappa``, wheel rad/s per steering rad/s (SPEC §2)."""
        return self.offset / self.radius - self.coupling


@dataclass(frozen=True)
class Limits:
    """Actuator and command limits of every wheel module (SPEC §4).

    Attributes
    ----------
    steer_rate : float
        |steering rate| bound, rad/s.
    steer_accel : float
        |steering acceleration| bound, rad/s².
    drive_speed : float
        |drive speed| bound at the contact point, m/s (the motor's wheel-rate limit times R).
    drive_accel : float
        |drive acceleration| bound, m/s².
    steer_jerk, drive_jerk : float
        Jerk bounds used by the Ruckig smoothing, rad/s³ and m/s³.
    max_translation, max_rotation : float or None
        Largest commanded |(vx, vy)|, m/s, and |omega|, rad/s; None = unbounded.
    """

    steer_rate: float
    steer_accel: float
    drive_speed: float
    drive_accel: float
    steer_jerk: float = 400.0
    drive_jerk: float = 20.0
    max_translation: float | None = None
    max_rotation: float | None = None

    def __post_init__(self) -> None:
        for name in ("steer_rate", "steer_accel", "drive_speed", "drive_accel"):
            object.__setattr__(self, name, _positive("limits", name, getattr(self, name)))
        for name in ("steer_jerk", "drive_jerk"):
            object.__setattr__(self, name, _positive("limits", name, getattr(self, name)))
        for name in ("max_translation", "max_rotation"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _positive("limits", name, value))

    def scaled_steering(self, factor: float) -> Limits:
        """Limits with steering rate, acceleration and jerk divided by ``factor`` (slower base)."""
        return replace(
            self,
            steer_rate=self.steer_rate / factor,
            steer_accel=self.steer_accel / factor,
            steer_jerk=self.steer_jerk / factor,
        )


_PLATFORM_KEYS = {"name", "d_max", "control_rate", "limits", "wheels"}
_LIMIT_KEYS = {
    "steer_rate",
    "steer_accel",
    "drive_speed",
    "drive_accel",
    "steer_jerk",
    "drive_jerk",
    "max_translation",
    "max_rotation",
}
_LIMIT_REQUIRED = ("steer_rate", "steer_accel", "drive_speed", "drive_accel")
_WHEEL_OPTIONAL = ("steer_joint", "drive_joint", "steer_zero", "steer_neutral")
_WHEEL_KEYS = {"name", "x", "y", "offset", "radius", "coupling", *_WHEEL_OPTIONAL}
_WHEEL_REQUIRED = ("name", "x", "y", "radius")


@dataclass(frozen=True)
class Platform:
    """A base with two or more steerable standard wheels.

    Attributes
    ----------
    name : str
    wheels : tuple of Wheel
        Two or more modules with distinct steering axes.
    limits : Limits
    d_max : float
        Scale of the rotation in the scaled twist ``t* = (vx, vy, omega·d_max)``, m. Given as
        None (the default) it is derived: the largest distance of a steering axis from the
        robot origin (0.0, the former spelling of "derive it", is read as None).
    control_rate : float
        Control cycle, Hz.
    """

    name: str
    wheels: tuple[Wheel, ...]
    limits: Limits
    d_max: float
    control_rate: float
    _xy: np.ndarray = field(init=False, repr=False, compare=False)

    def __init__(
        self,
        name: str,
        wheels: tuple[Wheel, ...],
        limits: Limits,
        d_max: float | None = None,
        control_rate: float = 50.0,
    ) -> None:
        # Written out (not the generated one) so that d_max can be None here while the
        # attribute is always the resolved float.
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "wheels", wheels)
        object.__setattr__(self, "limits", limits)
        object.__setattr__(self, "d_max", d_max)
        object.__setattr__(self, "control_rate", control_rate)
        self.__post_init__()

    def __post_init__(self) -> None:
        wheels = tuple(self.wheels)
        object.__setattr__(self, "wheels", wheels)
        if len(wheels) < 2:
            raise InputError(f"platform '{self.name}': needs two or more wheels, got {len(wheels)}")
        names = [w.name for w in wheels]
        if len(set(names)) != len(names):
            raise InputError(f"platform '{self.name}': wheel names must be distinct, got {names}")
        xy = np.array([[w.x, w.y] for w in wheels], dtype=float)
        for i in range(len(wheels)):
            for j in range(i):
                dist = float(np.hypot(*(xy[i] - xy[j])))
                if dist < MIN_AXIS_DISTANCE:
                    raise InputError(
                        f"platform '{self.name}': wheels '{names[j]}' and '{names[i]}' have "
                        f"coincident steering axes ({dist:.3g} m apart, at least "
                        f"{MIN_AXIS_DISTANCE * 1e3:g} mm needed)"
                    )
        object.__setattr__(self, "_xy", xy)
        if self.d_max is None or self.d_max == 0.0:
            object.__setattr__(self, "d_max", float(np.max(np.hypot(xy[:, 0], xy[:, 1]))))
        d_max = _positive(f"platform '{self.name}'", "d_max", self.d_max)
        if not 1e-6 <= d_max <= 10 * MAX_GEOMETRY:
            raise InputError(
                f"platform '{self.name}': 'd_max' = {d_max:g} m is out of range "
                f"(1e-6 to {10 * MAX_GEOMETRY:g} m)"
            )
        object.__setattr__(self, "d_max", d_max)
        rate = _positive(f"platform '{self.name}'", "control_rate", self.control_rate)
        if rate > MAX_CONTROL_RATE:
            raise InputError(
                f"platform '{self.name}': 'control_rate' = {rate:g} Hz is out of range "
                f"(at most {MAX_CONTROL_RATE:g} Hz)"
            )
        object.__setattr__(self, "control_rate", rate)

    # ----------------------------------------------------------------- derived arrays
    @property
    def n_wheels(self) -> int:
        return len(self.wheels)

    @property
    def dt(self) -> float:
        """Control period, s."""
        return 1.0 / self.control_rate

    @property
    def axes(self) -> np.ndarray:
        """Steering-axis positions, shape (W, 2), m, robot frame (a copy)."""
        return self._xy.copy()

    @property
    def offsets(self) -> np.ndarray:
        """Contact-point offsets d, shape (W,), m."""
        return np.array([w.offset for w in self.wheels])

    @property
    def radii(self) -> np.ndarray:
        """Wheel radii R, shape (W,), m."""
        return np.array([w.radius for w in self.wheels])

    @property
    def comp_factors(self) -> np.ndarray:
        """Drive compensation ``d/R − kappa`` per wheel, shape (W,)."""
        return np.array([w.comp_factor for w in self.wheels])

    @property
    def joint_names(self) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """``(steering joints, drive joints)``, one name per wheel each (defaults from names)."""
        steer = tuple(w.steer_joint or f"{w.name}_steer_joint" for w in self.wheels)
        drive = tuple(w.drive_joint or f"{w.name}_drive_joint" for w in self.wheels)
        return steer, drive

    @property
    def steer_zeros(self) -> np.ndarray:
        """Steering angle at joint position 0 per wheel, shape (W,), rad (``Wheel.steer_zero``)."""
        return np.array([w.steer_zero for w in self.wheels])

    @property
    def rest_steer(self) -> tuple[float, ...] | None:
        """Steering angles s at rest (``steer_neutral + steer_zero``), rad; None if all are 0."""
        s = tuple(w.steer_neutral + w.steer_zero for w in self.wheels)
        return s if any(a != 0.0 for a in s) else None

    def with_limits(self, limits: Limits) -> Platform:
        return replace(self, limits=limits)

    def __repr__(self) -> str:
        return (
            f"Platform(name={self.name!r}, wheels={[w.name for w in self.wheels]}, "
            f"d_max={self.d_max:.4f}, control_rate={self.control_rate:g}, limits={self.limits!r})"
        )

    # ----------------------------------------------------------------- presets
    @classmethod
    def care_o_bot_3(cls) -> Platform:
        """The Care-O-bot 3 base (SPEC §3).

        Source: ipa320/cob_robots@hydro_dev(a1e5a49c) cob_hardware_config/cob3-3/config/base:
        Platform.ini [Geom] Wheel{1..4}X/YPos = ±235/±185 mm, RadiusWheel = 75 mm,
        DistSteerAxisToDriveWheelCenter = 22 mm; [DrivePrms] SteerDriveCoupling = 0.5,
        MaxDriveRate = 12.267 rad/s (0.92 m/s at R = 0.075); MotionCtrl.ini [SteerCtrl]
        DPhiMax = 10 rad/s, DDPhiMax = 40 rad/s²; CanCtrl.ini [Drive] AccIncrS = 500000 ->
        25.6 rad/s² at the wheel (1.92 m/s²); [Thread] ThrUCarrCycleTimeS = 0.02 s;
        cob_undercarriage_ctrl max_trans_velocity 1.1 m/s, max_rot_velocity 1.8 rad/s.
        Joint names {fl,bl,br,fr}_caster_rotation_joint and *_caster_r_wheel_joint:
        ipa320/cob_driver@60debc8e cob_undercarriage_ctrl/ros/src/cob_undercarriage_ctrl.cpp.
        The jerk bounds are not in the public configuration: 400 rad/s³ and 20 m/s³ are ours.
        """
        wheels = tuple(
            Wheel(
                name,
                x,
                y,
                radius=0.075,
                offset=0.022,
                coupling=0.5,
                steer_joint=f"{name}_caster_rotation_joint",
                drive_joint=f"{name}_caster_r_wheel_joint",
            )
            for name, x, y in (
                ("fl", 0.235, 0.185),
                ("bl", -0.235, 0.185),
                ("br", -0.235, -0.185),
                ("fr", 0.235, -0.185),
            )
        )
        limits = Limits(
            steer_rate=10.0,
            steer_accel=40.0,
            drive_speed=0.92,
            drive_accel=1.92,
            steer_jerk=400.0,
            drive_jerk=20.0,
            max_translation=1.1,
            max_rotation=1.8,
        )
        return cls("care-o-bot-3", wheels, limits, control_rate=50.0)

    @classmethod
    def care_o_bot_4(cls) -> Platform:
        """The Care-O-bot 4 base: three steered wheels, front-left, back, front-right.

        Sources (ipa320/cob_robots, 4am-robotics/cob_common and cob_control on GitHub):

        - Steering axes (0.12422, ±0.21515) and (−0.24844, 0) m: cob_common
          cob_description/urdf/cob4_base/base.urdf.xacro, caster_offset_x = 0.24844 (front
          wheels at x/2, the back wheel at −x), caster_offset_y = 0.21515; the same in
          cob_robots@c2537f75 cob_hardware_config/cob4-2/config/base/Platform.ini Wheel{1..3}
          X/YPos = 124.22/±215.15, −248.44/0 mm.
        - R = 0.0782 m: base.urdf.xacro caster_offset_z = 0.0782, the steering joints' height
          above base_footprint, which cob_control cob_omni_drive_controller/src/param_parser.cpp
          (parseWheelGeom) takes as the wheel radius when the controller config sets none
          (cob_robots cob_hardware_config/robots/cob4/config/cob4_base_controller.yaml does not).
        - d = 0, kappa = 0: cob_common cob_description/urdf/drive_wheel/drive_wheel.urdf.xacro
          caster_wheel_offset_y = 0.0 (param_parser reads the offset from the drive joint's
          origin); no steer_drive_coupling in the controller config (parser default 0.0);
          Platform.ini DistSteerAxisToDriveWheelCenter = 0, Wheel{1..3}SteerDriveCoupling = 0.
        - Steering 12 rad/s, 17 rad/s²: cob_robots@2a882ed4
          cob_hardware_config/cob4-2/config/base_controller.yaml twist_controller defaults
          steer_ctrl d_phi_max = 12.0, dd_phi_max = 17.0 (later configs, e.g.
          robots/cob4/config/cob4_base_controller.yaml, use 10 and 40).
        - Back wheel neutral −180°: the same file, wheels[1] steer_neutral_position = −180.0
          (the angle after homing: cob_omni_drive_controller UndercarriageCtrlGeom.h starts the
          wheel state there); joint names fl/b/fr_caster_rotation_joint and
          *_caster_r_wheel_joint from robots/cob4/config/cob4_base_controller.yaml.
        - Drive 19.95 rad/s at the wheel (1.5601 m/s at R): drive_wheel.urdf.xacro via
          cob4_base/base.urdf.xacro drive_vel = 19.95, the drive joints' <limit velocity>, which
          param_parser.cpp uses as max_drive_rate.
        - Drive acceleration 1000 °/s² at the wheel (17.453 rad/s², 1.3648 m/s²):
          robots/cob4/config/cob4_base_driver.yaml defaults dcf_overlay "6083" profile
          acceleration = 1000000 in the drives' 0.001° units (its vel_from_device converts
          them with deg2rad(1000·Δpos/Δt)).
        - Control cycle 50 Hz: cob4_base_driver.yaml sync interval_ms = 20.
        - Command limits 1.0 m/s, 1.2 rad/s: robots/cob4/config/velocity_smoother.yaml
          speed_lim_vy = 1.0 (speed_lim_vx = 1.2; ours bounds |(vx, vy)|, so the smaller),
          speed_lim_w = 1.2.

        The jerk bounds are not in the public configuration: 170 rad/s³ and 14 m/s³ are ours
        (about ten times the acceleration bound per second, as for the Care-O-bot 3 preset).
        """
        wheels = (
            Wheel(
                "fl", 0.12422, 0.21515, radius=0.0782,
                steer_joint="fl_caster_rotation_joint", drive_joint="fl_caster_r_wheel_joint",
            ),
            Wheel(
                "b", -0.24844, 0.0, radius=0.0782,
                steer_joint="b_caster_rotation_joint", drive_joint="b_caster_r_wheel_joint",
                steer_neutral=-math.pi,
            ),
            Wheel(
                "fr", 0.12422, -0.21515, radius=0.0782,
                steer_joint="fr_caster_rotation_joint", drive_joint="fr_caster_r_wheel_joint",
            ),
        )  # fmt: skip
        limits = Limits(
            steer_rate=12.0,
            steer_accel=17.0,
            drive_speed=19.95 * 0.0782,
            drive_accel=math.radians(1000.0) * 0.0782,
            steer_jerk=170.0,
            drive_jerk=14.0,
            max_translation=1.0,
            max_rotation=1.2,
        )
        return cls("care-o-bot-4", wheels, limits, control_rate=50.0)

    # ----------------------------------------------------------------- TOML
    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "platform") -> Platform:
        """Build from a parsed platform-file table (SPEC §4); errors name ``where`` and the key."""
        _check_keys(data, _PLATFORM_KEYS, ("name", "limits", "wheels"), where)
        if not isinstance(data["name"], str):
            raise InputError(f"{where}: 'name' must be a string")
        lim = data["limits"]
        if not isinstance(lim, dict):
            raise InputError(f"{where}: 'limits' must be a table")
        _check_keys(lim, _LIMIT_KEYS, _LIMIT_REQUIRED, f"{where}: [limits]")
        wheels_raw = data["wheels"]
        if not isinstance(wheels_raw, list):
            raise InputError(f"{where}: 'wheels' must be an array of tables [[wheels]]")
        wheels = []
        for k, w in enumerate(wheels_raw):
            if not isinstance(w, dict):
                raise InputError(f"{where}: [[wheels]] #{k + 1} must be a table")
            _check_keys(w, _WHEEL_KEYS, _WHEEL_REQUIRED, f"{where}: [[wheels]] #{k + 1}")
            if not isinstance(w["name"], str):
                raise InputError(f"{where}: [[wheels]] #{k + 1}: 'name' must be a string")
            try:
                wheels.append(Wheel(**w))
            except InputError as exc:
                raise InputError(f"{where}: {exc}") from None
        if "d_max" in data:
            # In a file an absent key derives it; 0 is a bad value.
            _positive(where, "d_max", data["d_max"])
        try:
            return cls(
                name=data["name"],
                wheels=tuple(wheels),
                limits=Limits(**lim),
                d_max=data.get("d_max"),
                control_rate=data.get("control_rate", 50.0),
            )
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None

    @classmethod
    def from_toml(cls, path: str | Path) -> Platform:
        """Read a platform file (SPEC §4). Raises InputError naming the file and key at fault."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise InputError(f"{path}: cannot read platform file ({exc.strerror})") from None
        except UnicodeDecodeError as exc:
            raise InputError(
                f"{path}: malformed TOML: not UTF-8 text (byte {exc.start}: {exc.reason})"
            ) from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"{path}: malformed TOML: {exc}") from None
        if isinstance(data, dict) and "urdf" in data:  # geometry from a robot description
            from icmplan.urdf import platform_table_from_toml

            return cls.from_dict(platform_table_from_toml(data, path), where=str(path))
        return cls.from_dict(data, where=str(path))

    def to_dict(self) -> dict[str, Any]:
        """The platform-file table (SPEC §4); ``from_dict(p.to_dict()) == p``."""
        lim = {
            k: getattr(self.limits, k)
            for k in sorted(_LIMIT_KEYS)
            if getattr(self.limits, k) is not None
        }
        return {
            "name": self.name,
            "d_max": self.d_max,
            "control_rate": self.control_rate,
            "limits": lim,
            "wheels": [
                {
                    "name": w.name,
                    "x": w.x,
                    "y": w.y,
                    "offset": w.offset,
                    "radius": w.radius,
                    "coupling": w.coupling,
                    **{
                        k: getattr(w, k)
                        for k in _WHEEL_OPTIONAL
                        if getattr(w, k) != Wheel.__dataclass_fields__[k].default
                    },
                }
                for w in self.wheels
            ],
        }

    def to_toml(self) -> str:
        """The platform file text; ``Platform.from_toml`` reads it back to an equal platform."""
        d = self.to_dict()
        lines = [
            f"name = {_toml_str(d['name'])}",
            f"d_max = {d['d_max']!r}",
            f"control_rate = {d['control_rate']!r}",
            "",
            "[limits]",
        ]
        lines += [f"{k} = {v!r}" for k, v in d["limits"].items()]
        for w in d["wheels"]:
            lines += ["", "[[wheels]]", f"name = {_toml_str(w['name'])}"]
            lines += [f"{k} = {w[k]!r}" for k in ("x", "y", "offset", "radius", "coupling")]
            lines += [
                f"{k} = {_toml_str(w[k]) if isinstance(w[k], str) else repr(w[k])}"
                for k in _WHEEL_OPTIONAL
                if k in w
            ]
        return "\n".join(lines) + "\n"


def _toml_str(s: str) -> str:
    """A TOML basic string: quote, backslash and control characters escaped (TOML 1.0)."""
    out = []
    for ch in s:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _check_keys(
    table: dict[str, Any], allowed: set[str], required: tuple[str, ...], where: str
) -> None:
    for key in table:
        if key not in allowed:
            raise InputError(f"{where}: unknown key '{key}'")
    for key in required:
        if key not in table:
            raise InputError(f"{where}: missing key '{key}'")


PRESETS = {"care-o-bot-3": Platform.care_o_bot_3, "care-o-bot-4": Platform.care_o_bot_4}


def load_platform(spec: str | Path | Platform | None, *, base_link: str | None = None) -> Platform:
    """A preset name (``"care-o-bot-3"``), a TOML path, a robot description (``.urdf``,
    ``.xacro``; ``base_link`` picks its base frame), or a Platform; None = Care-O-bot 3."""
    if spec is None:
        return Platform.care_o_bot_3()
    if isinstance(spec, Platform):
        return spec
    key = str(spec)
    if key in PRESETS:
        return PRESETS[key]()
    path = Path(key)
    if path.suffix.lower() in (".urdf", ".xacro"):
        from icmplan.urdf import platform_table

        return Platform.from_dict(platform_table(path, base_link=base_link), where=key)
    if path.suffix.lower() != ".toml" and not path.exists():
        raise InputError(
            f"--platform: '{key}' is neither a preset ({', '.join(PRESETS)}) nor a TOML file"
        )
    return Platform.from_toml(path)
