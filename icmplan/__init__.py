"""icmplan: wheel coordination of pseudo-omnidirectional bases on the spherical ICM."""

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

__version__ = "0.1.0"

__all__ = [
    "InputError",
    "Limits",
    "Platform",
    "Wheel",
    "__version__",
    "clamp_command",
    "drive_command",
    "estimate_twist",
    "icm_to_twist",
    "integrate_poses",
    "load_platform",
    "twist_to_icm",
    "wheel_setpoints",
]
