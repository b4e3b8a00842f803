"""Two solvers on one rollout: one drives it, the other solves each update's request again.

The benchmarks that compare two builds or settings of the generated gn solver on the worst case's
rollouts (``benchmarks/deadline_cut.py``, ``tolerance_tail.py``, ``reduced_start.py``,
``pose_curvature.py``) need the same thing: a rollout driven by one solver (the *lead*, whose
plans the rollout follows), and at every update the same request solved by a second one, from
the lead's warm start or its own, so that both see the same sequence of problems.
:class:`PairedSolver` is that solver; each update after the first (the cold start) is handed to a
callback as a :class:`PairedUpdate`, and what the callback returns (other than ``None``) is kept
in :attr:`PairedSolver.rows`. :func:`compare_builds` times two builds with it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..nlp import LacProblem, LacResult, PlanRequest, Solver, Weights, rollout
from .bench_motion import bench_cycle_targets, binding_start_and_targets
from .worst_case import stats_reader

__all__ = [
    "BUILD_COLUMNS",
    "BUILD_STATS",
    "PairedSolver",
    "PairedUpdate",
    "build_comparison_lines",
    "build_comparison_main",
    "closed_loop_build_lines",
    "compare_builds",
]


@dataclass(frozen=True)
class PairedUpdate:
    """One update of a paired rollout.

    Attributes:
        request: The update's request.
        warm: The lead's warm start (its previous plan): the other's too unless ``own_warm``.
        lead, other: The two results.
        lead_stats, other_stats: The ``last_stats`` fields asked for, after each solve (empty when none).
    """

    request: PlanRequest
    warm: LacResult
    lead: LacResult
    other: LacResult
    lead_stats: tuple[Any, ...]
    other_stats: tuple[Any, ...]


class PairedSolver:
    """A rollout's solver (:func:`lac_casadi.nlp.rollout`) that runs two solvers on each update.

    Args:
        lead: The solver whose plans the rollout follows.
        other: The solver that solves each update again: from the lead's warm start, or with
            ``own_warm`` from its own previous result.
        weights: The weights of every solve.
        record: Called with each update after the first; its value, unless ``None``, joins :attr:`rows`.
        stats: ``last_stats`` fields to read after each solve (both must be generated gn solvers then).
        alternate: Solve in turn lead first and other first, so that neither always runs with the
            caches the other left (for timings); False: the lead first.
        evaluate: Passed to both solves (``True``: each result carries its cost terms).
        own_warm: The other warm-starts from its own previous result instead of the lead's, so
            that each instance continues its own solves. For timings: a generated gn instance
            keeps state from one solve to the next (the evaluations at its returned plan, reused
            where the next start is that plan shifted bitwise; its secant corrections; its guess
            of the active set), and a start from another instance's plan, which differs in the
            last bits if at all, forfeits it. Both still solve the lead's requests. False: both
            start from the lead's warm start (for comparisons of what two solves from one start
            reach).

    Attributes:
        rows: What ``record`` returned, one entry per recorded update, in order.
    """

    def __init__(
        self,
        lead: Solver,
        other: Solver,
        weights: Weights,
        record: Callable[[PairedUpdate], Any],
        stats: tuple[str, ...] = (),
        alternate: bool = False,
        evaluate: bool = True,
        own_warm: bool = False,
    ) -> None:
        self.lead, self.other, self.weights, self.record = lead, other, weights, record
        self.alternate, self.evaluate, self.own_warm = alternate, evaluate, own_warm
        self._other_last: LacResult | None = None
        self._read = (stats_reader(lead.last_stats, stats), stats_reader(other.last_stats, stats)) if stats else None
        self._turn = 0
        self.rows: list[Any] = []

    def _one(self, solver: Solver, read: Callable[[], tuple[Any, ...]] | None, request, warm):
        res = solver.solve(request, self.weights, warm=warm, skip_checks=True, evaluate=self.evaluate)
        return res, (read() if read else ())

    def solve(
        self, request: PlanRequest, weights: Weights | None = None, warm: LacResult | None = None, **_: Any
    ) -> LacResult:
        read_lead, read_other = self._read or (None, None)
        self._turn += 1
        # the rollout's first update is cold (warm None) for both; later ones warm for both
        other_warm = (self._other_last if warm is not None else None) if self.own_warm else warm
        if self.alternate and self._turn % 2 == 0:
            other, other_stats = self._one(self.other, read_other, request, other_warm)
            lead, lead_stats = self._one(self.lead, read_lead, request, warm)
        else:
            lead, lead_stats = self._one(self.lead, read_lead, request, warm)
            other, other_stats = self._one(self.other, read_other, request, other_warm)
        self._other_last = other
        if warm is not None:  # the first update starts cold: not recorded
            row = self.record(PairedUpdate(request, warm, lead, other, lead_stats, other_stats))
            if row is not None:
                self.rows.append(row)
        return lead


# The last_stats fields compare_builds reads after each solve.
BUILD_STATS = ("t_total", "t_qp", "iterations", "qp_iterations")
# The columns of each row of compare_builds.
BUILD_COLUMNS = (
    "t_ms", "qp_ms", "iterations", "qp_changes",
    "base_t_ms", "base_qp_ms", "base_iterations", "base_qp_changes",
    "plan_difference", "ok", "base_ok",
)  # fmt: skip


def _build_row(u: PairedUpdate) -> tuple[float, ...]:
    (ta, qa, ia, wa), (tb, qb, ib, wb) = u.lead_stats, u.other_stats
    diff = float(np.abs(u.lead.q_traj - u.other.q_traj).max())
    return (1e3 * ta, 1e3 * qa, ia, wa, 1e3 * tb, 1e3 * qb, ib, wb, diff, u.lead.success, u.other.success)


def compare_builds(problem: LacProblem, solver: Solver, baseline: Solver, updates: int) -> dict[str, np.ndarray]:
    """Two generated gn builds of ``problem`` on the worst case's two rollouts, for timings.

    ``solver`` drives each rollout (the bench motion, and the one where joint bounds and velocity
    limits bind: :mod:`~lac_casadi.experiments.bench_motion`); ``baseline`` solves every update's
    request too, warm-started from its own previous plan (``own_warm``: each instance keeps its own
    stage cache, secant corrections and active-set guess), the two in turn first.

    Returns:
        Per rollout (``"bench"``, ``"binding"``), one row per warm-started update with the columns
        :data:`BUILD_COLUMNS`: C-measured solve and QP times [ms], SQP iterations and QP
        working-set changes (``lac_stats.qp_iterations``) of each, the largest joint difference of
        the two plans [rad], and whether each succeeded.
    """
    weights = Weights()
    out = {}
    rollouts = {"bench": bench_cycle_targets(problem), "binding": binding_start_and_targets(problem)}
    for name, (q_start, targets) in rollouts.items():
        paired = PairedSolver(
            solver, baseline, weights, _build_row, stats=BUILD_STATS, alternate=True, evaluate=False, own_warm=True
        )
        rollout(problem, paired, q_start, targets, updates + 1, weights=weights)
        out[name] = np.array(paired.rows, dtype=float).reshape(-1, len(BUILD_COLUMNS))
    return out


def _quantiles(t: np.ndarray) -> np.ndarray:
    return np.array([*np.quantile(t, [0.5, 0.99, 0.999]), t.max()])


def build_comparison_lines(rows: dict[str, np.ndarray], label: str, baseline_label: str) -> list[str]:
    """The Markdown table of :func:`compare_builds`: per rollout and build, the iterations and QP
    changes (mean / max), the C-measured times (median, p99, p99.9, max), their ratios to the
    baseline's (median / p99.9 / max), and the time in QPs (median, p99.9, ratios)."""
    lines = [
        "| rollout | build | iterations mean / max | QP changes mean / max | C median [ms] | p99 | p99.9 | max "
        "| ratio median / p99.9 / max | QP median [ms] | QP p99.9 | QP ratio median / p99.9 |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    notes = []
    for name, r in rows.items():
        if not (r[:, 9].all() and r[:, 10].all()):
            notes.append(f"({name}: {int((r[:, 9] == 0).sum())} {label} and {int((r[:, 10] == 0).sum())} "
                         f"{baseline_label} solves failed)")  # fmt: skip
        base_t, base_q = _quantiles(r[:, 4]), _quantiles(r[:, 5])
        for lab, c in ((f"{baseline_label} (baseline)", 4), (label, 0)):
            t, q = _quantiles(r[:, c]), _quantiles(r[:, c + 1])
            it, qc = r[:, c + 2], r[:, c + 3]
            ratio, qratio = t / base_t, q / base_q
            lines.append(
                f"| {name} | {lab} | {it.mean():.2f} / {it.max():.0f} | {qc.mean():.1f} / {qc.max():.0f} "
                f"| {t[0]:.3f} | {t[1]:.3f} | {t[2]:.3f} | {t[3]:.3f} "
                f"| {ratio[0]:.2f} / {ratio[2]:.2f} / {ratio[3]:.2f} "
                f"| {q[0]:.3f} | {q[2]:.3f} | {qratio[0]:.2f} / {qratio[2]:.2f} |"
            )
        notes.append(f"({name}: the two plans differ by at most {r[:, 8].max():.1e} rad)")
    return [*lines, "", *notes, "", "QP changes: working-set changes of all the update's QPs, plus one per QP "
            "(lac_stats.qp_iterations)"]  # fmt: skip


def build_comparison_main(
    argv: list[str] | None,
    doc: str,
    flags: tuple[str, ...],
    baseline_flags: tuple[str, ...],
    label: str,
    baseline_label: str,
    subject: str,
    scenario: str | None = None,
) -> int:
    """The command line of a benchmark that compares two builds of the gn solver, each the generated
    code with extra compiler ``flags`` (``()``: as generated; ``benchmarks/reduced_start.py``,
    ``pose_curvature.py``): ``--updates`` per rollout and ``--out`` (the cache), then
    :func:`compare_builds` and its table, with the machine reference before and after. ``doc``: the
    script's docstring (its first line is the description); ``subject``: what is compared, for the
    heading. With a ``scenario``, also ``--scenario`` (that by default; ``none`` skips it): each
    build's closed loop on it (:func:`closed_loop_build_lines`)."""
    import argparse

    from ..codegen import load_solver
    from ..codegen.build import NATIVE_FLAGS
    from ..nlp import ProblemConfig, SolverOptions
    from ..robots import load_robot
    from .bench import machine_reference_ms
    from .worst_case import WORST_CASE_HORIZON

    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--updates", type=int, default=2500, help="warm-started updates per rollout (default 2500)")
    ap.add_argument("--out", default=None, help="cache folder of the generated solvers (default: as lac-casadi's)")
    if scenario is not None:
        ap.add_argument("--scenario", default=scenario, help=f"closed-loop scenario ('none': skip; default {scenario})")
    args = ap.parse_args(argv)

    problem = LacProblem(load_robot(), ProblemConfig(horizon=WORST_CASE_HORIZON))

    def build(extra: tuple[str, ...]) -> Solver:
        return load_solver(
            problem, "gn", SolverOptions(), out=args.out, flags=(*NATIVE_FLAGS, *extra) if extra else None
        )

    solver, baseline = build(flags), build(baseline_flags)
    before = machine_reference_ms()
    rows = compare_builds(problem, solver, baseline, args.updates)
    after = machine_reference_ms()
    names = " ".join(flags) or "as generated", " ".join(baseline_flags) or "as generated"
    print(f"gn, N = {problem.horizon}, {args.updates} warm-started updates per rollout; {subject}")
    print(f"({names[0]} against {names[1]}); machine reference {before:.1f} ms before, {after:.1f} ms after")
    print()
    print("\n".join(build_comparison_lines(rows, label, baseline_label)), flush=True)
    if scenario is not None and args.scenario != "none":
        print()
        builds = {label: flags, baseline_label: baseline_flags}
        print("\n".join(closed_loop_build_lines(builds, args.scenario, args.out)), flush=True)
    return 0


def closed_loop_build_lines(builds: dict[str, tuple[str, ...]], scenario: str, out: str | None = None) -> list[str]:
    """A table of gn builds (label: extra compiler flags, ``()`` as generated) in the closed loop of
    ``scenario`` (``run --mode horizon``, the compiled loop): each build's SQP iterations per update
    (mean / max) and C-measured solve times, from its C statistics after every solve (the bench's
    recorder), and the run's minimum distance and largest flange position error; the machine
    reference after each run."""
    from ..codegen import load_solver
    from ..codegen.build import NATIVE_FLAGS
    from ..paths import cache_dir
    from ..robots import load_robot
    from ..sim.simulate import RunSettings, planner_problem, simulate
    from ..tasks.scenarios import load_scenario
    from .bench import BackendRecorder, machine_reference_ms

    robot = load_robot()
    sc = load_scenario(scenario, robot=robot)
    settings = RunSettings(
        duration=sc.duration, mode="horizon", lac_rate=sc.lac_rate, horizon=sc.horizon, build_generated=True,
        generated_dir=str(cache_dir(out)),
    )  # fmt: skip
    problem = planner_problem(robot, settings)
    lines = [
        f"Closed loop, scenario {scenario} (`run --mode horizon`), each build in its own run:",
        "",
        "| build | updates | iterations mean / max | C median [ms] | C p99 | C max | min distance [mm] "
        "| position max [mm] | machine reference after [ms] |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for label, flags in builds.items():
        flags_in = (*NATIVE_FLAGS, *flags) if flags else None
        solver = load_solver(problem, "gn", out=out, flags=flags_in, log=False, progress=False)
        recorder = BackendRecorder(solver)  # every backend solve passes through it
        res = simulate(
            robot, sc.trajectory, sc.q_init, settings, weights=sc.weights, gains=sc.gains, attach_bar=sc.bar,
            solver=solver,
        )  # fmt: skip
        stats = np.array(recorder.stats, dtype=float)
        t, it = 1e3 * stats[:, 0], stats[:, 5]  # BackendRecorder's columns: t_total first, iterations last
        lines.append(
            f"| {label} | {len(it)} | {it.mean():.2f} / {it.max():.0f} | {np.median(t):.3f} | "
            f"{np.percentile(t, 99):.3f} | {t.max():.3f} | {1e3 * res.metrics['min_distance_m']:.2f} | "
            f"{1e3 * res.metrics['position_max_m']:.4f} | {machine_reference_ms():.1f} |"
        )
    return lines
