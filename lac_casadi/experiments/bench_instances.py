"""The bench's main table on recorded instances: every solver solves the same updates from the same guess.

A reference rollout of the converged ``gn`` solver records each update: its request (state,
history, targets) and the plan the update starts from (the previous ``gn`` plan, shifted).
Every entry then solves exactly those updates, warm-started from exactly those plans, and is
timed around the whole ``solve()`` call. The plans are scored on the horizon NLP's cost:

* f* per instance is the lowest cost any converged horizon solver reached on it;
* f0 is the cost of the feasible initial guess every solver started from;
* the *gap* of a plan is (f - f*) / (f0 - f*): the share of the decrease available from the
  start that the plan leaves unrealised (0 at the optimum, 1 for no progress). The cost is
  about 99 % a floor (the saturated collision term and the manipulability term at rest), so
  the cost itself cannot tell plans apart; the gap can;
* a plan is *matched* when its gap is at most :data:`MATCH_GAP` (or f - f* <= 1e-9 |f*|).

Speed-ups are like for like: the ratio of median times over the instances where both
solvers succeed and both plans are matched. The sequential formulation (Algorithm 1) solves
another NLP, so it gets no ratio.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..nlp import LacProblem, LacResult, PlanRequest, Solver, Weights, shift_plan
from ..nlp.rollout import TargetFn

__all__ = ["MATCH_GAP", "EntryRun", "Instance", "common_ratio", "gaps", "record_instances", "solve_instances"]

# A plan within 0.1 % of the available decrease of the optimum is at the optimum.
MATCH_GAP = 1e-3


@dataclass(frozen=True)
class Instance:
    """One recorded update.

    Attributes:
        request: The update's validated inputs.
        warm: The result it starts from (the previous reference plan, shifted by the solvers), or
            ``None`` for the first update (a cold start at ``request.q_current``).
        params: The horizon NLP's packed parameters of the request, for scoring.
        start_cost: f0, the horizon NLP's cost of the feasible initial guess.
    """

    request: PlanRequest
    warm: LacResult | None
    params: np.ndarray
    start_cost: float


@dataclass
class EntryRun:
    """One solver over every instance, in instance order.

    Attributes:
        name: The entry's name.
        formulation: ``"horizon"`` or ``"sequential"``.
        wall_ms: The whole ``solve()`` call [ms].
        success, iterations, cost: Per instance; cost is the horizon NLP's, of the returned plan.
        eval_ms: Time in evaluations as the solver reports it [ms] (NaN where it does not).
        statuses: The solver's status per instance.
    """

    name: str
    formulation: str
    wall_ms: np.ndarray
    success: np.ndarray
    iterations: np.ndarray
    cost: np.ndarray
    eval_ms: np.ndarray
    statuses: list[str]


def record_instances(
    problem: LacProblem, reference: Solver, q_start: np.ndarray, targets: TargetFn, n_updates: int, weights: Weights
) -> list[Instance]:
    """Run the reference rollout (each plan's first step executed) and keep every update it solved."""
    dt, N = problem.config.dt, problem.horizon
    history = [q_start.copy()] * 3
    cost = problem.horizon_functions().cost
    instances, prev = [], None
    for u in range(n_updates):
        steps = [targets((u + k + 1) * dt) for k in range(N)]
        request = problem.request(
            history[-1], np.array(history[-3:]), np.array([s[0] for s in steps]), np.array([s[1] for s in steps])
        )
        guess = shift_plan(prev.q_traj) if prev is not None else np.tile(request.q_current, (N, 1))
        guess = problem.feasible_plan(guess, request.q_commanded[-1])
        params = problem.pack_params(request, weights)
        instances.append(Instance(request, prev, params, float(cost(guess.ravel(), params))))
        prev = reference.solve(request, weights, warm=prev, skip_checks=True, evaluate=False)
        history.append(prev.q_traj[0].copy())
    return instances


def _eval_ms(solver: Solver) -> float:
    """Milliseconds the last solve spent in evaluations, where the solver reports it: the statistics of
    the generated gn kinds, of the casadi nlpsol kinds (Ipopt, sqpmethod, the library peers) and of
    SciPy's SLSQP have ``t_eval`` [s]; the generated sqp and rti kinds' C times nothing."""
    stats = solver.last_stats
    seconds = 0.0 if stats is None else float(stats.t_eval)
    return 1e3 * seconds if seconds > 0 else float("nan")  # 0: a kind whose C does not time its evaluations


def solve_instances(name: str, solver: Solver, instances: list[Instance], weights: Weights) -> EntryRun:
    """Solve every instance with ``solver`` from its recorded start, each timed around the whole call."""
    problem = solver.problem
    cost = problem.horizon_functions().cost
    n = len(instances)
    run = EntryRun(name, solver.formulation, np.zeros(n), np.zeros(n, bool), np.zeros(n), np.zeros(n), np.zeros(n), [])
    for i, inst in enumerate(instances):
        t0 = time.perf_counter()
        res = solver.solve(inst.request, weights, warm=inst.warm, skip_checks=True, evaluate=False)
        run.wall_ms[i] = 1e3 * (time.perf_counter() - t0)
        run.eval_ms[i] = _eval_ms(solver)
        run.success[i], run.iterations[i] = res.success, res.iterations
        run.cost[i] = float(cost(res.q_traj.ravel(), inst.params))
        run.statuses.append(res.status)
    return run


def gaps(runs: list[EntryRun], instances: list[Instance]) -> dict[str, np.ndarray]:
    """Per entry, the gap (f - f*) / (f0 - f*) of each instance; f* over the converged horizon entries."""
    horizon = [r for r in runs if r.formulation == "horizon"]
    best = np.full(len(instances), np.inf)
    for r in horizon:
        best = np.minimum(best, np.where(r.success, r.cost, np.inf))
    f0 = np.array([inst.start_cost for inst in instances])
    out = {}
    for r in runs:
        excess = r.cost - best
        tiny = excess <= 1e-9 * np.abs(best)
        span = np.maximum(f0 - best, 1e-12 * np.maximum(np.abs(best), 1.0))
        out[r.name] = np.where(tiny, 0.0, excess / span)
    return out


def common_ratio(entry: EntryRun, reference: EntryRun, gap: dict[str, np.ndarray]) -> tuple[float, int]:
    """(median entry time / median reference time, instance count) over the instances where both succeed
    with matched plans; (NaN, 0) when there are none or the entry solves another NLP."""
    if entry.formulation != reference.formulation:
        return float("nan"), 0
    both = entry.success & reference.success & (gap[entry.name] <= MATCH_GAP) & (gap[reference.name] <= MATCH_GAP)
    if not both.any():
        return float("nan"), 0
    return float(np.median(entry.wall_ms[both]) / np.median(reference.wall_ms[both])), int(both.sum())
