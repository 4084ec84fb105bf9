"""Scenarios: command profiles and pose-to-pose tasks, from ``problems/*.toml`` or CSV (SPEC §6).

One loader turns either file form into one frozen :class:`Scenario`. The TOML schema is
documented in the README ("Scenario files"); in short::

    name = "slalom"                 # optional, default: the file stem
    description = "..."             # optional
    duration = 12.0                 # s; optional for CSV-like point lists (last point's time)
    initial_steer = 0.0             # optional: one angle for every wheel, or a list, rad

    [commands]                      # the command twist (vx, vy, omega), robot frame
    interp = "linear"               # "linear" between points or "hold" (zero-order)
    points = [[0.0, 0.0, 0.0, 0.0], # [t, vx, vy, omega] rows, t strictly increasing
              [1.0, 0.4, 0.0, 0.0]]
    [[commands.sine]]               # optional, added on top: amplitude·sin(2·pi·t/period + phase)
    channel = "omega"               # "vx" | "vy" | "omega"
    amplitude = 0.6
    period = 6.0
    phase = 0.0                     # rad, optional
    start = 0.0                     # s, optional; stop = ... optional
    [commands.noise]                # optional, added on top: seeded Gaussian noise
    std = [0.002, 0.002, 0.005]     # per channel
    seed = 1

    [poses]                         # a pose-to-pose task for `icmplan plan` instead of [commands]
    start = [0.0, 0.0, 0.0]         # x, y, heading: m, m, rad, world frame
    goal = [2.0, 1.0, 1.57]
    via = [[1.0, 0.0, 0.0]]         # optional
    obstacles = [{ circle = [1.0, 0.8, 0.3] }]   # optional: [x, y, r] or box = [x0, y0, x1, y1]
    clearance = 0.35                # optional, m: robot footprint radius kept off obstacles

CSV command files have the header ``t,vx,vy,omega`` (s, m/s, m/s, rad/s); each command is held
until the next sample, and the last row marks the end of the scenario.
"""

from __future__ import annotations

import csv
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from icmplan.errors import InputError

__all__ = [
    "MAX_DURATION",
    "MAX_POSITION",
    "MAX_STEER",
    "MAX_STEPS",
    "Obstacle",
    "PoseTask",
    "Scenario",
    "Sine",
    "load_scenario",
    "safe_name",
]

#: Longest scenario, s (11.6 days); a longer ``duration`` (or a CSV's last time) is bad input.
MAX_DURATION = 1e6
#: Most control steps of one run (27.8 h at 50 Hz; a run of four wheels takes about 400 bytes
#: a step, so 2 GB): more is bad input, raised by :meth:`Scenario.sample`.
MAX_STEPS = 5_000_000
#: Largest |coordinate| of a pose in a [poses] task, m.
MAX_POSITION = 1e5
#: Largest |initial_steer|, rad (about 160 000 turns: angles are continuous, not wrapped).
MAX_STEER = 1e6


def safe_name(name: str) -> str:
    """``name`` as a single, harmless path component: characters other than letters, digits,
    ``.``, ``-`` and ``_`` become ``_``, leading dots are dropped ("scenario" if nothing is
    left). A scenario's name comes from its file and must not choose a path (``"../x"``,
    ``"/etc"``) outside the output folder (SPEC §8)."""
    out = "".join(c if (c.isascii() and (c.isalnum() or c in "._-")) else "_" for c in name)
    out = out.lstrip(".")
    return out[:100] or "scenario"


Interp = Literal["linear", "hold"]
_CHANNELS = ("vx", "vy", "omega")


@dataclass(frozen=True)
class Sine:
    """A sinusoid added to one command channel: ``amplitude·sin(2·pi·t/period + phase)``."""

    channel: int
    amplitude: float
    period: float
    phase: float = 0.0
    start: float = 0.0
    stop: float = math.inf

    def __call__(self, t: np.ndarray) -> np.ndarray:
        on = (t >= self.start) & (t < self.stop)
        return np.where(on, self.amplitude * np.sin(2 * np.pi * t / self.period + self.phase), 0.0)


@dataclass(frozen=True)
class Obstacle:
    """A circle ``(x, y, r)`` or an axis-aligned box ``(x0, y0, x1, y1)``, m, world frame."""

    kind: Literal["circle", "box"]
    values: tuple[float, ...]

    def distance(self, xy: np.ndarray) -> np.ndarray:
        """Signed distance of points (..., 2) to the obstacle's boundary (negative inside), m."""
        xy = np.asarray(xy, dtype=float)
        if self.kind == "circle":
            cx, cy, r = self.values
            return np.hypot(xy[..., 0] - cx, xy[..., 1] - cy) - r
        x0, y0, x1, y1 = self.values
        c = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        h = np.array([(x1 - x0) / 2, (y1 - y0) / 2])
        q = np.abs(xy - c) - h
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(np.max(q, axis=-1), 0.0)
        return outside + inside


@dataclass(frozen=True)
class PoseTask:
    """Move from ``start`` to ``goal`` (through ``via``) in minimum time, at rest at both ends.

    Poses are ``(x, y, heading)`` in m, m, rad, world frame.
    """

    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    via: tuple[tuple[float, float, float], ...] = ()
    obstacles: tuple[Obstacle, ...] = ()
    clearance: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """A command profile (robot-frame twists over time) or a pose-to-pose task.

    Attributes
    ----------
    name, description : str
    duration : float
        s (0 for a pose task: the planner decides).
    times : ndarray, shape (m,)
        Knot times of the piecewise command, s, strictly increasing, starting at or before 0.
    values : ndarray, shape (m, 3)
        Commanded twists at the knots.
    interp : "linear" or "hold"
    sines : tuple of Sine
    noise_std : ndarray, shape (3,), and noise_seed : int
    initial_steer : float, tuple of floats or None
        Steering angles at the start, rad (None: every wheel at 0).
    poses : PoseTask or None
    source : str
        The file it came from.
    """

    name: str
    description: str = ""
    duration: float = 0.0
    times: np.ndarray = field(default_factory=lambda: np.zeros(1), compare=False)
    values: np.ndarray = field(default_factory=lambda: np.zeros((1, 3)), compare=False)
    interp: Interp = "hold"
    sines: tuple[Sine, ...] = ()
    noise_std: np.ndarray = field(default_factory=lambda: np.zeros(3), compare=False)
    noise_seed: int = 0
    initial_steer: float | tuple[float, ...] | None = None
    poses: PoseTask | None = None
    source: str = ""

    @property
    def is_pose_task(self) -> bool:
        return self.poses is not None

    def command_at(self, t: Any) -> np.ndarray:
        """Noise-free command twists at times ``t`` (any shape), shape (..., 3)."""
        t = np.asarray(t, dtype=float)
        if self.interp == "linear":
            out = np.stack([np.interp(t, self.times, self.values[:, j]) for j in range(3)], -1)
        else:
            idx = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 1)
            out = self.values[idx]
        for s in self.sines:
            out[..., s.channel] += s(t)
        return out

    def sample(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Commands on the control grid ``t_k = k·dt``, k = 0..round(duration/dt)−1.

        Returns ``(t, commands)`` with shapes (n,) and (n, 3); noise is added with the
        scenario's seed, so every controller sees the same command.
        """
        where = self.source or self.name
        steps = self.duration / dt
        if not steps <= MAX_STEPS:
            raise InputError(
                f"{where}: {self.duration:g} s at {1 / dt:g} Hz is {steps:.3g} control steps; "
                f"at most {MAX_STEPS} fit one run (split the scenario)"
            )
        n = max(1, round(steps))
        t = np.arange(n) * dt
        with np.errstate(all="ignore"):
            cmd = self.command_at(t)
            if np.any(self.noise_std > 0):
                rng = np.random.default_rng(self.noise_seed)
                cmd = cmd + rng.normal(size=cmd.shape) * self.noise_std
        bad = ~np.all(np.isfinite(cmd), axis=1)
        if np.any(bad):
            k = int(np.argmax(bad))
            raise InputError(
                f"{where}: the command overflows to NaN or infinity at t = {t[k]:g} s "
                "(a sine's amplitude or period, or the noise, out of range)"
            )
        return t, cmd

    def __repr__(self) -> str:
        kind = "poses" if self.poses is not None else f"{len(self.times)} points, {self.interp}"
        return f"Scenario(name={self.name!r}, duration={self.duration:g} s, {kind})"


# --------------------------------------------------------------------------- loading
def load_scenario(
    path: str | Path, *, topic: str | None = None, cmd_timeout: float | None = None
) -> Scenario:
    """Read a scenario TOML file, a CSV command file or a ROS 2 bag (rosbag2 folder, ``.mcap``;
    ``topic`` and ``cmd_timeout`` apply to bags only, see :mod:`icmplan.bag`). Raises
    InputError naming file and key."""
    path = Path(path)
    from icmplan.bag import bag_commands, is_bag  # rosbags is imported when a bag is read

    if is_bag(path):
        c = bag_commands(path, topic=topic, cmd_timeout=cmd_timeout)
        return Scenario(
            name=c.name,
            description=c.description,
            duration=c.duration,
            times=c.times,
            values=c.values,
            interp="hold",
            source=c.source,
        )
    if topic is not None or cmd_timeout is not None:
        raise InputError(f"{path}: --topic and --cmd-timeout apply to ROS 2 bags only")
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not a scenario file")
    if not path.is_file():
        raise InputError(f"{path}: no such scenario file")
    if path.suffix.lower() == ".csv":
        return _load_csv(path)
    if path.suffix.lower() == ".toml":
        return _load_toml(path)
    raise InputError(f"{path}: a scenario is a .toml or .csv file")


def _load_csv(path: Path) -> Scenario:
    try:
        text = path.read_text(encoding="utf-8-sig")  # a byte-order mark is not the header
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read ({exc})") from None
    rows = list(csv.reader(text.splitlines()))
    if not rows or [c.strip() for c in rows[0]] != ["t", "vx", "vy", "omega"]:
        raise InputError(f"{path}:1: header must be 't,vx,vy,omega'")
    data: list[list[float]] = []
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 4:
            raise InputError(f"{path}:{lineno}: expected 4 values (t,vx,vy,omega), got {len(row)}")
        try:
            vals = [float(c) for c in row]
        except ValueError:
            raise InputError(f"{path}:{lineno}: not a number: {','.join(row)}") from None
        if not all(math.isfinite(v) for v in vals):
            raise InputError(f"{path}:{lineno}: value is NaN or infinite: {','.join(row)}")
        if data and vals[0] <= data[-1][0]:
            what = "duplicate" if vals[0] == data[-1][0] else "unsorted"
            raise InputError(f"{path}:{lineno}: {what} time {vals[0]:g} (times must increase)")
        data.append(vals)
    if len(data) < 2:
        raise InputError(f"{path}: needs at least two command rows")
    arr = np.array(data)
    if arr[0, 0] > 0.0:
        raise InputError(f"{path}:2: the first time must be 0 or earlier, got {arr[0, 0]:g}")
    _check_duration(f"{path}: the last time (the scenario's duration)", float(arr[-1, 0]))
    return Scenario(
        name=path.stem,
        description=f"commands from {path.name}",
        duration=float(arr[-1, 0]),
        times=arr[:, 0],
        values=arr[:, 1:],
        interp="hold",
        source=str(path),
    )


_TOP_KEYS = {"name", "description", "duration", "initial_steer", "commands", "poses"}
_CMD_KEYS = {"interp", "points", "sine", "noise"}
_SINE_KEYS = {"channel", "amplitude", "period", "phase", "start", "stop"}
_NOISE_KEYS = {"std", "seed"}
_POSE_KEYS = {"start", "goal", "via", "obstacles", "clearance"}


def _number(where: str, value: Any, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(f"{where} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise InputError(f"{where} is NaN or infinite")
    if positive and v <= 0:
        raise InputError(f"{where} must be positive, got {value!r}")
    return v


def _check_duration(where: str, duration: float) -> float:
    if not duration > 0.0:
        raise InputError(f"{where} must be positive, got {duration:g} s")
    if duration > MAX_DURATION:
        raise InputError(f"{where} is {duration:g} s; at most {MAX_DURATION:g} s is supported")
    return duration


def _angle(where: str, value: Any) -> float:
    v = _number(where, value)
    if abs(v) > MAX_STEER:
        raise InputError(f"{where} is {v:g} rad; at most {MAX_STEER:g} rad in magnitude")
    return v


def _vector(where: str, value: Any, n: int) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != n:
        raise InputError(f"{where} must be a list of {n} numbers, got {value!r}")
    return tuple(_number(f"{where}[{i}]", v) for i, v in enumerate(value))


def _keys(where: str, table: Any, allowed: set[str]) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise InputError(f"{where} must be a table")
    for key in table:
        if key not in allowed:
            raise InputError(f"{where}: unknown key '{key}'")
    return table


def _load_toml(path: Path) -> Scenario:
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: malformed TOML: {exc}") from None
    f = str(path)
    _keys(f, data, _TOP_KEYS)
    if ("commands" in data) == ("poses" in data):
        raise InputError(f"{f}: give exactly one of [commands] or [poses]")
    name = data.get("name", path.stem)
    if not isinstance(name, str):
        raise InputError(f"{f}: 'name' must be a string")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise InputError(f"{f}: 'description' must be a string")
    init = data.get("initial_steer")
    initial_steer: float | tuple[float, ...] | None
    if init is None:
        initial_steer = None
    elif isinstance(init, list):
        initial_steer = tuple(_angle(f"{f}: initial_steer[{i}]", v) for i, v in enumerate(init))
    else:
        initial_steer = _angle(f"{f}: initial_steer", init)

    if "poses" in data:
        if "duration" in data:
            raise InputError(f"{f}: 'duration' is not used by a [poses] task (the planner decides)")
        return Scenario(
            name=name,
            description=description,
            duration=0.0,
            initial_steer=initial_steer,
            poses=_pose_task(f, data["poses"]),
            source=f,
        )

    cmd = _keys(f"{f}: [commands]", data["commands"], _CMD_KEYS)
    interp = cmd.get("interp", "linear")
    if interp not in ("linear", "hold"):
        raise InputError(f"{f}: commands.interp must be 'linear' or 'hold', got {interp!r}")
    points = cmd.get("points", [[0.0, 0.0, 0.0, 0.0]])
    if not isinstance(points, list) or not points:
        raise InputError(f"{f}: commands.points must be a non-empty list of [t, vx, vy, omega]")
    rows = [_vector(f"{f}: commands.points[{i}]", p, 4) for i, p in enumerate(points)]
    arr = np.array(rows)
    for i in range(1, len(arr)):
        if arr[i, 0] <= arr[i - 1, 0]:
            what = "duplicate" if arr[i, 0] == arr[i - 1, 0] else "unsorted"
            raise InputError(f"{f}: commands.points[{i}]: {what} time {arr[i, 0]:g}")
    if arr[0, 0] > 0.0:
        raise InputError(f"{f}: commands.points[0]: the first time must be 0 or earlier")
    if "duration" in data:
        duration = _number(f"{f}: duration", data["duration"], positive=True)
    elif len(arr) > 1:
        duration = float(arr[-1, 0])
    else:
        raise InputError(f"{f}: missing key 'duration'")
    _check_duration(f"{f}: duration", duration)

    sines = _sines(f, cmd)
    noise_std, seed = _noise(f, cmd)
    return Scenario(
        name=name,
        description=description,
        duration=duration,
        times=arr[:, 0],
        values=arr[:, 1:],
        interp=interp,
        sines=sines,
        noise_std=noise_std,
        noise_seed=seed,
        initial_steer=initial_steer,
        source=f,
    )


def _sines(f: str, cmd: dict[str, Any]) -> tuple[Sine, ...]:
    """The ``[[commands.sine]]`` tables of ``cmd`` (from the file ``f``)."""
    sines = []
    raw_sines = cmd.get("sine", [])
    if not isinstance(raw_sines, list):
        raise InputError(f"{f}: commands.sine must be an array of tables [[commands.sine]]")
    for i, s in enumerate(raw_sines):
        where = f"{f}: commands.sine[{i}]"
        _keys(where, s, _SINE_KEYS)
        for k in ("channel", "amplitude", "period"):
            if k not in s:
                raise InputError(f"{where}: missing key '{k}'")
        if s["channel"] not in _CHANNELS:
            raise InputError(f"{where}.channel must be one of {', '.join(_CHANNELS)}")
        sines.append(
            Sine(
                channel=_CHANNELS.index(s["channel"]),
                amplitude=_number(f"{where}.amplitude", s["amplitude"]),
                period=_number(f"{where}.period", s["period"], positive=True),
                phase=_number(f"{where}.phase", s.get("phase", 0.0)),
                start=_number(f"{where}.start", s.get("start", 0.0)),
                stop=_number(f"{where}.stop", s.get("stop", 1e300)),
            )
        )
    return tuple(sines)


def _noise(f: str, cmd: dict[str, Any]) -> tuple[np.ndarray, int]:
    """``[commands.noise]`` of ``cmd`` (from the file ``f``): std per channel and seed."""
    noise_std = np.zeros(3)
    seed = 0
    if "noise" in cmd:
        noise = _keys(f"{f}: [commands.noise]", cmd["noise"], _NOISE_KEYS)
        if "std" not in noise:
            raise InputError(f"{f}: [commands.noise]: missing key 'std'")
        noise_std = np.array(_vector(f"{f}: commands.noise.std", noise["std"], 3))
        if np.any(noise_std < 0):
            raise InputError(f"{f}: commands.noise.std must be non-negative")
        seed_v = noise.get("seed", 0)
        if isinstance(seed_v, bool) or not isinstance(seed_v, int) or seed_v < 0:
            raise InputError(
                f"{f}: commands.noise.seed must be a non-negative integer, got {seed_v!r}"
            )
        seed = seed_v
    return noise_std, seed


def _pose(where: str, value: Any) -> tuple[float, ...]:
    v = _vector(where, value, 3)
    if max(abs(v[0]), abs(v[1])) > MAX_POSITION or abs(v[2]) > MAX_STEER:
        raise InputError(
            f"{where}: {list(v)} is out of range (|x|, |y| ≤ {MAX_POSITION:g} m, "
            f"|heading| ≤ {MAX_STEER:g} rad)"
        )
    return v


def _pose_task(f: str, raw: Any) -> PoseTask:
    p = _keys(f"{f}: [poses]", raw, _POSE_KEYS)
    for k in ("start", "goal"):
        if k not in p:
            raise InputError(f"{f}: [poses]: missing key '{k}'")
    start = _pose(f"{f}: poses.start", p["start"])
    goal = _pose(f"{f}: poses.goal", p["goal"])
    via_raw = p.get("via", [])
    if not isinstance(via_raw, list):
        raise InputError(f"{f}: poses.via must be a list of [x, y, heading]")
    via = tuple(_pose(f"{f}: poses.via[{i}]", v) for i, v in enumerate(via_raw))
    obstacles = []
    obs_raw = p.get("obstacles", [])
    if not isinstance(obs_raw, list):
        raise InputError(f"{f}: poses.obstacles must be a list of {{ circle = [...] }} tables")
    for i, o in enumerate(obs_raw):
        where = f"{f}: poses.obstacles[{i}]"
        _keys(where, o, {"circle", "box"})
        if len(o) != 1:
            raise InputError(f"{where} must have exactly one of 'circle' or 'box'")
        ((kind, vals),) = o.items()
        values = _vector(f"{where}.{kind}", vals, 3 if kind == "circle" else 4)
        if kind == "circle" and values[2] <= 0:
            raise InputError(f"{where}.circle radius must be positive")
        if kind == "box" and (values[2] <= values[0] or values[3] <= values[1]):
            raise InputError(f"{where}.box must be [x0, y0, x1, y1] with x1 > x0 and y1 > y0")
        obstacles.append(Obstacle(kind, values))
    clearance = _number(f"{f}: poses.clearance", p.get("clearance", 0.0))
    if clearance < 0:
        raise InputError(f"{f}: poses.clearance must be non-negative")
    task = PoseTask(start, goal, via, tuple(obstacles), clearance)  # type: ignore[arg-type]
    for label, pose in [
        ("start", start),
        *[(f"via[{i}]", v) for i, v in enumerate(via)],
        ("goal", goal),
    ]:
        for j, ob in enumerate(task.obstacles):
            if ob.distance(np.array(pose[:2])) < clearance:
                raise InputError(
                    f"{f}: poses.{label} lies inside obstacles[{j}] (clearance {clearance:g} m)"
                )
    return task
