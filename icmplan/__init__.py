"""icmplan: wheel coordination of pseudo-omnidirectional bases on the spherical ICM.

The names a user needs, from one place::

    import icmplan
    platform = icmplan.load_platform("care-o-bot-3")
    _, commands = icmplan.load_scenario("problems/slalom.toml").sample(platform.dt)
    run = icmplan.simulate(platform, commands, icmplan.make_controller("pid", platform))
    print(icmplan.summarize(run)["slip_rms"])

The kinematics, the platform and the value types are imported with the package. The
simulator, the run file, the scenarios, the controllers, the smoother and the planner are
imported on first use of their name (module ``__getattr__``, PEP 562), so ``import icmplan``
costs no more than the kinematics (CasADi) does.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from icmplan.errors import InputError
from icmplan.kinematics import (
    clamp_command,
    drive_command,
    estimate_twist,
    icm_to_twist,
    integrate_poses,
    twist_to_icm,
    wheel_setpoints,
)
from icmplan.platform import Limits, Platform, Wheel, load_platform
from icmplan.state import Mode, Setpoint, WheelState

if TYPE_CHECKING:
    from icmplan.controllers import CONTROLLER_NAMES, make_controller
    from icmplan.planner import plan
    from icmplan.runfile import Run, load_run, summarize
    from icmplan.scenario import Scenario, load_scenario
    from icmplan.sim import simulate
    from icmplan.smoothing import RuckigSmoother

__version__ = "0.1.0"

#: Exported names imported on first use: name -> module that defines it.
_LAZY = {
    "CONTROLLER_NAMES": "icmplan.controllers",
    "make_controller": "icmplan.controllers",
    "plan": "icmplan.planner",
    "Run": "icmplan.runfile",
    "load_run": "icmplan.runfile",
    "summarize": "icmplan.runfile",
    "Scenario": "icmplan.scenario",
    "load_scenario": "icmplan.scenario",
    "simulate": "icmplan.sim",
    "RuckigSmoother": "icmplan.smoothing",
}

__all__ = [
    "CONTROLLER_NAMES",
    "InputError",
    "Limits",
    "Mode",
    "Platform",
    "RuckigSmoother",
    "Run",
    "Scenario",
    "Setpoint",
    "Wheel",
    "WheelState",
    "__version__",
    "clamp_command",
    "drive_command",
    "estimate_twist",
    "icm_to_twist",
    "integrate_poses",
    "load_platform",
    "load_run",
    "load_scenario",
    "make_controller",
    "plan",
    "simulate",
    "summarize",
    "twist_to_icm",
    "wheel_setpoints",
]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'icmplan' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
