"""Settings, statistics and shared constants of :class:`~icmplan.smoothing.RuckigSmoother`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import ruckig

#: Ruckig's synchronisation of the DoFs' durations (``ruckig.Synchronization``):
#: ``"time"``: every DoF reaches its target at the same time; ``"phase"``: also on a straight
#: line where Ruckig can (online almost never: current and target states are rarely collinear,
#: and it falls back to ``"time"``); ``"time_if_necessary"``: only DoFs with a non-zero target
#: velocity or acceleration are synchronised; ``"none"``: each DoF on its own (one instance each).
Synchronize = Literal["time", "phase", "time_if_necessary", "none"]

#: ``"joint"``: one Ruckig instance with all 2·W DoFs (steering and drive synchronised with
#: each other); ``"split"``: one instance for the W steering angles and one for the W drives.
Grouping = Literal["joint", "split"]

#: What the smoothed :class:`Setpoint` reports as ``icm``: ``"controller"`` keeps the
#: controller's ICM (SPEC §7's run key ``icm`` is the ICM of the controller's output; the
#: achieved motion is the run's ``twist``); ``"estimate"`` fits the ICM of the smoothed wheels
#: (:func:`estimate_twist`, then :func:`twist_to_icm`, on the controller's sign of rho), which
#: costs about 0.15 ms per step.
IcmSource = Literal["controller", "estimate"]

#: Rates of the raw stream from the last four setpoints (``"cubic"``) or three (``"quadratic"``).
Estimate = Literal["cubic", "quadratic"]

SYNC: dict[str, ruckig.Synchronization] = {
    "time": ruckig.Synchronization.Time,
    "phase": ruckig.Synchronization.Phase,
    "time_if_necessary": ruckig.Synchronization.TimeIfNecessary,
    "none": ruckig.Synchronization.No,
}

#: Relative slack when comparing planned durations and output states with their bounds.
RTOL = 1e-9
#: Target velocities and accelerations are clipped a hair inside the limits so that Ruckig's
#: own validation (which rounds differently) never rejects them.
INSIDE = 1.0 - 1e-12
#: How many of the latest step times :attr:`RuckigSmoother.stats` keeps (``step_ms``): a ring
#: buffer of fixed size, so a smoother running for days holds constant memory; count, mean and
#: maximum run over every step since ``reset``.
STEP_MS_WINDOW = 1 << 14


@dataclass(frozen=True)
class SmoothingSettings:
    """Settings of :class:`RuckigSmoother`.

    Attributes
    ----------
    synchronize : Synchronize
        Ruckig's synchronisation of the DoFs. Default ``"time"``: on the bundled scenarios
        it adds a quarter to a half of the slip that ``"none"`` adds (``"phase"`` behaves as
        ``"time"`` online; ``"time_if_necessary"`` a little worse).
    grouping : Grouping
        ``"joint"`` (default: steering and drive synchronised with each other, which is what
        keeps the slip low) or ``"split"``.
    icm : IcmSource
        ``"controller"`` (default) or ``"estimate"``.
    estimate : Estimate
        ``"cubic"`` (default) or ``"quadratic"`` rate estimates of the raw stream.
    rest_plan : bool
        When the one-period plan does not land on the raw setpoint, also try the plan towards
        the raw angles at rest and keep the nearer next state (default True).
    pass_within : bool
        Pass a setpoint its controller planned within the limits (``info[WITHIN_LIMITS]``)
        on unchanged when its finite differences from the previous output are within every
        limit (default True; see "Setpoints within the limits" in the module docstring).
        False gives every setpoint to Ruckig.
    """

    synchronize: Synchronize = "time"
    grouping: Grouping = "joint"
    icm: IcmSource = "controller"
    estimate: Estimate = "cubic"
    rest_plan: bool = True
    pass_within: bool = True

    def __post_init__(self) -> None:
        if self.synchronize not in SYNC:
            raise ValueError(f"synchronize must be one of {sorted(SYNC)}, got {self.synchronize!r}")
        if self.grouping not in ("joint", "split"):
            raise ValueError(f"grouping must be 'joint' or 'split', got {self.grouping!r}")
        if self.icm not in ("controller", "estimate"):
            raise ValueError(f"icm must be 'controller' or 'estimate', got {self.icm!r}")
        if self.estimate not in ("cubic", "quadratic"):
            raise ValueError(f"estimate must be 'cubic' or 'quadratic', got {self.estimate!r}")
        for name in ("rest_plan", "pass_within"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class SmoothingStats:
    """What a :class:`RuckigSmoother` did since its last ``reset``.

    Attributes
    ----------
    steps : int
        Calls of ``step``.
    replans : int
        Steps that took the at-rest plan instead of the one-period plan.
    ruckig_errors : int
        Ruckig calls that failed (error result, exception, non-finite or out-of-limit output).
    unsynchronized : int
        Steps done by the unsynchronised retry after such a failure.
    fallbacks : int
        Steps done by :func:`jerk_limited_step` because Ruckig failed twice.
    hold_steps : int
        Steps with a non-finite setpoint (held: decelerated to rest within the limits).
    last_result : str
        Ruckig's last result (``"Working"``, ``"Finished"``) or ``"fallback"``.
    last_error : str
        Message of the last Ruckig failure ("" if none).
    passed : int
        Steps whose setpoint was within every limit and passed on unchanged
        (``SmoothingSettings.pass_within``).
    clipped : int
        Steps whose output the final clip (:func:`icmplan.limits.clip_setpoints`) changed:
        the drive-motor bound with its compensation, which Ruckig does not know, or an output
        beyond a limit.
    step_ms : ndarray, shape (min(steps, STEP_MS_WINDOW),)
        Wall time of each of the latest ``step`` calls, ms, oldest first.
    step_ms_mean, step_ms_max : float
        Mean and maximum wall time over every step since ``reset``, ms (0 before any).
    """

    steps: int = 0
    replans: int = 0
    ruckig_errors: int = 0
    unsynchronized: int = 0
    fallbacks: int = 0
    hold_steps: int = 0
    last_result: str = ""
    last_error: str = ""
    passed: int = 0
    clipped: int = 0
    step_ms: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    step_ms_mean: float = 0.0
    step_ms_max: float = 0.0

    def __repr__(self) -> str:
        med = float(np.median(self.step_ms)) if self.step_ms.size else float("nan")
        return (
            f"SmoothingStats(steps={self.steps}, replans={self.replans}, "
            f"ruckig_errors={self.ruckig_errors}, unsynchronized={self.unsynchronized}, "
            f"fallbacks={self.fallbacks}, hold_steps={self.hold_steps}, passed={self.passed}, "
            f"clipped={self.clipped}, "
            f"last_result={self.last_result!r}, step_ms_median={med:.4f})"
        )
