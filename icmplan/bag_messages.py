"""ROS message objects of a run, step by step, for :func:`icmplan.bag.run_mcap_writer`.

:class:`Messages` builds rosbags message objects (every unnamed field at its zero default) from
a typestore; :class:`RunMessages` builds every per-step message of a run bag (the topics of
:data:`STEP_TOPICS`, documented in :mod:`icmplan.bag`). Split from :mod:`icmplan.bag` (issue 14).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from icmplan.platform import Platform

#: The ICM marker is drawn while the planar ICM is within this distance of the robot, m.
ICM_RANGE = 5.0
#: The topic of every per-step array's row, exact (read back by :func:`icmplan.bag.read_run_mcap`).
RUN_TOPIC = "/icmplan/run"

_NUMPY = {
    "bool": np.bool_,
    "byte": np.uint8,
    "char": np.uint8,
    "octet": np.uint8,
    "uint8": np.uint8,
    "int8": np.int8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
}


class Messages:
    """Builds rosbags message objects with every unnamed field at its zero default."""

    def __init__(self, ts: Any) -> None:
        self.ts = ts
        self._cache: dict[str, dict[str, Any]] = {}

    def _default(self, node: Any) -> Any:
        from rosbags.interfaces import Nodetype

        kind, spec = node
        if kind == Nodetype.BASE:
            base = spec[0]
            return "" if base == "string" else (False if base == "bool" else _NUMPY[base](0))
        if kind == Nodetype.NAME:
            return self.make(spec)
        sub, count = spec
        if sub[0] == Nodetype.BASE and sub[1][0] in _NUMPY:
            return np.zeros(count if kind == Nodetype.ARRAY else 0, dtype=_NUMPY[sub[1][0]])
        return [self._default(sub) for _ in range(count if kind == Nodetype.ARRAY else 0)]

    def make(self, typename: str, **fields: Any) -> Any:
        defaults = self._cache.get(typename)
        if defaults is None:  # built once per type; shared defaults are only ever read
            _, defs = self.ts.fielddefs[typename]
            defaults = self._cache[typename] = {name: self._default(node) for name, node in defs}
        return self.ts.types[typename](**{**defaults, **fields})


#: The per-step topics of a run bag and their types, in the order their connections are added
#: (after ``/icmplan/meta``) and their messages written each step; ``/joint_states`` only for a
#: run with the executed wheel states.
STEP_TOPICS = (
    ("/cmd_vel", "geometry_msgs/msg/TwistStamped"),
    ("/icmplan/wheel_setpoints", "sensor_msgs/msg/JointState"),
    ("/joint_states", "sensor_msgs/msg/JointState"),
    ("/odom", "nav_msgs/msg/Odometry"),
    ("/tf", "tf2_msgs/msg/TFMessage"),
    ("/icmplan/markers", "visualization_msgs/msg/MarkerArray"),
    ("/icmplan/slip", "std_msgs/msg/Float64"),
    ("/icmplan/mode", "std_msgs/msg/Int32"),
    (RUN_TOPIC, "std_msgs/msg/Float64MultiArray"),
)


class RunMessages(Messages):
    """The messages of one run, step by step (for :func:`icmplan.bag.run_mcap_writer`)."""

    def __init__(self, ts: Any, run: Any, plat: Platform, stamps: np.ndarray) -> None:
        from icmplan.kinematics import drive_command, icm_to_twist

        super().__init__(ts)
        self.run, self.stamps, self.w = run, stamps, run.n_wheels
        steer_names, drive_names = plat.joint_names
        self.names = [*steer_names, *drive_names]
        zeros, dt = plat.steer_zeros, run.dt
        self.setpoints = np.hstack(
            [
                np.asarray(run.steer) - zeros,
                np.cumsum(drive_command(plat, run.wheel_speed, run.steer_rate), axis=0) * dt,
                run.steer_rate,
                drive_command(plat, run.wheel_speed, run.steer_rate),
            ]
        )
        self.actual = None
        if run.steer_actual is not None and run.speed_actual is not None:
            steer, speed = np.asarray(run.steer_actual), np.asarray(run.speed_actual)
            rate = np.diff(np.vstack([run.initial_steer[None, :], steer]), axis=0) / dt
            drive = np.asarray(drive_command(plat, speed, rate))
            self.actual = np.hstack([steer - zeros, np.cumsum(drive, axis=0) * dt, rate, drive])
        # Planar ICM of the controller's output and the axles it should sit on.
        out_twist = np.asarray(icm_to_twist(np.asarray(run.icm), plat.d_max))
        with np.errstate(divide="ignore", invalid="ignore"):
            self.icm_xy = np.stack(
                [-out_twist[:, 1] / out_twist[:, 2], out_twist[:, 0] / out_twist[:, 2]], 1
            )
        self.icm_on = np.all(np.isfinite(self.icm_xy), axis=1) & (
            np.hypot(*self.icm_xy.T) <= ICM_RANGE
        )
        self.axle_steer = np.asarray(
            run.steer_actual if run.steer_actual is not None else run.steer
        )
        self.axes, self.offsets = plat.axes, plat.offsets

    def header(self, k: int, frame: str) -> Any:
        sec, nsec = divmod(int(self.stamps[k]), 1_000_000_000)
        return self.make(
            "std_msgs/msg/Header",
            stamp=self.make("builtin_interfaces/msg/Time", sec=sec, nanosec=nsec),
            frame_id=frame,
        )  # fmt: skip

    def vec(self, x: Any, y: Any, z: float = 0.0, kind: str = "Vector3") -> Any:
        return self.make(f"geometry_msgs/msg/{kind}", x=float(x), y=float(y), z=float(z))

    def quat(self, heading: float) -> Any:
        return self.make(
            "geometry_msgs/msg/Quaternion",
            x=0.0, y=0.0, z=math.sin(heading / 2), w=math.cos(heading / 2),
        )  # fmt: skip

    def color(self, r: float, g: float, b: float) -> Any:
        return self.make("std_msgs/msg/ColorRGBA", r=r, g=g, b=b, a=1.0)

    def joint_state(self, k: int, row: np.ndarray) -> Any:
        w = self.w
        return self.make(
            "sensor_msgs/msg/JointState",
            header=self.header(k, ""),
            name=self.names,
            position=np.ascontiguousarray(row[: 2 * w]),
            velocity=np.ascontiguousarray(row[2 * w :]),
        )

    def markers(self, k: int) -> Any:
        vec, quat, color, header = self.vec, self.quat, self.color, self.header
        icm_xy, icm_on = self.icm_xy, self.icm_on
        s = self.axle_steer[k]
        cx = self.axes[:, 0] + self.offsets * np.sin(s)
        cy = self.axes[:, 1] - self.offsets * np.cos(s)
        pts = []
        for i in range(self.w):
            if icm_on[k]:
                end = (icm_xy[k, 0], icm_xy[k, 1])
            else:
                end = (cx[i] - 0.3 * math.sin(s[i]), cy[i] + 0.3 * math.cos(s[i]))
            pts += [vec(cx[i], cy[i], kind="Point"), vec(*end, kind="Point")]
        pose0 = self.make(
            "geometry_msgs/msg/Pose", position=vec(0, 0, kind="Point"), orientation=quat(0)
        )
        sphere_pose = self.make(
            "geometry_msgs/msg/Pose",
            position=vec(
                icm_xy[k, 0] if icm_on[k] else 0.0, icm_xy[k, 1] if icm_on[k] else 0.0, kind="Point"
            ),
            orientation=quat(0),
        )
        return self.make(
            "visualization_msgs/msg/MarkerArray",
            markers=[
                self.make(
                    "visualization_msgs/msg/Marker",
                    header=header(k, "base_link"), ns="icm", id=0, type=2,
                    action=0 if icm_on[k] else 2, pose=sphere_pose, scale=vec(0.06, 0.06, 0.06),
                    color=color(0.9, 0.2, 0.1),
                ),
                self.make(
                    "visualization_msgs/msg/Marker",
                    header=header(k, "base_link"), ns="wheel_axes", id=0, type=5, action=0,
                    pose=pose0, scale=vec(0.01, 0.0, 0.0), color=color(0.1, 0.4, 0.9), points=pts,
                ),
            ],
        )  # fmt: skip

    def twist(self, tw: np.ndarray) -> Any:
        return self.make(
            "geometry_msgs/msg/Twist",
            linear=self.vec(tw[0], tw[1]),
            angular=self.vec(0, 0, tw[2]),
        )

    def step(self, k: int, row: np.ndarray, row_layout: Any) -> list[tuple[str, Any]]:
        """The messages of step ``k`` as (topic, message), in the order of STEP_TOPICS."""
        run, make, vec, quat, header = self.run, self.make, self.vec, self.quat, self.header
        pose = run.pose[k]
        cmd = make(
            "geometry_msgs/msg/TwistStamped",
            header=header(k, "base_link"),
            twist=self.twist(run.cmd[k]),
        )
        out = [
            ("/cmd_vel", cmd),
            ("/icmplan/wheel_setpoints", self.joint_state(k, self.setpoints[k])),
        ]
        if self.actual is not None:
            out.append(("/joint_states", self.joint_state(k, self.actual[k])))
        pose_msg = make(
            "geometry_msgs/msg/Pose",
            position=vec(pose[0], pose[1], kind="Point"),
            orientation=quat(pose[2]),
        )
        odom = make(
            "nav_msgs/msg/Odometry",
            header=header(k, "odom"),
            child_frame_id="base_link",
            pose=make("geometry_msgs/msg/PoseWithCovariance", pose=pose_msg),
            twist=make("geometry_msgs/msg/TwistWithCovariance", twist=self.twist(run.twist[k])),
        )
        tf = make(
            "geometry_msgs/msg/TransformStamped",
            header=header(k, "odom"),
            child_frame_id="base_link",
            transform=make(
                "geometry_msgs/msg/Transform",
                translation=vec(pose[0], pose[1]),
                rotation=quat(pose[2]),
            ),
        )
        return [
            *out,
            ("/odom", odom),
            ("/tf", make("tf2_msgs/msg/TFMessage", transforms=[tf])),
            ("/icmplan/markers", self.markers(k)),
            ("/icmplan/slip", make("std_msgs/msg/Float64", data=float(run.slip[k]))),
            ("/icmplan/mode", make("std_msgs/msg/Int32", data=int(run.mode[k]))),
            (RUN_TOPIC, make("std_msgs/msg/Float64MultiArray", layout=row_layout, data=row)),
        ]
