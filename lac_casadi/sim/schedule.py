"""Planner scheduling: when the planner runs, when its plan takes effect, and what happens when it fails.

Every ``every`` control steps the planner solves for the next N knots of q_d, one update
period apart. With ``realtime`` a new plan takes effect only after its measured solve time has
passed in simulation time; until then the previous plan is used, and a planner still busy at
the next update skips it. A best-effort plan (converged, but the targets are out of reach) is
applied and counted. A failed solve, one over the time budget, or a non-finite plan keeps the
last good plan (a function of time, so it carries on shifted) and is counted; the loop never
stops because of the planner.
"""

from __future__ import annotations

import math

import numpy as np

from .metrics import MetricsAccumulator
from .plan import Plan, VelocityLimits, blend_switch
from .planners import PlanInput, Planner, PlannerResult
from .targets import Targets

__all__ = ["PROGRESS_EVERY", "PlanSchedule"]

# Control steps between two progress reports (and so the longest stretch between two events).
PROGRESS_EVERY = 100


class PlanSchedule:
    """The plan q_d(t) of a run, kept up to date by the planner (or held at ``q_init`` without one).

    Args:
        planner: The planner; ``None`` holds q_d at ``q_init``.
        q_init: (nq,) the initial configuration [rad].
        every: Control steps between two updates.
        dt: The control step [s].
        targets: The targets of every control step, N updates beyond the run's end included.
        limits: The joint speeds plans are measured against.
        realtime: Apply each plan only after its solve time.
        budget_ms: Discard solves slower than this [ms]; ``None``: no budget.
        metrics: Where solves, failures and plan speeds are counted.
        blend: Make each switch velocity-continuous (:func:`~lac_casadi.sim.plan.blend_switch`).
        keep_plans: Keep every accepted plan in :attr:`plans` (for a recording; off by default,
            since a long run would keep (N + 1) x nq values per update).

    Attributes:
        plan: The plan in effect.
        plans: ``(t of the update [s], the plan as solved)`` of every accepted plan, with ``keep_plans``.
    """

    def __init__(
        self,
        planner: Planner | None,
        q_init: np.ndarray,
        every: int,
        dt: float,
        targets: Targets,
        limits: VelocityLimits,
        *,
        realtime: bool,
        budget_ms: float | None,
        metrics: MetricsAccumulator,
        blend: bool = False,
        keep_plans: bool = False,
    ) -> None:
        self.planner, self.every, self.dt, self.targets, self.limits = planner, every, dt, targets, limits
        self.realtime, self.budget_ms, self.metrics, self.blend = realtime, budget_ms, metrics, blend
        self.plan = Plan([0.0], [q_init])
        self.keep_plans = keep_plans
        self.plans: list[tuple[float, Plan]] = []
        self._pending: tuple[float, Plan] | None = None  # (when it takes effect [s], the plan)
        self._history = [q_init.copy(), q_init.copy(), q_init.copy()]
        self._last_good: PlannerResult | None = None
        n_plan = planner.horizon if planner is not None else 0
        self._offsets, self._knots = every * np.arange(1, n_plan + 1), every * dt * np.arange(n_plan + 1)

    def begin(self, i: int, q: np.ndarray) -> None:
        """The start of control step i at the measured ``q`` (nq,) [rad]: a plan that became ready
        takes effect, and the planner updates when its step has come."""
        t = i * self.dt
        if self._pending is not None and t >= self._pending[0]:
            self._switch(i, self._pending[1])
            self._pending = None
        # With realtime, a planner still busy with the last solve skips this update (one planner thread).
        if self.planner is not None and i % self.every == 0 and self._pending is None:
            self._update(i, t, q)

    def next_event(self, i: int, steps: int) -> int:
        """The first control step after i (at most ``steps``) at which :meth:`begin` has work to do,
        or a progress report is due."""
        nxt = min(steps, (i // PROGRESS_EVERY + 1) * PROGRESS_EVERY)
        if self.planner is not None:
            nxt = min(nxt, (i // self.every + 1) * self.every)
        if self._pending is not None:
            ready = self._pending[0]
            k = max(i + 1, int(math.ceil(ready / self.dt)) - 1)
            while k * self.dt < ready:
                k += 1
            nxt = min(nxt, k)
        return nxt

    def _update(self, i: int, t: float, q: np.ndarray) -> None:
        """One look-ahead update at control step i."""
        self._history = self._history[1:] + [self.plan(t)]
        idx = i + self._offsets
        tg = self.targets
        period = self.every * self.dt
        inputs = PlanInput(
            q.copy(), np.array(self._history), tg.positions[idx], tg.rotations[idx], tg.twists[idx], period
        )
        res = self.planner.plan(inputs, self._last_good)
        self._judge(i, res)

    def _switch(self, i: int, new: Plan) -> None:
        """``new`` takes effect at control step i (bent to carry on the old plan's velocity with ``blend``)."""
        self.plan = blend_switch(self.plan, new, i, self.dt) if self.blend else new

    def _judge(self, i: int, res: PlannerResult) -> None:
        """Apply (or schedule) the plan of ``res``, solved at control step i, or count why it is discarded."""
        m, t = self.metrics, i * self.dt
        m.add_solve(res.wall_time)
        over = self.budget_ms is not None and 1e3 * res.wall_time > self.budget_ms
        # A best-effort plan (converged, but the targets are out of reach) is still the best
        # nullspace reference there is: it is applied, and counted.
        usable = res.success or res.best_effort
        m.best_effort_solves += bool(res.best_effort) and usable and not over
        if usable and not over and np.all(np.isfinite(res.q_traj)):
            m.deadline_cut_solves += bool(res.deadline_cut)
            new = Plan(t + self._knots, np.concatenate([self._history[-1][None], res.q_traj]))
            ratio = self.limits.speed_ratio(new)
            if ratio is not None:
                m.velocity_ratio_max = max(m.velocity_ratio_max, ratio)
            self._last_good = res
            if self.keep_plans:
                self.plans.append((t, new))
            if self.realtime:
                self._pending = (t + res.wall_time, new)
            else:
                self._switch(i, new)
        elif over:
            m.add_failure(t, f"over budget ({1e3 * res.wall_time:.2f} ms)")
        elif usable:
            m.add_failure(t, f"non-finite plan discarded ({res.status})")
        else:
            m.add_failure(t, res.status)
