"""Controllers behind one interface (see :mod:`icmplan.controllers.base`).

``make_controller(name, platform, **settings)`` builds one by name: ``"raw"``, ``"cartesian"``,
``"spherical"`` (:mod:`~icmplan.controllers.baselines`), ``"pid"``
(:mod:`~icmplan.controllers.pid`), ``"mpc"`` (:mod:`icmplan.controllers.mpc`, imported only
when asked for, so the others work without the optimiser), and the further baselines ``"cob"``
and ``"greedy"`` (also imported on demand).
"""

from __future__ import annotations

import importlib
from typing import Any

from icmplan.controllers.base import Controller
from icmplan.controllers.baselines import (
    CartesianController,
    FilterSettings,
    RawController,
    SphericalController,
)
from icmplan.controllers.pid import PIDController, PIDGains, PIDSettings
from icmplan.errors import InputError
from icmplan.platform import Platform
from icmplan.state import Mode, Setpoint, WheelState

__all__ = [
    "CONTROLLER_NAMES",
    "CartesianController",
    "Controller",
    "FilterSettings",
    "Mode",
    "PIDController",
    "PIDGains",
    "PIDSettings",
    "RawController",
    "Setpoint",
    "SphericalController",
    "WheelState",
    "make_controller",
]

#: Controllers imported only when asked for: name -> (module, class, settings class). The MPC
#: needs the optimiser; ``cob`` and ``greedy`` are further baselines of their own modules.
_LAZY = {
    "mpc": ("icmplan.controllers.mpc", "MPCController", "MPCSettings"),
    "cob": ("icmplan.controllers.cob", "CobController", "CobSettings"),
    "greedy": ("icmplan.controllers.greedy", "GreedySetpointGenerator", "GreedySettings"),
}

#: Names :func:`make_controller` knows.
CONTROLLER_NAMES = ("raw", "cartesian", "spherical", "pid", *_LAZY)


def _settings(cls: Any, name: str, settings: dict[str, Any]) -> Any:
    try:
        return cls(**settings)
    except TypeError as exc:
        known = ", ".join(getattr(cls, "__dataclass_fields__", {})) or "none"
        raise InputError(
            f"controller '{name}': bad settings {sorted(settings)} (known: {known}): {exc}"
        ) from None


def make_controller(name: str, platform: Platform, **settings: Any) -> Controller:
    """A controller by name, with its settings given as keywords.

    Parameters
    ----------
    name : {"raw", "cartesian", "spherical", "pid", "mpc", "cob", "greedy"}
    platform : Platform
    **settings
        Fields of the controller's settings dataclass: ``tau`` for cartesian and spherical
        (:class:`FilterSettings`); ``rho``, ``phi``, ``theta`` (each a :class:`PIDGains` or a
        dict of its fields) for pid (:class:`PIDSettings`); those of ``MPCSettings`` for mpc.
        raw takes none.

    Raises
    ------
    InputError
        Unknown name (the message lists the known ones) or unknown setting.
    """
    key = str(name).strip().lower()
    if key == "raw":
        if settings:
            raise InputError(f"controller 'raw' takes no settings, got {sorted(settings)}")
        return RawController(platform)
    if key == "cartesian":
        return CartesianController(platform, _settings(FilterSettings, key, settings))
    if key == "spherical":
        return SphericalController(platform, _settings(FilterSettings, key, settings))
    if key == "pid":
        return PIDController(platform, _settings(PIDSettings, key, settings))
    if key in _LAZY:
        module_name, cls_name, settings_name = _LAZY[key]
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            raise InputError(f"controller '{key}' is not available ({exc})") from None
        cls = getattr(module, cls_name)
        built: Controller = cls(
            platform, settings=_settings(getattr(module, settings_name), key, settings)
        )
        return built
    raise InputError(f"unknown controller '{name}' (known: {', '.join(CONTROLLER_NAMES)})")
