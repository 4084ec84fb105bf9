"""The run file (SPEC §7): one simulated or planned run, its NPZ form, and its summary metrics.

A :class:`Run` holds, for ``n`` control steps and ``W`` wheels, the commanded and achieved
motion, the wheel setpoints sent to the modules with their rates, and a ``meta`` dict (platform,
limits, controller and its settings, scenario, icmplan version, counters). :meth:`Run.save`
writes it atomically; :func:`load_run` reads it back; :func:`summarize` reduces it to the
metrics of SPEC §7 and :func:`format_summary` prints them as a table.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from icmplan.checks import VIOLATION_RTOL, over_limit
from icmplan.errors import InputError
from icmplan.fileio import atomic_write_many, json_default, probe_folder

__all__ = [
    "ARRAY_KEYS",
    "EXTRA_KEYS",
    "FLIP_SPEED",
    "VIOLATION_RTOL",
    "Run",
    "check_writable",
    "format_summary",
    "load_run",
    "summarize",
    "summary_writer",
    "write_atomically",
    "write_summary_json",
]

#: Keys of SPEC §7, in table order; each is an array of the run (``meta`` is separate).
ARRAY_KEYS = (
    "t",
    "cmd",
    "twist",
    "icm",
    "steer",
    "steer_rate",
    "steer_accel",
    "wheel_speed",
    "wheel_accel",
    "pose",
    "slip",
    "mode",
    "solve_ms",
)
#: Optional extra keys: the command before clamping (NaN kept), the steering angles before row 0,
#: the wheel modules' actual steering angles and speeds (what the plant did), and the
#: controller's own setpoints before smoothing.
EXTRA_KEYS = ("cmd_raw", "steer_init", "steer_actual", "speed_actual", "ctrl_steer", "ctrl_speed")

#: Below this |wheel speed|, m/s, a sign change of the speed setpoint is not a flip (SPEC §7).
FLIP_SPEED = 1e-3

# (summary key, run key, limit key): the four setpoint kinds that have limits.
_LIMITED = (
    ("steer_rate", "steer_rate", "steer_rate"),
    ("steer_accel", "steer_accel", "steer_accel"),
    ("wheel_speed", "wheel_speed", "drive_speed"),
    ("wheel_accel", "wheel_accel", "drive_accel"),
)


def _shape(key: str, n: int, w: int) -> tuple[int, ...]:
    if key in ("t", "slip", "mode", "solve_ms"):
        return (n,)
    if key in ("cmd", "twist", "icm", "pose", "cmd_raw"):
        return (n, 3)
    if key == "steer_init":
        return (w,)
    return (n, w)


@dataclass(frozen=True, eq=False)
class Run:
    """One run: ``n`` control steps of a base with ``W`` wheels (SPEC §7).

    Attributes
    ----------
    t : ndarray, shape (n,)
        Time at the start of each control period, s.
    cmd : ndarray, shape (n, 3)
        Commanded twist ``(vx, vy, omega)`` after clamping to the command limits, robot frame;
        zero on rows where the raw command was not finite (the safe stop's target).
    twist : ndarray, shape (n, 3)
        Achieved twist: least-squares fit of the simulated wheel motion, robot frame.
    icm : ndarray, shape (n, 3)
        Spherical ICM ``(rho, phi, theta)`` of the controller's output.
    steer, steer_rate, steer_accel : ndarray, shape (n, W)
        Steering setpoints sent to the wheel modules, rad (continuous, not wrapped), and their
        backward differences, rad/s and rad/s²; row 0 differs from the initial angles at rest.
    wheel_speed, wheel_accel : ndarray, shape (n, W)
        Drive setpoints at the contact point, m/s, and their backward differences, m/s².
    pose : ndarray, shape (n, 3)
        World pose ``(x, y, heading)`` at the end of each period, from the achieved twist.
    slip : ndarray, shape (n,)
        RMS least-squares residual of the simulated wheel velocities, m/s.
    mode : ndarray of int, shape (n,)
        0 optimiser step, 1 PID fallback, 2 any other controller (or a safe stop).
    solve_ms : ndarray, shape (n,)
        Controller compute time per step, ms.
    meta : dict
        JSON-serialisable: ``platform`` (:meth:`Platform.to_dict`), ``limits``, ``controller``
        (``{"name", "settings"}``), ``scenario``, ``icmplan`` (version), ``dt``, ``nan_steps``,
        ``scaled_steps`` and whatever else the producer adds.
    cmd_raw : ndarray, shape (n, 3), optional
        The command as given, before clamping (NaN kept).
    steer_init : ndarray, shape (W,), optional
        Steering angles before row 0, rad.
    steer_actual, speed_actual : ndarray, shape (n, W), optional
        The wheel modules' steering angles, rad, and drive speeds, m/s, at the end of each
        period (equal to the setpoints where these were feasible).
    ctrl_steer, ctrl_speed : ndarray, shape (n, W), optional
        The controller's own steering and speed setpoints before smoothing (equal to
        ``steer``/``wheel_speed`` without a smoother); older run files do not have them.
    """

    t: np.ndarray
    cmd: np.ndarray
    twist: np.ndarray
    icm: np.ndarray
    steer: np.ndarray
    steer_rate: np.ndarray
    steer_accel: np.ndarray
    wheel_speed: np.ndarray
    wheel_accel: np.ndarray
    pose: np.ndarray
    slip: np.ndarray
    mode: np.ndarray
    solve_ms: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    cmd_raw: np.ndarray | None = None
    steer_init: np.ndarray | None = None
    steer_actual: np.ndarray | None = None
    speed_actual: np.ndarray | None = None
    ctrl_steer: np.ndarray | None = None
    ctrl_speed: np.ndarray | None = None

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=float)
        if t.ndim != 1:
            raise InputError(f"run: 't' must have shape (n,), got {t.shape}")
        steer = np.asarray(self.steer, dtype=float)
        if steer.ndim != 2 or steer.shape[0] != t.shape[0]:
            raise InputError(f"run: 'steer' must have shape ({t.shape[0]}, W), got {steer.shape}")
        n, w = steer.shape
        for key in ARRAY_KEYS + EXTRA_KEYS:
            value = getattr(self, key)
            if value is None:
                continue
            arr = np.asarray(value, dtype=np.int64 if key == "mode" else float)
            if arr.shape != _shape(key, n, w):
                raise InputError(
                    f"run: '{key}' must have shape {_shape(key, n, w)}, got {arr.shape}"
                )
            arr = arr.copy()
            arr.setflags(write=False)
            object.__setattr__(self, key, arr)
        object.__setattr__(self, "meta", dict(self.meta))

    # ----------------------------------------------------------------- derived
    @property
    def n(self) -> int:
        """Number of control steps."""
        return int(self.t.shape[0])

    @property
    def n_wheels(self) -> int:
        return int(self.steer.shape[1])

    @property
    def dt(self) -> float:
        """Control period, s (``meta['dt']``, else from ``t``)."""
        if "dt" in self.meta:
            return float(self.meta["dt"])
        if self.n >= 2:
            return float(self.t[1] - self.t[0])
        raise InputError("run: cannot tell the control period (no meta 'dt', fewer than 2 rows)")

    @property
    def initial_steer(self) -> np.ndarray:
        """Steering angles before row 0, rad, shape (W,): ``steer_init`` or from row 0's rate."""
        if self.steer_init is not None:
            return np.asarray(self.steer_init)
        return np.asarray(self.steer[0] - self.steer_rate[0] * self.dt)

    @property
    def controller(self) -> str:
        c = self.meta.get("controller", {})
        return str(c.get("name", "")) if isinstance(c, dict) else str(c)

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array key present (SPEC §7 keys and the extras that are set)."""
        out = {k: getattr(self, k) for k in ARRAY_KEYS}
        out.update({k: getattr(self, k) for k in EXTRA_KEYS if getattr(self, k) is not None})
        return out

    def __repr__(self) -> str:
        return (
            f"Run(controller={self.controller!r}, scenario={self.meta.get('scenario', '')!r}, "
            f"n={self.n}, wheels={self.n_wheels}, duration={self.n * self.dt:g} s)"
            if self.n
            else "Run(empty)"
        )

    # ----------------------------------------------------------------- files
    def save(self, path: str | Path) -> None:
        """Write the run as NPZ (SPEC §7), atomically: a temporary file beside ``path`` is
        renamed onto it, so ``path`` is either the old file or the complete new one.

        Raises
        ------
        InputError
            If ``path`` cannot be written (naming it); nothing is left behind.
        """
        write_atomically([(path, self.writer())])

    def writer(self) -> Callable[[IO[bytes]], None]:
        """A function writing the run's NPZ bytes to an open binary file (for
        :func:`write_atomically`, which replaces several outputs together)."""
        data: dict[str, Any] = dict(self.arrays())
        data["meta"] = np.array(_dumps(self.meta))

        def write(f: IO[bytes]) -> None:
            np.savez(f, **data)

        return write


def _dumps(obj: Any, indent: int | None = None) -> str:
    return json.dumps(obj, default=json_default, indent=indent, allow_nan=True)


def check_writable(path: str | Path) -> Path:
    """Raise InputError (naming ``path``) unless a file can be written there; write nothing.

    Call it before a long run so a bad ``--out`` fails at once. The directory must exist; a
    probe file is created in it and removed (this also catches read-only file systems).
    """
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{p}: cannot write output: is a directory")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{p}: cannot write output: directory '{parent}' does not exist")
    if p.exists() and not os.access(p, os.W_OK):
        raise InputError(f"{p}: cannot write output: permission denied")
    probe_folder(parent, p)
    return p


def write_atomically(items: Sequence[tuple[str | Path, Callable[[IO[bytes]], None]]]) -> None:
    """Write several outputs as one (:func:`icmplan.fileio.atomic_write_many`), each path first
    checked by :func:`check_writable`.

    Raises
    ------
    InputError
        Naming the path that could not be written; every path is then left as it was.
    """
    atomic_write_many([(check_writable(p), write) for p, write in items])


def load_run(path: str | Path) -> Run:
    """Read a run file written by :meth:`Run.save` (or any NPZ with the SPEC §7 keys), or a
    ``.mcap`` run written by :func:`icmplan.bag.write_run_mcap`.

    Raises
    ------
    InputError
        If the file cannot be read, is not an NPZ, lacks a key or has a key of the wrong shape.
    """
    p = Path(path)
    if p.suffix.lower() == ".mcap":  # a run exported as a ROS 2 bag (icmplan.bag)
        from icmplan.bag import read_run_mcap

        arrays, meta = read_run_mcap(p)
        try:
            return Run(meta=meta, **arrays)
        except InputError as exc:
            raise InputError(f"{p}: {exc}") from None
        except TypeError as exc:  # an array key this version does not know
            raise InputError(f"{p}: not a run of this icmplan ({exc})") from None
    try:
        npz = np.load(p, allow_pickle=False)
    except FileNotFoundError:
        raise InputError(f"{p}: no such run file") from None
    except ValueError as exc:  # numpy's guess for bytes it does not know is a pickle
        why = "not an NPZ archive" if "pickle" in str(exc) else str(exc)
        raise InputError(f"{p}: not a run file ({why})") from None
    except OSError as exc:
        raise InputError(f"{p}: not a run file ({exc})") from None
    if not hasattr(npz, "files"):  # a .npy file: one bare array
        raise InputError(f"{p}: not a run file (a bare array, not an NPZ archive)")
    with npz:
        missing = [k for k in (*ARRAY_KEYS, "meta") if k not in npz.files]
        if missing:
            raise InputError(f"{p}: not a run file: missing key '{missing[0]}'")
        kwargs: dict[str, Any] = {k: npz[k] for k in ARRAY_KEYS}
        kwargs.update({k: npz[k] for k in EXTRA_KEYS if k in npz.files})
        try:
            meta = json.loads(str(npz["meta"]))
        except json.JSONDecodeError as exc:
            raise InputError(f"{p}: key 'meta' is not JSON text ({exc.msg})") from None
    if not isinstance(meta, dict):
        raise InputError(f"{p}: key 'meta' must be a JSON object")
    try:
        return Run(meta=meta, **kwargs)
    except InputError as exc:
        raise InputError(f"{p}: {exc}") from None


# --------------------------------------------------------------------------- metrics
def _limits(run: Run) -> dict[str, float]:
    lim = run.meta.get("limits")
    if not isinstance(lim, dict):
        plat = run.meta.get("platform")
        lim = plat.get("limits") if isinstance(plat, dict) else None
    if not isinstance(lim, dict):
        raise InputError("run: meta has no 'limits' (needed for the limit ratios)")
    try:
        return {
            k: float(lim[k]) for k in ("steer_rate", "steer_accel", "drive_speed", "drive_accel")
        }
    except KeyError as exc:
        raise InputError(f"run: meta 'limits' lacks key {exc}") from None


def _d_max(run: Run) -> float:
    plat = run.meta.get("platform")
    value = plat.get("d_max") if isinstance(plat, dict) else run.meta.get("d_max")
    if value is None:
        raise InputError("run: meta has no platform 'd_max' (needed for the scaled twist)")
    return float(value)


def count_flips(speed: np.ndarray, threshold: float = FLIP_SPEED) -> np.ndarray:
    """Sign changes of each wheel's speed while |v| > ``threshold``, shape (W,).

    Samples at or below ``threshold`` are skipped, so a change between two samples above it
    counts, whether they are consecutive or separated by a stretch below it.
    """
    v = np.asarray(speed, dtype=float)
    out = np.zeros(v.shape[1], dtype=int)
    for i in range(v.shape[1]):
        s = np.sign(v[np.abs(v[:, i]) > threshold, i])
        out[i] = int(np.count_nonzero(s[1:] != s[:-1]))
    return out


def summarize(run: Run) -> dict[str, Any]:
    """Metrics of a run (SPEC §7), JSON-serialisable.

    Returns
    -------
    dict with
        ``controller``, ``scenario``, ``n_steps``, ``duration`` (s);
        ``peak_steer_rate`` (rad/s), ``peak_steer_accel`` (rad/s²), ``peak_wheel_speed`` (m/s),
        ``peak_wheel_accel`` (m/s²): largest |setpoint| over wheels and rows, each also as
        ``<key>_ratio`` to its limit;
        ``violations``: the number of (sample, kind) pairs in which some wheel's setpoint of
        that kind exceeds its limit by more than ``VIOLATION_RTOL`` relative, the sum of
        ``violations_steer_rate``, ``violations_steer_accel``, ``violations_wheel_speed`` and
        ``violations_wheel_accel`` (each a count of samples);
        ``tracking_rms``: RMS over rows of ‖t*achieved − t*cmd‖ with ``t* = (vx, vy,
        omega·d_max)``, m/s, over the rows whose raw command was finite;
        ``slip_rms``, ``slip_max`` (m/s); ``flips`` (see :func:`count_flips`, summed over
        wheels); ``steer_travel``: Σ over wheels of Σ|Δsteer| from the initial angles, rad;
        ``fallback_fraction`` (share of rows with mode 1); ``solve_ms_p50``, ``solve_ms_p99``,
        ``solve_ms_max``; ``nan_steps``, ``scaled_steps`` (from ``meta``).
    """
    lim = _limits(run)
    n = run.n
    out: dict[str, Any] = {
        "controller": run.controller,
        "scenario": str(run.meta.get("scenario", "")),
        "n_steps": n,
        "duration": n * run.dt if n else 0.0,
    }
    total = 0
    for key, arr_key, lim_key in _LIMITED:
        a = np.abs(np.asarray(getattr(run, arr_key)))
        peak = float(a.max()) if a.size else 0.0
        out[f"peak_{key}"] = peak
        out[f"peak_{key}_ratio"] = peak / lim[lim_key]
    for key, arr_key, lim_key in _LIMITED:
        a = np.abs(np.asarray(getattr(run, arr_key)))
        count = int(np.count_nonzero(over_limit(a, lim[lim_key], VIOLATION_RTOL)))
        out[f"violations_{key}"] = count
        total += count
    out["violations"] = total

    d_max = _d_max(run)
    scale = np.array([1.0, 1.0, d_max])
    err = (run.twist - run.cmd) * scale
    rows = np.ones(n, dtype=bool)
    if run.cmd_raw is not None:
        rows = np.all(np.isfinite(run.cmd_raw), axis=1)
    e2 = np.sum(err[rows] ** 2, axis=1)
    out["tracking_rms"] = float(np.sqrt(np.mean(e2))) if e2.size else 0.0
    out["slip_rms"] = float(np.sqrt(np.mean(run.slip**2))) if n else 0.0
    out["slip_max"] = float(np.max(run.slip)) if n else 0.0
    out["flips"] = int(np.sum(count_flips(run.wheel_speed))) if n else 0
    if n:
        steps = np.diff(np.vstack([run.initial_steer[None, :], run.steer]), axis=0)
        out["steer_travel"] = float(np.sum(np.abs(steps)))
    else:
        out["steer_travel"] = 0.0
    out["fallback_fraction"] = float(np.mean(run.mode == 1)) if n else 0.0
    ms = run.solve_ms
    out["solve_ms_p50"] = float(np.percentile(ms, 50)) if n else 0.0
    out["solve_ms_p99"] = float(np.percentile(ms, 99)) if n else 0.0
    out["solve_ms_max"] = float(np.max(ms)) if n else 0.0
    out["nan_steps"] = int(run.meta.get("nan_steps", 0))
    out["scaled_steps"] = int(run.meta.get("scaled_steps", 0))
    return out


def write_summary_json(summary: Mapping[str, Any], path: str | Path) -> None:
    """Write a summary (or any JSON-serialisable mapping) atomically; InputError if unwritable."""
    write_atomically([(path, summary_writer(summary))])


def summary_writer(summary: Mapping[str, Any]) -> Callable[[IO[bytes]], None]:
    """A function writing the summary as strict JSON (RFC 8259: a non-finite number is
    written as ``null``) to an open binary file, for :func:`write_atomically`."""
    text = json.dumps(_finite_json(dict(summary)), default=json_default, indent=2, allow_nan=False)
    data = (text + "\n").encode("utf-8")

    def write(f: IO[bytes]) -> None:
        f.write(data)

    return write


def _finite_json(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by None (JSON ``null``)."""
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {k: _finite_json(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _finite_json(obj.tolist())
    return obj


# (key, unit) rows of the text table, labelled by their JSON keys so the two read alike;
# ratios are printed beside their peaks.
_TABLE = (
    ("duration", "s"),
    ("peak_steer_rate", "rad/s"),
    ("peak_steer_accel", "rad/s²"),
    ("peak_wheel_speed", "m/s"),
    ("peak_wheel_accel", "m/s²"),
    ("peak_steer_jerk", "rad/s³"),  # pose plans (the planner's check), not run metrics
    ("peak_wheel_jerk", "m/s³"),
    ("violations", "samples"),
    ("violations_steer_rate", "samples"),
    ("violations_steer_accel", "samples"),
    ("violations_wheel_speed", "samples"),
    ("violations_wheel_accel", "samples"),
    ("tracking_rms", "m/s"),
    ("slip_rms", "m/s"),
    ("slip_max", "m/s"),
    ("flips", ""),
    ("steer_travel", "rad"),
    ("fallback_fraction", ""),
    ("solve_ms_p50", "ms"),
    ("solve_ms_p99", "ms"),
    ("nan_steps", ""),
    ("scaled_steps", ""),
)


def _fmt(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        v = float(value)
        if not math.isfinite(v):
            return str(v)
        if v == 0.0:
            return "0"
        return f"{v:.4g}"
    return str(value)


def format_summary(
    summary: Mapping[str, Any] | Sequence[tuple[str, Mapping[str, Any]]],
) -> str:
    """A readable text table of one summary, or of several side by side.

    Parameters
    ----------
    summary : dict, or list of (name, dict)
        One column per named summary (a bare dict is one column named by its ``controller``).
        Peaks carry their ratio to the limit in brackets, ``4.2 (42%)``; keys missing from a
        summary print as ``-``.
    """
    if isinstance(summary, Mapping):
        columns = [(str(summary.get("controller", "") or "run"), summary)]
    else:
        columns = [(str(name), s) for name, s in summary]
    rows: list[tuple[str, list[str]]] = []
    for key, unit in _TABLE:
        if not any(key in s for _, s in columns):
            continue
        cells = []
        for _, s in columns:
            if key not in s:
                cells.append("-")
                continue
            cell = _fmt(s[key])
            ratio = s.get(f"{key}_ratio")
            if ratio is not None:
                cell += f" ({100.0 * float(ratio):.0f}%)"
            cells.append(cell)
        rows.append((f"{key} [{unit}]" if unit else key, cells))
    head = ["", *[name for name, _ in columns]]
    widths = [max(len(head[0]), *(len(r[0]) for r in rows))] if rows else [len(head[0])]
    for j in range(len(columns)):
        widths.append(max(len(head[j + 1]), *(len(r[1][j]) for r in rows)) if rows else 0)
    lines = [
        "  ".join(
            [head[0].ljust(widths[0])]
            + [h.rjust(w) for h, w in zip(head[1:], widths[1:], strict=True)]
        )
    ]
    lines.append("  ".join("-" * w for w in widths))
    for label, cells in rows:
        lines.append(
            "  ".join(
                [label.ljust(widths[0])]
                + [c.rjust(w) for c, w in zip(cells, widths[1:], strict=True)]
            )
        )
    scen = {str(s.get("scenario", "")) for _, s in columns} - {""}
    if len(scen) == 1:
        lines.insert(0, f"scenario: {scen.pop()}")
    return "\n".join(lines)
