"""ROS 2 bags in and out, without a ROS installation (``rosbags``; extra ``icmplan[ros]``).

In: :func:`bag_commands` reads ``geometry_msgs/msg/Twist`` or ``TwistStamped`` commands from
a rosbag2 folder (sqlite3 or MCAP storage) or a single ``.mcap`` file as hold knots
(``load_scenario`` makes a Scenario of them). Each message's time is its header stamp for
``TwistStamped`` (the receive time where the stamp is zero, i.e. unset) and the bag's receive
time for ``Twist``; time 0 is the first message. The command is the latest message's twist
(``linear.x``, ``linear.y``, ``angular.z``) held until the next one, and zero from
``cmd_timeout`` s after a message when no newer one came (the base controller's watchdog); the
scenario ends ``cmd_timeout`` s after the last message.

Out: :func:`write_run_mcap` writes a run as a ROS 2 bag in one MCAP file (cdr-serialised
standard messages, opened by Foxglove and ``ros2 bag play``); :func:`read_run_mcap` reads it
back to the same arrays, bit for bit, from its ``/icmplan/run`` rows. Topics (stamps: the run's
``t`` plus a start time):

==========================  ===================================  ==============================
topic                       type                                 content
==========================  ===================================  ==============================
/icmplan/meta               std_msgs/msg/String                  JSON: the run's meta, row
                                                                 layout, steer_init (once,
                                                                 transient-local)
/cmd_vel                    geometry_msgs/msg/TwistStamped       ``cmd`` (base_link)
/icmplan/wheel_setpoints    sensor_msgs/msg/JointState           steering joints: position
                                                                 ``steer − steer_zero`` and
                                                                 ``steer_rate``; drive joints:
                                                                 velocity = drive command
                                                                 ``v/R + (d/R − kappa)·ṡ``,
                                                                 position its integral
/joint_states               sensor_msgs/msg/JointState           the same for the executed
                                                                 ``steer_actual``,
                                                                 ``speed_actual`` (if present)
/odom                       nav_msgs/msg/Odometry                ``pose`` and ``twist``, odom ->
                                                                 base_link
/tf                         tf2_msgs/msg/TFMessage               odom -> base_link
/icmplan/markers            visualization_msgs/msg/MarkerArray   planar ICM (sphere, within
                                                                 :data:`ICM_RANGE`) and each
                                                                 wheel's axle line (to the ICM)
/icmplan/slip               std_msgs/msg/Float64                 ``slip``, m/s
/icmplan/mode               std_msgs/msg/Int32                   ``mode``
/icmplan/run                std_msgs/msg/Float64MultiArray       every per-step array's row,
                                                                 exact (layout in the meta)
==========================  ===================================  ==============================
"""

from __future__ import annotations

import json
import math
import shutil
import struct
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from icmplan.bag_messages import ICM_RANGE, RUN_TOPIC, STEP_TOPICS, RunMessages
from icmplan.errors import InputError
from icmplan.fileio import atomic_write, json_default

if TYPE_CHECKING:
    from icmplan.platform import Platform

__all__ = [
    "ICM_RANGE",
    "TWIST_TYPES",
    "BagCommands",
    "bag_commands",
    "is_bag",
    "read_run_mcap",
    "read_twists",
    "require_ros",
    "run_mcap_writer",
    "write_run_mcap",
]

TWIST_TYPES = ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped")
#: Default watchdog of :func:`load_bag_scenario`, s (Care-O-bot's base controller: 0.5 s).
CMD_TIMEOUT = 0.5
_EXTRA = "pip install 'icmplan[ros]'"
_FORMAT = "icmplan-run-mcap/1"
_META_TOPIC = "/icmplan/meta"
#: Run arrays that are not one row per step.
_NOT_ROWS = ("steer_init",)


def require_ros(what: str = "ROS 2 bags") -> None:
    """Raise InputError naming the extra unless ``rosbags`` can be imported."""
    try:
        import rosbags.highlevel  # noqa: F401
    except ImportError:
        raise InputError(f"{what} need the rosbags package: {_EXTRA}") from None


def _typestore() -> Any:
    require_ros()
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def is_bag(path: str | Path) -> bool:
    """True for a rosbag2 folder (``metadata.yaml``, ``*.mcap`` or ``*.db3`` in it) or a
    ``.mcap`` / ``.db3`` file. Looks at names only; nothing is opened."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file() or any(p.glob("*.mcap")) or any(p.glob("*.db3"))
    return p.suffix.lower() in (".mcap", ".db3")


def _bag_path(p: Path) -> Path:
    if not p.exists():
        raise InputError(f"{p}: no such bag")
    if p.is_file() and p.suffix.lower() == ".db3":
        if not (p.parent / "metadata.yaml").is_file():
            raise InputError(f"{p}: a .db3 file is read with its bag folder's metadata.yaml")
        return p.parent
    return p


@contextmanager
def _reader(path: Path) -> Iterator[Any]:
    """An open rosbags AnyReader; every failure to read becomes one InputError line."""
    _typestore()
    from rosbags.highlevel import AnyReader

    bag = _bag_path(path)
    try:
        reader = AnyReader([bag], default_typestore=_typestore())
        reader.open()
    except Exception as exc:  # rosbags, sqlite3, yaml and struct errors: a bad or corrupt bag
        raise InputError(f"{path}: not a readable ROS 2 bag ({_one_line(exc)})") from None
    try:
        yield reader
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"{path}: corrupt ROS 2 bag ({_one_line(exc)})") from None
    finally:
        try:
            reader.close()
        except Exception:  # closing a half-read corrupt file must not hide the first error
            pass


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


_TWIST = struct.Struct("<6d")
_STAMP = struct.Struct("<iII")


def _decode_twist(raw: Any, stamped: bool) -> tuple[int, float, float, float] | None:
    """``(stamp ns, vx, vy, omega)`` from a little-endian CDR Twist/TwistStamped, else None.

    The layout is fixed by the message definitions (6 float64 after an optional header of
    int32 sec, uint32 nanosec and a string, 8-aligned); anything else goes to rosbags.
    """
    b = bytes(raw)
    if len(b) < 52 or b[0] != 0 or b[1] != 1:
        return None
    pos, stamp = 0, 0
    if stamped:
        sec, nsec, slen = _STAMP.unpack_from(b, 4)
        stamp = sec * 1_000_000_000 + nsec
        pos = (12 + slen + 7) & ~7
    if len(b) < 4 + pos + 48:
        return None
    v = _TWIST.unpack_from(b, 4 + pos)
    return stamp, v[0], v[1], v[5]


def read_twists(path: str | Path, topic: str = "/cmd_vel") -> tuple[np.ndarray, np.ndarray, str]:
    """The twists on ``topic``: times, ns (int64, sorted), ``(vx, vy, omega)`` and the type.

    Times are header stamps for TwistStamped (receive time where a stamp is zero) and receive
    times for Twist; of messages with equal times the last one is kept.

    Raises
    ------
    InputError
        No such topic (the message lists the twist topics there are), an empty topic, a type
        that is not a twist, a non-finite value, or a bag that cannot be read.
    """
    p = Path(path)
    with _reader(p) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            twists = sorted({c.topic for c in reader.connections if c.msgtype in TWIST_TYPES})
            there = (
                f"twist topics: {', '.join(twists)}"
                if twists
                else "no Twist or TwistStamped topics at all (topics: "
                + (", ".join(sorted({c.topic for c in reader.connections})) or "none")
                + ")"
            )
            raise InputError(f"{p}: no topic '{topic}' in the bag; {there}")
        types = sorted({c.msgtype for c in conns})
        bad = [t for t in types if t not in TWIST_TYPES]
        if bad:
            raise InputError(
                f"{p}: topic '{topic}' has type {bad[0]}, not geometry_msgs/msg/Twist or "
                "TwistStamped"
            )
        if len(types) > 1:
            raise InputError(f"{p}: topic '{topic}' mixes types {', '.join(types)}")
        msgtype = types[0]
        stamped = msgtype.endswith("TwistStamped")
        times: list[int] = []
        rows: list[tuple[float, float, float]] = []
        for conn, t_ns, raw in reader.messages(connections=conns):
            fast = _decode_twist(raw, stamped)
            if fast is not None:
                stamp, vx, vy, wz = fast
            else:  # not little-endian CDR as ROS 2 writes it: the general deserializer
                msg = reader.deserialize(raw, conn.msgtype)
                tw = msg.twist if stamped else msg
                st = msg.header.stamp if stamped else None
                stamp = int(st.sec) * 1_000_000_000 + int(st.nanosec) if st is not None else 0
                vx, vy, wz = tw.linear.x, tw.linear.y, tw.angular.z
            times.append(stamp if stamped and stamp != 0 else int(t_ns))
            rows.append((vx, vy, wz))
    if not rows:
        raise InputError(f"{p}: topic '{topic}' has no messages")
    ns = np.array(times, dtype=np.int64)
    values = np.array(rows, dtype=float)
    bad_rows = np.flatnonzero(~np.all(np.isfinite(values), axis=1))
    if bad_rows.size:
        i = int(bad_rows[0])
        raise InputError(
            f"{p}: topic '{topic}' message #{i + 1} has a NaN or infinite twist "
            f"{values[i].tolist()}"
        )
    order = np.argsort(ns, kind="stable")
    ns, values = ns[order], values[order]
    last = np.r_[ns[1:] != ns[:-1], True]
    return ns[last], values[last], msgtype


@dataclass(frozen=True, eq=False)
class BagCommands:
    """A bag's commands as hold knots: what :func:`icmplan.scenario.load_scenario` makes a
    Scenario of (``interp = "hold"``).

    Attributes
    ----------
    name, description, source : str
    duration : float
        s: ``cmd_timeout`` after the last message.
    times : ndarray, shape (m,)
        Knot times, s, from 0 (the first message), increasing.
    values : ndarray, shape (m, 3)
        ``(vx, vy, omega)`` from each knot on; zero rows where the watchdog stops the base.
    """

    name: str
    description: str
    duration: float
    times: np.ndarray
    values: np.ndarray
    source: str


def bag_commands(
    path: str | Path, *, topic: str | None = None, cmd_timeout: float | None = None
) -> BagCommands:
    """The commands on ``topic`` (default ``/cmd_vel``) of a bag as hold knots.

    The command is held between messages and zero from ``cmd_timeout`` s (default 0.5) after a
    message with no newer one; it runs until ``cmd_timeout`` s after the last message (module
    docstring). Raises InputError as :func:`read_twists` does.
    """
    topic = "/cmd_vel" if topic is None else topic
    timeout = CMD_TIMEOUT if cmd_timeout is None else cmd_timeout
    if (
        isinstance(timeout, bool)
        or not isinstance(timeout, int | float)
        or not math.isfinite(timeout)
        or timeout <= 0
    ):
        raise InputError(f"--cmd-timeout must be a positive number of seconds, got {timeout!r}")
    p = Path(path)
    ns, values, msgtype = read_twists(p, topic)
    t = (ns - ns[0]) / 1e9
    gap = np.flatnonzero(np.diff(t) > timeout)
    if t.size:  # the watchdog after the last message ends the scenario rather than zeroing it
        knots = np.concatenate([t, t[gap] + timeout])
        vals = np.concatenate([values, np.zeros((gap.size, 3))])
        order = np.argsort(knots, kind="stable")
        knots, vals = knots[order], vals[order]
    source = "header stamps" if msgtype.endswith("TwistStamped") else "receive times"
    return BagCommands(
        name=p.stem if p.is_file() else p.name,
        description=(
            f"{topic} ({msgtype.rsplit('/', 1)[-1]}, {len(ns)} messages, times from {source}, "
            f"t = 0 at {int(ns[0])} ns) from {p.name}; held, zero after {timeout:g} s without one"
        ),
        duration=float(t[-1] + timeout),
        times=knots,
        values=vals,
        source=str(p),
    )


# ------------------------------------------------------------------------------- runs -> MCAP


def _stamp_ns(stamp: float) -> int:
    if isinstance(stamp, bool) or not isinstance(stamp, int | float) or not math.isfinite(stamp):
        raise InputError(f"--stamp must be a time in seconds, got {stamp!r}")
    if stamp < 0:
        raise InputError(f"--stamp must be 0 or later, got {stamp!r}")
    return round(stamp * 1e9)


def _platform_of(run: Any) -> Platform:
    from icmplan.platform import Platform

    plat = run.meta.get("platform")
    if not isinstance(plat, dict):
        raise InputError("run: meta has no 'platform' (needed for joint names and geometry)")
    try:
        return Platform.from_dict(plat, where="run meta 'platform'")
    except InputError as exc:
        raise InputError(f"run: {exc}") from None


def write_run_mcap(
    run: Any, path: str | Path, *, platform: Platform | None = None, stamp: float = 0.0
) -> None:
    """Write ``run`` as a ROS 2 bag in one MCAP file at ``path``, atomically
    (:func:`icmplan.fileio.atomic_write` of :func:`run_mcap_writer`); arguments as there."""
    atomic_write(path, run_mcap_writer(run, path, platform=platform, stamp=stamp))


def run_mcap_writer(
    run: Any, path: str | Path, *, platform: Platform | None = None, stamp: float = 0.0
) -> Callable[[IO[bytes]], None]:
    """A function writing ``run`` as a ROS 2 bag (one MCAP file) to an open binary file, for
    :func:`icmplan.fileio.atomic_write_many`, which replaces several outputs together.

    Parameters
    ----------
    run : Run
    path : the ``.mcap`` file it is for (checked, and its folder holds the temporary bag).
    platform : Platform, optional
        Joint names, steering zeros and geometry; default: from ``run.meta['platform']``.
    stamp : float
        Start time, s since the Unix epoch (message times are ``stamp + t``).

    Raises
    ------
    InputError
        If ``path`` cannot be written, rosbags is missing, or the run's meta has no platform.
    """
    ts = _typestore()
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )
    from rosbags.rosbag2 import StoragePlugin, Writer

    t0 = _stamp_ns(stamp)
    plat = platform if platform is not None else _platform_of(run)
    if plat.n_wheels != run.n_wheels:
        raise InputError(
            f"run: {run.n_wheels} wheels, but platform '{plat.name}' has {plat.n_wheels}"
        )
    target = Path(path)
    if target.is_dir():
        raise InputError(f"{target}: cannot write output: is a directory")
    if not (target.parent if str(target.parent) else Path(".")).is_dir():
        raise InputError(f"{target}: cannot write output: directory '{target.parent}' is missing")
    n = run.n
    stamps = t0 + np.round(np.asarray(run.t) * 1e9).astype(np.int64)
    if n and (np.any(np.diff(stamps) <= 0) or stamps[0] < 0):
        raise InputError("run: times 't' must increase and stamp + t must not be negative")
    arrays = run.arrays()
    row_keys = [key for key in arrays if key not in _NOT_ROWS]
    layout = [[k, int(np.prod(arrays[k].shape[1:])), list(arrays[k].shape[1:])] for k in row_keys]
    rows = np.concatenate(
        [np.asarray(arrays[k], dtype=np.float64).reshape(n, -1) for k in row_keys], axis=1
    )
    meta_text = json.dumps(
        {
            "format": _FORMAT,
            "layout": layout,
            "steer_init": None if run.steer_init is None else run.steer_init.tolist(),
            "stamp_ns": t0,
            "meta": run.meta,
        },
        default=json_default,
        allow_nan=True,
    )
    m = RunMessages(ts, run, plat, stamps)
    latched = Qos(
        QosHistory.KEEP_LAST,
        1,
        QosReliability.RELIABLE,
        QosDurability.TRANSIENT_LOCAL,
        QosTime(0, 0),
        QosTime(0, 0),
        QosLiveliness.AUTOMATIC,
        QosTime(0, 0),
        False,
    )

    def write(f: IO[bytes]) -> None:
        # rosbags writes a bag folder; its one MCAP file is copied into the output.
        with tempfile.TemporaryDirectory(prefix=f".{target.name}.", dir=target.parent) as tmp:
            bagdir = Path(tmp) / "bag"
            with Writer(bagdir, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
                _write_messages(writer, m, meta_text, rows, t0, latched)

            files = list(bagdir.glob("*.mcap"))
            if len(files) != 1:
                raise InputError(f"{target}: rosbags wrote {len(files)} MCAP files, expected one")
            with open(files[0], "rb") as src:
                shutil.copyfileobj(src, f)

    return write


def _write_messages(
    writer: Any, m: RunMessages, meta_text: str, rows: np.ndarray, t0: int, latched: Any
) -> None:
    """Every message of a run into an open rosbags ``writer`` (for :func:`run_mcap_writer`)."""
    ts, stamps, n = m.ts, m.stamps, m.run.n

    def conn(topic: str, typename: str, qos: Any = ()) -> Any:
        return writer.add_connection(topic, typename, typestore=ts, offered_qos_profiles=qos)

    def put(c: Any, k: int, msg: Any) -> None:
        writer.write(c, int(stamps[k]) if n else t0, ts.serialize_cdr(msg, c.msgtype))

    c_meta = conn(_META_TOPIC, "std_msgs/msg/String", [latched])
    conns = {
        topic: conn(topic, typename)
        for topic, typename in STEP_TOPICS
        if topic != "/joint_states" or m.actual is not None
    }
    put(c_meta, 0, m.make("std_msgs/msg/String", data=meta_text))
    dim = m.make(
        "std_msgs/msg/MultiArrayDimension", label="row", size=rows.shape[1],
        stride=rows.shape[1],
    )  # fmt: skip
    row_layout = m.make("std_msgs/msg/MultiArrayLayout", dim=[dim], data_offset=0)
    for k in range(n):
        for topic, msg in m.step(k, rows[k], row_layout):
            put(conns[topic], k, msg)


def read_run_mcap(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The arrays (exactly as written) and the meta of a run written by
    :func:`write_run_mcap`; :func:`icmplan.runfile.load_run` makes the Run of them.

    Raises
    ------
    InputError
        If the file cannot be read or holds no icmplan run (no ``/icmplan/meta`` and
        ``/icmplan/run`` topics of the expected form).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such run file")
    with _reader(p) as reader:
        conns = {c.topic: c for c in reader.connections}
        for topic in (_META_TOPIC, RUN_TOPIC):
            if topic not in conns:
                raise InputError(f"{p}: not an icmplan run (no topic '{topic}')")
        head = None
        for conn, _, raw in reader.messages(connections=[conns[_META_TOPIC]]):
            head = json.loads(reader.deserialize(raw, conn.msgtype).data)
            break
        if not isinstance(head, dict) or head.get("format") != _FORMAT:
            raise InputError(f"{p}: not an icmplan run ('{_META_TOPIC}' is not {_FORMAT})")
        data = [
            np.asarray(reader.deserialize(raw, conn.msgtype).data, dtype=float)
            for conn, _, raw in reader.messages(connections=[conns[RUN_TOPIC]])
        ]
    layout = head.get("layout")
    meta = head.get("meta")
    if not isinstance(layout, list) or not isinstance(meta, dict):
        raise InputError(f"{p}: '{_META_TOPIC}' lacks the run's layout or meta")
    width = sum(int(wd) for _, wd, _ in layout)
    rows = np.vstack(data) if data else np.zeros((0, width))
    if rows.shape[1] != width:
        raise InputError(f"{p}: '{RUN_TOPIC}' rows have {rows.shape[1]} values, layout {width}")
    arrays: dict[str, np.ndarray] = {}
    col = 0
    for key, wd, tail in layout:
        arrays[key] = rows[:, col : col + wd].reshape(rows.shape[0], *tail)
        col += wd
    if head.get("steer_init") is not None:
        arrays["steer_init"] = np.asarray(head["steer_init"], dtype=float)
    return arrays, meta
