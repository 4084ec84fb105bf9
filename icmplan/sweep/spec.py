"""The sweep file (TOML): axes to combine and explicit cases, expanded into :class:`Cell` values.

Everything is checked here, before any cell runs: unknown keys, scenario globs that match
nothing, platforms that do not load, unknown controllers or settings (each settings table is
built into its controller's settings dataclass), labels used twice. Errors are one-line
:class:`~icmplan.errors.InputError` naming the file and the key.

Format (paths relative to the sweep file)::

    name = "quick"                          # default: the file's stem
    description = "..."
    scenarios = ["../slalom.toml", "../*.toml", "../zigzag.csv"]   # files or globs
    platforms = ["care-o-bot-3",            # presets or platform files
                 { platform = "care-o-bot-3", scale_steering = [1, 5] },
                 { platform = "care-o-bot-3", scale_steering = 5, label = "steering/5" }]
    controllers = ["pid", "greedy", "mpc",            # names, or tables of settings
                   { name = "mpc", label = "mpc-rti", solver = "rti" },
                   { name = "mpc", label = "mpc-inf", barrier = "null", budget_ms = 1e9 }]
    smooth = [true, false]                  # default [true]
    seeds = [1, 2, 3]                       # noisy scenarios only; default: their own seed
    budget_clock = "cpu"                    # the MPC's budget: "cpu" (default) or "wall"
    threads = 1                             # solver threads per cell (default 1)

    [[case]]                                # explicit cells, beside (or instead of) the grid
    scenario = "../step90.toml"
    controller = { name = "mpc", label = "mpc-h40", horizon = 40 }
    platform = "care-o-bot-3"               # default care-o-bot-3
    smooth = false                          # default true
    seed = 4                                # optional

A controller table holds ``name``, an optional ``label`` (default: the name; labels must differ)
and fields of the controller's settings dataclass; the string ``"null"`` stands for None (TOML
has none). Scenario globs skip ``[poses]`` tasks (a file named explicitly must be a command
scenario).
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import importlib
import itertools
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from icmplan.errors import InputError
from icmplan.platform import PRESETS, Platform, load_platform
from icmplan.scenario import Scenario, load_scenario
from icmplan.sweep.cell import Cell, param_hash, with_seed

__all__ = ["BUDGET_CLOCKS", "Sweep", "load_sweep", "sweep_from_dict"]

#: Values of ``budget_clock``.
BUDGET_CLOCKS = ("cpu", "wall")

_TOP_KEYS = {
    "name",
    "description",
    "scenarios",
    "platforms",
    "controllers",
    "smooth",
    "seeds",
    "budget_clock",
    "threads",
    "case",
}
_CASE_KEYS = {"scenario", "platform", "controller", "smooth", "seed"}
_PLATFORM_KEYS = {"platform", "scale_steering", "label"}

#: Controller name -> (module, settings dataclass); None: takes no settings.
_SETTINGS: dict[str, tuple[str, str] | None] = {
    "raw": None,
    "cartesian": ("icmplan.controllers.baselines", "FilterSettings"),
    "spherical": ("icmplan.controllers.baselines", "FilterSettings"),
    "pid": ("icmplan.controllers.pid", "PIDSettings"),
    "mpc": ("icmplan.controllers.mpc", "MPCSettings"),
    "cob": ("icmplan.controllers.cob", "CobSettings"),
    "greedy": ("icmplan.controllers.greedy", "GreedySettings"),
}


@dataclass(frozen=True)
class Sweep:
    """A sweep expanded into its cells.

    Attributes
    ----------
    name, description, source : str
    cells : tuple of Cell
        In order: the grid (scenario, platform, controller, smoothing, seed; the last varying
        fastest), then the ``[[case]]`` entries.
    budget_clock : "cpu" | "wall"
        Clock of the MPC's time budget in every MPC cell that does not set its own.
    threads : int
        Solver threads per cell.
    skipped : tuple of str
        Files a scenario glob matched that are ``[poses]`` tasks (not simulated).
    """

    name: str
    cells: tuple[Cell, ...]
    description: str = ""
    source: str = ""
    budget_clock: str = "cpu"
    threads: int = 1
    skipped: tuple[str, ...] = field(default=())

    def __repr__(self) -> str:
        return (
            f"Sweep(name={self.name!r}, cells={len(self.cells)}, "
            f"budget_clock={self.budget_clock!r}, threads={self.threads})"
        )


def load_sweep(path: str | Path) -> Sweep:
    """Read and expand a sweep file; InputError (one line, naming file and key) if bad."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{p}: no such sweep file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{p}: cannot read sweep file ({exc})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{p}: malformed TOML: {exc}") from None
    return sweep_from_dict(data, base=p.parent, where=str(p), default_name=p.stem)


def sweep_from_dict(
    data: dict[str, Any],
    *,
    base: str | Path = ".",
    where: str = "sweep",
    default_name: str = "sweep",
) -> Sweep:
    """Expand a parsed sweep table (the format of the module docstring); paths are relative
    to ``base``; errors name ``where``.

    Long: one key after another of the table, each checked with its own one-line error, in
    the order the file format lists them."""
    base = Path(base)
    for key in data:
        if key not in _TOP_KEYS:
            raise InputError(
                f"{where}: unknown key '{key}' (known: {', '.join(sorted(_TOP_KEYS))})"
            )
    name = data.get("name", default_name)
    description = data.get("description", "")
    if not isinstance(name, str) or not isinstance(description, str):
        raise InputError(f"{where}: 'name' and 'description' must be strings")
    clock = data.get("budget_clock", "cpu")
    if clock not in BUDGET_CLOCKS:
        raise InputError(f"{where}: budget_clock must be 'cpu' or 'wall', got {clock!r}")
    threads = data.get("threads", 1)
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise InputError(f"{where}: threads must be an integer ≥ 1, got {threads!r}")
    ctx = _Context(base, where, clock)

    grid_keys = ("scenarios", "controllers")
    has_grid = any(k in data for k in grid_keys)
    cases = data.get("case", [])
    if not isinstance(cases, list):
        raise InputError(f"{where}: 'case' must be an array of tables [[case]]")
    if not has_grid and not cases:
        raise InputError(
            f"{where}: give the axes 'scenarios' and 'controllers', or [[case]] tables"
        )
    cells: list[Cell] = []
    if has_grid:
        for k in grid_keys:
            if k not in data:
                raise InputError(f"{where}: missing key '{k}'")
        scenarios = ctx.scenarios(data["scenarios"], "scenarios")
        platforms = ctx.platforms(data.get("platforms", ["care-o-bot-3"]), "platforms")
        controllers = ctx.controllers(data["controllers"], "controllers")
        smooths = _bools(data.get("smooth", [True]), f"{where}: smooth")
        seeds = _ints(data.get("seeds"), f"{where}: seeds")
        for scen, plat, ctl, smooth in itertools.product(
            scenarios, platforms, controllers, smooths
        ):
            for seed in seeds if _noisy(scen[0]) and seeds else [None]:
                cells.append(ctx.cell(scen, plat, ctl, smooth, seed, threads))
    for i, case in enumerate(cases):
        w = f"case[{i}]"
        if not isinstance(case, dict):
            raise InputError(f"{where}: {w} must be a table")
        for key in case:
            if key not in _CASE_KEYS:
                raise InputError(f"{where}: {w}: unknown key '{key}'")
        for key in ("scenario", "controller"):
            if key not in case:
                raise InputError(f"{where}: {w}: missing key '{key}'")
        (case_scen,) = ctx.scenarios([case["scenario"]], f"{w}.scenario", single=True)
        plats = ctx.platforms([case.get("platform", "care-o-bot-3")], f"{w}.platform")
        if len(plats) != 1:
            raise InputError(f"{where}: {w}.platform must name one platform")
        (case_ctl,) = ctx.controllers([case["controller"]], f"{w}.controller")
        case_smooth = _bools(case.get("smooth", True), f"{where}: {w}.smooth")
        case_seed = _ints(case.get("seed"), f"{where}: {w}.seed")
        if len(case_smooth) != 1 or len(case_seed) > 1:
            raise InputError(f"{where}: {w}: smooth and seed take one value each")
        cells.append(
            ctx.cell(
                case_scen,
                plats[0],
                case_ctl,
                case_smooth[0],
                case_seed[0] if case_seed else None,
                threads,
            )
        )
    seen: set[str] = set()
    for c in cells:
        if c.cell_id in seen:
            raise InputError(
                f"{where}: two cells have the same labels ({c.cell_id}); give them distinct labels"
            )
        seen.add(c.cell_id)
    return Sweep(
        name=name,
        cells=tuple(cells),
        description=description,
        source=where,
        budget_clock=clock,
        threads=threads,
        skipped=tuple(ctx.skipped),
    )


# --------------------------------------------------------------------------- helpers
_Scen = tuple[Scenario, str, str]  # scenario, file as written, digest of its bytes
_Ctl = tuple[str, str, dict[str, Any]]  # label, name, settings


def _noisy(s: Scenario) -> bool:
    return bool((s.noise_std > 0).any())


def _bools(value: Any, where: str) -> list[bool]:
    vals = value if isinstance(value, list) else [value]
    if not vals or not all(isinstance(v, bool) for v in vals):
        raise InputError(f"{where} must be true, false or a list of them, got {value!r}")
    return list(dict.fromkeys(vals))


def _ints(value: Any, where: str) -> list[int]:
    if value is None:
        return []
    vals = value if isinstance(value, list) else [value]
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
        raise InputError(f"{where} must be an integer or a list of integers, got {value!r}")
    return list(dict.fromkeys(vals))


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+-]+", "_", text).strip("_") or "x"


class _Context:
    def __init__(self, base: Path, where: str, clock: str) -> None:
        self.base = base
        self.where = where
        self.clock = clock
        self.skipped: list[str] = []
        self._scen_cache: dict[Path, tuple[Scenario, str]] = {}

    def _load(self, path: Path, shown: str) -> tuple[Scenario, str]:
        key = path.resolve()
        if key not in self._scen_cache:
            try:
                scen = load_scenario(path)
            except InputError as exc:
                raise InputError(f"{self.where}: {shown}: {exc}") from None
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
            self._scen_cache[key] = (scen, digest)
        return self._scen_cache[key]

    def scenarios(self, value: Any, key: str, single: bool = False) -> list[_Scen]:
        items = value if isinstance(value, list) else [value]
        if not items or not all(isinstance(v, str) for v in items):
            raise InputError(f"{self.where}: {key} must be a list of file names or globs")
        out: list[_Scen] = []
        names: dict[str, str] = {}
        for i, item in enumerate(items):
            shown = key if single else f"{key}[{i}]"
            pattern = item if Path(item).is_absolute() else str(self.base / item)
            if glob.has_magic(item):
                if single:
                    raise InputError(f"{self.where}: {shown}: one file, not a glob ({item!r})")
                files = sorted(Path(f) for f in glob.glob(pattern))
                files = [f for f in files if f.suffix.lower() in (".toml", ".csv")]
                if not files:
                    raise InputError(f"{self.where}: {shown}: '{item}' matches no scenario file")
            else:
                files = [Path(pattern)]
                if not files[0].is_file():
                    raise InputError(f"{self.where}: {shown}: no such scenario file '{item}'")
            for f in files:
                scen, digest = self._load(f, shown)
                if scen.is_pose_task:
                    if glob.has_magic(item):
                        self.skipped.append(str(f))
                        continue
                    raise InputError(
                        f"{self.where}: {shown}: '{item}' is a [poses] task, not a command scenario"
                    )
                if scen.name in names:
                    if Path(names[scen.name]).resolve() == f.resolve():
                        continue  # the same file twice (a glob and a name)
                    raise InputError(
                        f"{self.where}: {shown}: two scenarios are named '{scen.name}' "
                        f"({names[scen.name]}, {f})"
                    )
                names[scen.name] = str(f)
                out.append((scen, _rel(f), digest))
        if not out:
            raise InputError(f"{self.where}: {key}: no command scenario (only [poses] tasks)")
        return out

    def _platform(self, spec: Any, shown: str) -> Platform:
        if not isinstance(spec, str):
            raise InputError(f"{self.where}: {shown} must be a preset name or a file name")
        path = spec if spec in PRESETS or Path(spec).is_absolute() else str(self.base / spec)
        try:
            return load_platform(path)
        except InputError as exc:
            raise InputError(f"{self.where}: {shown}: {exc}") from None

    def platforms(self, value: Any, key: str) -> list[Platform]:
        items = value if isinstance(value, list) else [value]
        if not items:
            raise InputError(f"{self.where}: {key} must not be empty")
        out: list[Platform] = []
        for i, item in enumerate(items):
            shown = f"{key}[{i}]"
            if isinstance(item, str):
                out.append(self._platform(item, shown))
                continue
            if not isinstance(item, dict):
                raise InputError(f"{self.where}: {shown} must be a name or a table")
            for k in item:
                if k not in _PLATFORM_KEYS:
                    raise InputError(f"{self.where}: {shown}: unknown key '{k}'")
            if "platform" not in item:
                raise InputError(f"{self.where}: {shown}: missing key 'platform'")
            plat = self._platform(item["platform"], f"{shown}.platform")
            scales = item.get("scale_steering", [1])
            scales = scales if isinstance(scales, list) else [scales]
            if not scales or not all(
                isinstance(s, int | float) and not isinstance(s, bool) and s > 0 for s in scales
            ):
                raise InputError(
                    f"{self.where}: {shown}.scale_steering must be positive numbers, "
                    f"got {item.get('scale_steering')!r}"
                )
            labels = item.get("label")
            if labels is None:
                labels = [plat.name if s == 1 else f"{plat.name} steering/{s:g}" for s in scales]
            elif isinstance(labels, str):
                labels = [labels]
            if (
                not isinstance(labels, list)
                or len(labels) != len(scales)
                or not all(isinstance(s, str) and s for s in labels)
            ):
                raise InputError(
                    f"{self.where}: {shown}.label must be one name per scale_steering value"
                )
            for s, label in zip(scales, labels, strict=True):
                variant = plat if s == 1 else plat.with_limits(plat.limits.scaled_steering(s))
                out.append(replace(variant, name=label))
        seen = [p.name for p in out]
        dup = {n for n in seen if seen.count(n) > 1}
        if dup:
            raise InputError(
                f"{self.where}: {key}: label '{sorted(dup)[0]}' used twice; give each a label"
            )
        return out

    def controllers(self, value: Any, key: str) -> list[_Ctl]:
        items = value if isinstance(value, list) else [value]
        if not items:
            raise InputError(f"{self.where}: {key} must not be empty")
        out: list[_Ctl] = []
        for i, item in enumerate(items):
            shown = f"{key}[{i}]"
            if isinstance(item, str):
                name, label, settings = item, item, {}
            elif isinstance(item, dict):
                settings = dict(item)
                name = settings.pop("name", None)
                if not isinstance(name, str):
                    raise InputError(f"{self.where}: {shown}: missing key 'name'")
                label = settings.pop("label", name)
                if not isinstance(label, str) or not label:
                    raise InputError(f"{self.where}: {shown}.label must be a non-empty string")
            else:
                raise InputError(f"{self.where}: {shown} must be a name or a table")
            name = name.strip().lower()
            # TOML has no null: the string "null" stands for None (barrier = "null").
            settings = {k: None if v == "null" else v for k, v in settings.items()}
            settings = self._check_settings(name, settings, f"{shown} ({label})")
            out.append((label, name, settings))
        labels = [c[0] for c in out]
        dup = {n for n in labels if labels.count(n) > 1}
        if dup:
            raise InputError(
                f"{self.where}: {key}: label '{sorted(dup)[0]}' used twice; give each a label"
            )
        return out

    def _check_settings(self, name: str, settings: dict[str, Any], shown: str) -> dict[str, Any]:
        if name not in _SETTINGS:
            raise InputError(
                f"{self.where}: {shown}: unknown controller '{name}' "
                f"(known: {', '.join(_SETTINGS)})"
            )
        target = _SETTINGS[name]
        if target is None:
            if settings:
                raise InputError(
                    f"{self.where}: {shown}: unknown setting '{sorted(settings)[0]}' "
                    f"(controller '{name}' takes none)"
                )
            return settings
        module, cls_name = target
        try:
            cls = getattr(importlib.import_module(module), cls_name)
        except ImportError as exc:
            raise InputError(
                f"{self.where}: {shown}: controller '{name}' unavailable ({exc})"
            ) from None
        known = [f.name for f in dataclasses.fields(cls)]
        for k in settings:
            if k not in known:
                raise InputError(
                    f"{self.where}: {shown}: unknown setting '{k}' (known: {', '.join(known)})"
                )
        if name == "mpc":
            settings.setdefault("budget_clock", self.clock)
        try:
            cls(**settings)
        except InputError as exc:
            raise InputError(f"{self.where}: {shown}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise InputError(f"{self.where}: {shown}: bad settings: {exc}") from None
        return settings

    def cell(
        self,
        scen: _Scen,
        plat: Platform,
        ctl: _Ctl,
        smooth: bool,
        seed: int | None,
        threads: int,
    ) -> Cell:
        scenario, shown, digest = scen
        label, name, settings = ctl
        parts = [scenario.name, plat.name, label, "smooth" if smooth else "raw"]
        if seed is not None:
            parts.append(f"seed{seed}")
        return Cell(
            cell_id="__".join(_slug(p) for p in parts),
            scenario=with_seed(scenario, seed),
            scenario_file=shown,
            platform=plat,
            controller=label,
            controller_name=name,
            settings=settings,
            smooth=smooth,
            seed=seed,
            param_hash=param_hash(digest, seed, plat, name, settings, smooth),
            threads=threads,
        )


def _rel(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)
