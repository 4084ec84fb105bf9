"""One Ruckig instance over a slice of the smoother's degrees of freedom."""

from __future__ import annotations

import math

import ruckig

from icmplan.smoothing.settings import RTOL


class RuckigFailure(Exception):
    """A Ruckig call that did not give a usable, limit-respecting state."""


_OK_RESULTS = (ruckig.Result.Working, ruckig.Result.Finished)

State = tuple[list[float], list[float], list[float]]


class RuckigGroup:
    """One Ruckig instance over a slice of the smoother's DoFs."""

    def __init__(
        self,
        dofs: slice,
        interfaces: list[ruckig.ControlInterface],
        vmax: list[float],
        amax: list[float],
        jmax: list[float],
        dt: float,
        sync: ruckig.Synchronization,
    ) -> None:
        n = len(interfaces)
        self.dofs = dofs
        self.n = n
        self.sync = sync
        self.otg = ruckig.Ruckig(n, dt)
        self.inp = ruckig.InputParameter(n)
        self.out = ruckig.OutputParameter(n)
        inp = self.inp
        inp.per_dof_control_interface = interfaces
        inp.max_velocity = vmax
        inp.max_acceleration = amax
        inp.max_jerk = jmax
        inp.synchronization = sync
        inp.minimum_duration = dt
        self._horizon = dt
        self._sync_now = sync
        self.vmax = vmax
        self.amax = amax
        self.velocity_dofs = [
            i for i, c in enumerate(interfaces) if c == ruckig.ControlInterface.Velocity
        ]
        # Braking-invariant bound on |a|·|a| / (2·j_max): checked on the output.
        self.inv2j = [0.5 / j for j in jmax]

    def set_limits(self, vmax: list[float], amax: list[float], jmax: list[float]) -> None:
        inp = self.inp
        inp.max_velocity = vmax
        inp.max_acceleration = amax
        inp.max_jerk = jmax
        self.vmax = vmax
        self.amax = amax
        self.inv2j = [0.5 / j for j in jmax]

    def set_current(self, p: list[float], v: list[float], a: list[float]) -> None:
        self.inp.current_position = p
        self.inp.current_velocity = v
        self.inp.current_acceleration = a

    def plan(
        self,
        p: list[float],
        v: list[float],
        a: list[float],
        horizon: float,
        sync: ruckig.Synchronization | None = None,
    ) -> tuple[str, float]:
        """Plan from the current state to the target; returns (result name, duration).

        Raises RuckigFailure when Ruckig reports an error or raises.
        """
        inp = self.inp
        inp.target_position = p
        inp.target_velocity = v
        inp.target_acceleration = a
        if horizon != self._horizon:
            inp.minimum_duration = horizon
            self._horizon = horizon
        want = self.sync if sync is None else sync
        if want != self._sync_now:
            inp.synchronization = want
            self._sync_now = want
        try:
            result = self.otg.update(inp, self.out)
        except Exception as exc:  # RuckigError, or ValueError for a code the binding lacks
            raise RuckigFailure(" ".join(str(exc).split())[:300]) from None
        if result not in _OK_RESULTS:
            raise RuckigFailure(f"ruckig result {getattr(result, 'name', result)}")
        return result.name, self.out.trajectory.duration

    def new_state(self, strict: bool = False) -> State:
        """The planned state one period ahead; raises RuckigFailure if it is unusable.

        Checks the velocity-interface DoFs (or, if ``strict``, all of them) against the
        limits: the velocity interface does not enforce ``max_velocity``, and a DoF that
        arrives before the period ends (unsynchronised, without the minimum duration) runs on
        at its target state.
        """
        out = self.out
        p, v, a = out.new_position, out.new_velocity, out.new_acceleration
        if not math.isfinite(sum(p) + sum(v) + sum(a)):
            raise RuckigFailure("non-finite output")
        tol = 1.0 + RTOL
        vmax, amax, inv2j = self.vmax, self.amax, self.inv2j
        for i in range(self.n) if strict else self.velocity_dofs:
            # |v| within the limit, now and after braking the acceleration to zero.
            vi, ai = v[i], a[i]
            reach = vi + ai * abs(ai) * inv2j[i]
            if abs(vi) > vmax[i] * tol or abs(reach) > vmax[i] * tol or abs(ai) > amax[i] * tol:
                raise RuckigFailure(f"DoF {i}: output (v={vi:g}, a={ai:g}) beyond its limits")
        return p, v, a
