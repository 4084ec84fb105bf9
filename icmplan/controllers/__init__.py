"""Controllers behind one interface (see :mod:`icmplan.controllers.base`)."""

from icmplan.controllers.base import Controller, Mode, Setpoint, WheelState

__all__ = ["Controller", "Mode", "Setpoint", "WheelState"]
