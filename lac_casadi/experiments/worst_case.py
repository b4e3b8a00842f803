"""The worst-case section of ``lac-casadi bench``: the tail of the gn solver's update times.

Many warm-started N = 10 updates of two rollouts (:func:`worst_case`): the bench's own
motion and one where joint bounds and velocity limits bind
(:func:`~lac_casadi.experiments.bench_motion.binding_start_and_targets`). Each update is
timed whole, its C statistics are read from ``last_stats``, and its plan is checked
against the limits (:func:`plan_binding`).
"""

from __future__ import annotations

import operator
import re
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import BuildError, InputError
from ..nlp import LacProblem, LacResult, PlanRequest, Solver, Weights, rollout
from .bench_motion import bench_cycle_targets, binding_start_and_targets

__all__ = [
    "BINDING_TOLERANCE",
    "DEADLINE_LABEL",
    "PLAIN_LABEL",
    "POSE_CURVATURE_LABEL",
    "WORST_CASE_DEADLINE_S",
    "UpdateRecords",
    "WORST_CASE_HORIZON",
    "WORST_CASE_STATS",
    "WorstCase",
    "plan_binding",
    "stats_reader",
    "worst_case",
    "worst_case_lines",
    "worst_case_summary",
]

WORST_CASE_HORIZON = 10
# The last_stats fields each worst-case update records, in this order.
WORST_CASE_STATS = ("t_total", "iterations", "qp_iterations", "qp_active", "qp_status")
BINDING_TOLERANCE = 1e-9  # [rad] a plan this close to a joint bound or a velocity limit lies on it
# The bench's deadline variant: a 1 kHz control cycle less 0.2 ms for the Python call around the C solve [s]
WORST_CASE_DEADLINE_S = 0.8e-3
DEADLINE_LABEL = f"deadline {1e3 * WORST_CASE_DEADLINE_S:g} ms"
PLAIN_LABEL = "plain Gauss-Newton"
POSE_CURVATURE_LABEL = "pose curvature"


def stats_reader(stats: Any, names: tuple[str, ...]) -> Callable[[], tuple[Any, ...]]:
    """A function that returns the fields ``names`` of the ctypes struct ``stats``, as the last solve left them.

    The names are looked up in ``type(stats)._fields_`` once, here, so that a missing field
    is an error before the first update rather than a silent default inside the loop.

    Args:
        stats: A solver's ``last_stats`` (the struct its C library writes into), or ``None``.
        names: Field names.

    Returns:
        ``read() -> tuple`` of the fields' current values, in the order of ``names``.

    Raises:
        InputError: ``stats`` is ``None`` (not a generated gn solver).
        BuildError: ``stats`` lacks one of the fields (a library built by another version).
    """
    if stats is None:
        raise InputError("the worst-case bench needs a generated gn solver (it reads last_stats); this one has none")
    present = [f[0] for f in type(stats)._fields_]
    missing = [n for n in names if n not in present]
    if missing:
        raise BuildError(
            f"the solver's last_stats ({type(stats).__name__}) lacks {', '.join(map(repr, missing))}; "
            f"its fields are {', '.join(present)}. Rebuild the solver with this version of lac_casadi, "
            "or skip the worst-case section (`lac-casadi bench --worst-case-updates 0`)"
        )
    get = operator.attrgetter(*names)
    return (lambda: (get(stats),)) if len(names) == 1 else (lambda: get(stats))


def plan_binding(
    q_traj: np.ndarray,
    q_last_command: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    max_step: np.ndarray,
    tol: float = BINDING_TOLERANCE,
) -> tuple[bool, bool, bool]:
    """Whether a plan lies on a joint bound or a velocity limit, from the plan alone (numpy).

    The velocity limits constrain the steps ``|q_k - q_{k-1}| <= max_step``, k = 1..N, with
    q_0 the last command (:meth:`LacProblem.max_step`).

    Args:
        q_traj: (N, nq) plan [rad].
        q_last_command: (nq,) the last command, q_0 [rad].
        lower, upper: (nq,) joint bounds [rad].
        max_step: (nq,) largest step per horizon step [rad] (``inf``: none).
        tol: Distance that counts as on the limit [rad].

    Returns:
        ``(at_bound, at_velocity_limit, beyond_velocity_limit)``: some q_k lies within ``tol``
        of a bound; some step's size lies within ``tol`` of ``max_step``; some step exceeds
        ``max_step`` by more than ``tol`` (a solver that does not enforce the limits).
    """
    q = np.asarray(q_traj, dtype=float)
    steps = np.abs(np.diff(q, axis=0, prepend=np.asarray(q_last_command, dtype=float)[None]))
    at_bound = bool(np.any((np.abs(q - lower) <= tol) | (np.abs(upper - q) <= tol)))
    excess = steps - max_step  # -inf for a joint without a limit
    return at_bound, bool(np.any(np.abs(excess) <= tol)), bool(np.any(excess > tol))


@dataclass(frozen=True)
class UpdateRecords:
    """Per-update records of warm-started updates, one row each, in order.

    Attributes:
        wall_s: Seconds of each whole ``Solver.solve`` call (``time.perf_counter``) [s].
        c_total_s: ``last_stats.t_total`` of the same call, measured inside C [s].
        usable: The plan is one the loop applies: a success or a best-effort plan.
        converged: Usable, and the solve converged (a best-effort plan, whose target is out of
            reach, counts as converged; a plan a deadline cut short does not).
        deadline_cut: Usable, but a deadline (``SolverOptions.deadline``) ended the solve first.
        best_effort: Usable, but the position error exceeds the pose tolerance.
        statuses: The status text of each update.
        iterations: SQP iterations.
        qp_iterations: QP iterations, summed over the SQP iterations.
        qp_active: Active constraints (joint bounds or velocity limits) at the last QP's solution.
        qp_status: The last QP's status (0: optimal).
        plan_at_bound, plan_at_velocity_limit, plan_beyond_velocity_limit: :func:`plan_binding`
            of the returned plan.
    """

    wall_s: np.ndarray
    c_total_s: np.ndarray
    usable: np.ndarray
    converged: np.ndarray
    deadline_cut: np.ndarray
    best_effort: np.ndarray
    statuses: tuple[str, ...]
    iterations: np.ndarray
    qp_iterations: np.ndarray
    qp_active: np.ndarray
    qp_status: np.ndarray
    plan_at_bound: np.ndarray
    plan_at_velocity_limit: np.ndarray
    plan_beyond_velocity_limit: np.ndarray

    @classmethod
    def concatenate(cls, parts: Iterable[UpdateRecords]) -> UpdateRecords:
        """The records of several runs, one after the other."""
        parts = list(parts)
        return cls(
            **{
                name: (sum((p.statuses for p in parts), ()) if name == "statuses" else
                       np.concatenate([getattr(p, name) for p in parts]))
                for name in cls.__dataclass_fields__
            }
        )  # fmt: skip


class _TimedSolver:
    """Stands in for the solver in :func:`~lac_casadi.nlp.rollout`: each update is the control
    loop's fast-path call, timed whole, with its C statistics and the plan's binding recorded."""

    def __init__(self, solver: Solver, read_stats: Callable[[], tuple[Any, ...]], limits: tuple) -> None:
        self.solver, self.read_stats, self.limits = solver, read_stats, limits
        self.rows, self.outcomes = [], []

    def solve(
        self,
        request: PlanRequest,
        weights: Weights | None = None,
        warm: LacResult | None = None,
        *,
        skip_checks: bool = False,
    ) -> LacResult:
        t0 = time.perf_counter()
        result = self.solver.solve(request, weights, warm=warm, skip_checks=skip_checks, evaluate=False)
        wall = time.perf_counter() - t0
        if warm is not None:  # a rollout's first update starts cold: not a warm-started update
            self.rows.append(
                (wall, *self.read_stats(), *plan_binding(result.q_traj, request.q_commanded[-1], *self.limits))
            )
            cut = result.deadline_cut
            self.outcomes.append((result.success or result.best_effort, cut, result.best_effort, result.status))
        return result

    def records(self) -> UpdateRecords:
        names = ("wall", *WORST_CASE_STATS, "at_bound", "at_velocity_limit", "beyond_velocity_limit")
        col = dict(zip(names, np.array(self.rows, dtype=float).reshape(-1, len(names)).T))
        usable, cut, best_effort, statuses = zip(*self.outcomes) if self.outcomes else ((), (), (), ())
        usable, cut = np.array(usable, dtype=bool), np.array(cut, dtype=bool)
        return UpdateRecords(
            wall_s=col["wall"],
            c_total_s=col["t_total"],
            usable=usable,
            converged=usable & ~cut,
            deadline_cut=cut,
            best_effort=np.array(best_effort, dtype=bool),
            statuses=tuple(statuses),
            iterations=col["iterations"].astype(int),
            qp_iterations=col["qp_iterations"].astype(int),
            qp_active=col["qp_active"].astype(int),
            qp_status=col["qp_status"].astype(int),
            plan_at_bound=col["at_bound"].astype(bool),
            plan_at_velocity_limit=col["at_velocity_limit"].astype(bool),
            plan_beyond_velocity_limit=col["beyond_velocity_limit"].astype(bool),
        )


def _status_kind(status: str) -> str:
    """A status text with its numbers elided, so that failures of one kind count together."""
    return re.sub(r"[-+]?\d+(\.\d*)?([eE][-+]?\d+)?", "#", status)


def worst_case_summary(records: UpdateRecords) -> dict:
    """Statistics of a set of updates: the tail of the times, failures, iterations, binding.

    Percentiles interpolate linearly between order statistics (``numpy.percentile``'s
    default); ``p99_9`` is the 99.9th percentile. Times in ms.
    """
    n = len(records.wall_s)
    if n == 0:
        raise InputError("worst_case_summary() needs at least one update")
    wall, c_total, ok = 1e3 * records.wall_s, 1e3 * records.c_total_s, records.converged
    failures = Counter(_status_kind(s) for s, good in zip(records.statuses, records.usable) if not good)
    binding = records.plan_at_bound | records.plan_at_velocity_limit
    return {
        "updates": n,
        "wall_ms": {
            "median": float(np.median(wall)),
            "p99": float(np.percentile(wall, 99)),
            "p99_9": float(np.percentile(wall, 99.9)),
            "max": float(wall.max()),
        },
        "c_total_ms": {
            "median": float(np.median(c_total)),
            "p99_9": float(np.percentile(c_total, 99.9)),
            "max": float(c_total.max()),
        },
        "converged_wall_median_ms": float(np.median(wall[ok])) if ok.any() else float("nan"),
        "converged_c_median_ms": float(np.median(c_total[ok])) if ok.any() else float("nan"),
        "failures": int(n - records.usable.sum()),
        "deadline_cut": int(records.deadline_cut.sum()),
        "failure_statuses": dict(failures.most_common()),
        "best_effort": int(records.best_effort.sum()),
        "iterations": {"mean": float(records.iterations.mean()), "max": int(records.iterations.max())},
        "qp_iterations": {"mean": float(records.qp_iterations.mean()), "max": int(records.qp_iterations.max())},
        "qp_active_fraction": float(np.mean(records.qp_active > 0)),
        "qp_not_optimal": int(np.sum(records.qp_status != 0)),
        "plan_at_bound_fraction": float(records.plan_at_bound.mean()),
        "plan_at_velocity_limit_fraction": float(records.plan_at_velocity_limit.mean()),
        "plan_binding_fraction": float(binding.mean()),
        "plan_beyond_velocity_limit_fraction": float(records.plan_beyond_velocity_limit.mean()),
    }


@dataclass(frozen=True)
class WorstCase:
    """What :func:`worst_case` measured.

    Attributes:
        records: The per-update records of each rollout: ``"bench"`` and ``"binding"``, in run order.
        summary: :func:`worst_case_summary` of each rollout and of all updates (``"all"``),
            plus ``"horizon"``.
    """

    records: dict[str, UpdateRecords]
    summary: dict


def worst_case(
    problem: LacProblem,
    solver: Solver,
    updates: int = 10_000,
    *,
    weights: Weights | None = None,
    variants: Mapping[str, tuple[Solver, str]] | None = None,
) -> WorstCase:
    """The tail of a generated gn solver's update times over many warm-started updates.

    Two rollouts run one after the other (:func:`~lac_casadi.nlp.rollout`: each plan's first
    step is executed exactly and enters the next update's command history): half the updates
    on the bench's motion (:func:`bench_cycle_targets`), the rest on
    :func:`binding_start_and_targets`. Each update is the control loop's fast path
    (``solver.solve(request, weights, warm=previous, skip_checks=True, evaluate=False)``)
    timed whole with ``time.perf_counter``, and ``last_stats`` of the same call is read after
    it. Each rollout's first update starts cold and is run but not counted.

    Args:
        problem: The problem (the bench uses N = 10).
        solver: A generated ``gn`` solver of ``problem``.
        updates: Warm-started updates in all (at least 2).
        weights: Objective weights (defaults if ``None``).
        variants: Other generated gn solvers of ``problem``, by label, each with a line that
            says what it is (the bench's: the solver with a deadline, the plain Gauss-Newton
            build and the build with the opt-in pose curvature). Each runs the same two
            rollouts, right after ``solver``'s, so that all meet the same machine; its records
            come under ``"<label> bench"`` and ``"<label> binding"``, its summary under
            ``summary["variants"][label]`` (with the line as ``"about"``).

    Raises:
        InputError: fewer than 2 updates, or a solver without ``last_stats``.
        BuildError: a solver whose ``last_stats`` lacks a field of
            :data:`WORST_CASE_STATS` (:func:`stats_reader`).
    """
    if updates < 2:
        raise InputError(f"worst_case() needs at least 2 updates (one per rollout), got {updates}")
    variants = dict(variants or {})
    if "" in variants:
        raise InputError("worst_case(): a variant needs a non-empty label")
    solvers = {"": solver, **{label: s for label, (s, _) in variants.items()}}
    readers = {key: stats_reader(s.last_stats, WORST_CASE_STATS) for key, s in solvers.items()}
    weights = weights or Weights()  # one instance, as the control loop: packed once, not per call
    limits = (*problem.bounds(), problem.max_step())
    runs = {
        "bench": (bench_cycle_targets(problem), updates // 2),
        "binding": (binding_start_and_targets(problem), updates - updates // 2),
    }
    records: dict[str, dict[str, UpdateRecords]] = {key: {} for key in solvers}
    for name, ((q_start, targets), n) in runs.items():
        for key, s in solvers.items():
            timed = _TimedSolver(s, readers[key], limits)
            rollout(problem, timed, q_start, targets, n + 1, weights=weights)
            records[key][name] = timed.records()

    def summarise(recs: dict[str, UpdateRecords]) -> dict:
        out = {name: worst_case_summary(r) for name, r in recs.items()}
        out["all"] = worst_case_summary(UpdateRecords.concatenate(recs.values()))
        return out

    summary = {"horizon": problem.horizon, **summarise(records[""])}
    all_records = dict(records[""])
    if variants:
        summary["variants"] = {
            label: {"about": about, **summarise(records[label])} for label, (_, about) in variants.items()
        }
    for label in variants:
        all_records.update({f"{label} {name}": r for name, r in records[label].items()})
    return WorstCase(all_records, summary)


def worst_case_lines(wc: dict[str, Any]) -> list[str]:
    """The worst-case section of the markdown report."""
    lines = [
        f"Worst case, gn, N = {wc['horizon']}: warm-started updates, each `solve(..., evaluate=False)` timed whole "
        "(wall) and inside C (C):",
        "",
        "| rollout | updates | wall median | p99 | p99.9 | max | C median | C p99.9 | C max | converged median "
        "| failed | cut by the deadline | iter mean/max | QP it mean/max | QP active | on a limit "
        "| beyond velocity limit |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: "
        "| ---: | ---: |",
    ]
    variants = wc.get("variants", {})
    groups = [("", wc), *((f"{label}: ", group) for label, group in variants.items())]
    for label, group in groups:
        for name in ("bench", "binding", "all"):
            r = group[name]
            wall, c = r["wall_ms"], r["c_total_ms"]
            lines.append(
                f"| {label}{name} | {r['updates']} | {wall['median']:.3f} | {wall['p99']:.3f} | {wall['p99_9']:.3f} | "
                f"{wall['max']:.3f} | {c['median']:.3f} | {c['p99_9']:.3f} | {c['max']:.3f} | "
                f"{r['converged_wall_median_ms']:.3f} | {r['failures']} | {r['deadline_cut']} | "
                f"{r['iterations']['mean']:.2f}/"
                f"{r['iterations']['max']} | {r['qp_iterations']['mean']:.2f}/{r['qp_iterations']['max']} | "
                f"{r['qp_active_fraction']:.1%} | {r['plan_binding_fraction']:.1%} | "
                f"{r['plan_beyond_velocity_limit_fraction']:.1%} |"
            )
    lines += [
        "",
        "Times in ms; converged median over the updates whose solve converged (not those a deadline cut short: "
        "their plans are the last accepted iterate, usable and not failed); QP active: updates whose last QP "
        "had active constraints (qp_active > 0); on a limit: plans within 1e-9 rad of a joint bound or a velocity "
        "limit (numpy, from the plan).",
    ]
    for label, group in variants.items():
        lines += ["", f"{label}: {group['about']}"]
    statuses = wc["all"]["failure_statuses"]
    if statuses:
        lines += ["", "Failed updates: " + "; ".join(f"{n} x `{s}`" for s, n in statuses.items())]
    return lines
