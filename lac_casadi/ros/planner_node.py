"""``lac-casadi ros planner``: the look-ahead optimiser, streaming the nullspace plan.

Each time a ``/joint_states`` sample arrives whose stamp has reached the next update (one
every ``1 / lac_rate`` seconds of stamps), the node solves the look-ahead NLP with the
scenario's generated solver (the kind of the run mode ``horizon``, :func:`~lac_casadi.sim.choice.pick_solver`;
built on first use) from that sample and the target paths at the N horizon steps after its
stamp, and publishes

* ``/lac/nullspace_plan``: N + 1 points, the q_d it started from at the sample's stamp
  (``time_from_start`` 0) and the N planned knots, one update period apart, with each
  segment's velocity; the header stamp is the sample's, so a receiver knows what it was computed from;
* ``/lac/diagnostics``: the solve time, status, failed solves so far, the smallest capsule
  distance at the measured q, and the time from the sample's stamp to the publication.

A failed solve (or a non-finite plan) publishes no plan, only an ERROR diagnostic: the
receiver keeps its last plan. Bad samples and paths are reported and skipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState, WaitSet

from ..robots import load_robot
from ..sim.choice import pick_solver, planner_problem
from ..sim.notices import Notices
from ..sim.plan import Plan
from ..sim.planners import LacPlanner, PlanInput, PlannerResult
from ..sim.settings import RunSettings
from ..tasks.scenarios import load_scenario
from .convert import (
    ERROR,
    OK,
    WARN,
    BadMessage,
    LateMessage,
    PlanEncoder,
    StampGuard,
    newest_path,
    read_joint_state,
    status,
)
from .dds import JOINT_STATES_TOPIC, PLAN_TOPIC, Bus, now_ns, target_path_topic, write_cdr
from .messages import JointState, JointTrajectory
from .messages import Path as PathMsg
from .node import Node
from .targets import ArmPath, TargetPaths

__all__ = ["PlannerOptions", "UpdateGrid", "run_planner"]


class UpdateGrid:
    """When the planner's updates are due: on a fixed grid of sample stamps, one period apart.

    The first update is due at the first sample; update k at ``first + k period``. A sample
    within a twentieth of a period before a grid time counts as that time's (stamps are whole
    control steps, the period a whole number of them). An update made from a later sample than
    its grid time (the planner busy, or the due sample rejected) does not move the grid: the
    next is due at the next grid time after that sample, as ``run --realtime`` updates at fixed
    times whatever its solves take.

    Args:
        period_ns: The update period [ns] (> 0).
    """

    def __init__(self, period_ns: int) -> None:
        self.period_ns = int(period_ns)
        self.next_ns: int | None = None

    def due(self, stamp: int) -> bool:
        """Whether a sample stamped ``stamp`` [ns] is due for an update."""
        return self.next_ns is None or stamp >= self.next_ns - self.period_ns // 20

    def advance(self, stamp: int) -> None:
        """An update was made from the sample stamped ``stamp``: the next is due at the grid time after it."""
        if self.next_ns is None:
            self.next_ns = stamp
        skipped = (stamp + self.period_ns // 20 - self.next_ns) // self.period_ns  # grid times it is at or past
        self.next_ns += (max(skipped, 0) + 1) * self.period_ns


@dataclass(frozen=True)
class PlannerOptions:
    """The planner node's settings.

    Attributes:
        scenario: The scenario (robot, weights, update rate, horizon).
        max_sample_age_s: A joint state older than this on arrival is skipped as stale [s].
        domain: The DDS domain (``None``: ``$ROS_DOMAIN_ID`` or 0).
        wait_start: Say ``ready`` and take the stop from stdin (``lac-casadi ros launch``).
        quiet: No diagnostics on stderr.
        deadline_ms: The solve deadline [ms] (:attr:`~lac_casadi.sim.RunSettings.deadline_ms`): a
            solve that would run longer publishes its last accepted iterate; ``None``: none.
    """

    scenario: str = "collision"
    max_sample_age_s: float = 0.05
    domain: int | None = None
    wait_start: bool = False
    quiet: bool = False
    deadline_ms: float | None = None


class _Planner:
    def __init__(self, opts: PlannerOptions, node: Node) -> None:
        self.node = node
        robot = self.robot = load_robot(None)
        sc = load_scenario(opts.scenario, robot=robot)
        self.names = list(robot.joint_names)
        settings = RunSettings(
            mode="horizon", lac_rate=sc.lac_rate, horizon=sc.horizon, build_generated=True, deadline_ms=opts.deadline_ms
        )
        problem = planner_problem(robot, settings)
        notices = Notices()
        solver = pick_solver(problem, settings, notices)
        for text in notices.texts:
            node.report(WARN if "in-process" in text else OK, text)
        self.planner = LacPlanner(solver, sc.weights)
        self.horizon, self.period = sc.horizon, problem.config.dt
        self.period_ns = int(round(self.period * 1e9))
        self.distances = problem.sym.capsule_distances
        self.paths = TargetPaths([a.name for a in robot.arms])
        self.path_guards = {a: StampGuard(f"{a} target_path", 0.5) for a in self.paths.arms}
        self.js_guard = StampGuard("joint_states", opts.max_sample_age_s)
        bus: Bus = node.bus
        self.js_reader = bus.reader(JOINT_STATES_TOPIC, JointState)
        self.path_readers = {a: bus.reader(target_path_topic(a), PathMsg) for a in self.paths.arms}
        self.plan_writer = bus.writer(PLAN_TOPIC, JointTrajectory)
        self.plan_encoder = PlanEncoder(self.names, self.horizon + 1)
        self.waitset = WaitSet(bus.participant)
        self.waitset.attach(ReadCondition(self.js_reader, SampleState.Any | ViewState.Any | InstanceState.Any))
        self.grid = UpdateGrid(self.period_ns)
        # The targets sampled ahead for the next update: (stamp, paths version, (p, R, v)).
        self.prepared: tuple[int, int, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None
        self.last_plan: Plan | None = None  # in seconds after `base_ns`
        self.base_ns = 0
        self.warm: PlannerResult | None = None
        self.history: list[np.ndarray] = []
        self.failed = 0
        self.solves = 0

    def poll_paths(self, now: int) -> None:
        for arm, reader in self.path_readers.items():

            def reject(exc: Exception, arm: str = arm) -> None:
                level = ERROR if isinstance(exc, BadMessage) else WARN
                self.node.report(level, f"{arm} target_path rejected: {exc}")

            newest = newest_path(Bus.take(reader), self.horizon + 1, self.path_guards[arm], now, reject)
            if newest is not None:
                self.paths.update(arm, ArmPath(*newest))

    def latest_sample(self, marks: dict[str, int]) -> tuple[int, np.ndarray] | None:
        """The newest valid joint state waiting, or ``None``; each one waiting is checked (and a bad one reported)."""
        msgs = Bus.take(self.js_reader)
        now = marks["taken"] = now_ns()
        latest = None
        for msg in msgs:
            try:
                stamp, q, _ = read_joint_state(msg, self.names)
                self.js_guard.check(stamp, now)
            except (BadMessage, LateMessage) as exc:
                self.node.report(ERROR if isinstance(exc, BadMessage) else WARN, f"joint_states rejected: {exc}")
                continue
            latest = (stamp, q)
        marks["decoded"] = now_ns()
        return latest

    def horizon_targets(self, stamp: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The targets at the N horizon steps after ``stamp``: the ones prepared ahead if they are for it."""
        if self.prepared is not None and self.prepared[:2] == (stamp, self.paths.version):
            return self.prepared[2]
        p, R, v, _ = self.paths.sample_many(stamp + self.period_ns * np.arange(1, self.horizon + 1))
        return p, R, v

    def prepare(self) -> None:
        """Sample the targets of the next update ahead (its sample is expected at the stamp it is due)."""
        stamp = self.grid.next_ns
        if stamp is None or not self.paths.covers(stamp + self.period_ns * self.horizon):
            return
        if self.prepared is None or self.prepared[:2] != (stamp, self.paths.version):
            self.prepared = (stamp, self.paths.version, self.horizon_targets(stamp))

    def update(self, stamp: int, q: np.ndarray, marks: dict[str, int]) -> None:
        """A look-ahead update from the sample ``(stamp, q)``; ``marks``: the wall times [ns] of its stages so far."""
        horizon_ns = stamp + self.period_ns * np.arange(1, self.horizon + 1)
        if not self.paths.covers(int(horizon_ns[-1])):
            self.poll_paths(now_ns())  # the paths are read after each solve; before the first, one may be waiting
        if not self.paths.covers(int(horizon_ns[-1])):
            self.node.report(WARN, "no target path reaches the horizon yet; not planning")
            return
        if self.last_plan is None:
            self.base_ns, self.history = stamp, [q.copy(), q.copy(), q.copy()]
        t = (stamp - self.base_ns) * 1e-9
        q_d_now = self.last_plan(t) if self.last_plan is not None else q.copy()
        self.history = self.history[1:] + [q_d_now]
        p, R, v = self.horizon_targets(stamp)
        inputs = PlanInput(q, np.array(self.history), p, R, v, self.period)
        marks["assembled"] = now_ns()
        res = self.planner.plan(inputs, self.warm)
        marks["solved"] = now_ns()
        self.solves += 1
        self.grid.advance(stamp)
        usable = (res.success or res.best_effort) and bool(np.all(np.isfinite(res.q_traj)))
        latency_ms = float("nan")
        if usable:
            times = self.period * np.arange(self.horizon + 1)
            values = np.vstack([q_d_now[None], res.q_traj])
            data = self.plan_encoder.encode(stamp, times, values)
            marks["encoded"] = now_ns()
            write_cdr(self.plan_writer, data)
            marks["published"] = now_ns()
            latency_ms = (marks["published"] - stamp) * 1e-6
            self.last_plan, self.warm = Plan(t + times, values), res
        else:
            self.failed += 1
        self._diagnose(res, usable, stamp, q, latency_ms, marks)

    def _diagnose(
        self, res: PlannerResult, usable: bool, stamp: int, q: np.ndarray, latency_ms: float, marks: dict[str, int]
    ) -> None:
        distance = np.asarray(self.distances(q)).reshape(-1)
        values: dict[str, object] = {
            "solve_ms": 1e3 * res.wall_time,
            "status": res.status,
            "failed_solves": self.failed,
            "min_distance_m": float(distance.min()) if distance.size else float("nan"),
            "latency_ms": latency_ms,  # NaN when no plan was published: status() leaves it out
            "best_effort": bool(res.best_effort),
            "deadline_cut": bool(res.deadline_cut),
            "stamp_ns": stamp,
            # each stage's end, in ms after the sample's stamp: the latency's breakdown
            **{f"{stage}_ms": (t - stamp) * 1e-6 for stage, t in marks.items()},
        }
        if not usable:
            level, message = ERROR, f"solve failed, no plan published: {res.status}"
        elif res.best_effort:
            level, message = WARN, f"best-effort plan (targets out of reach): {res.status}"
        else:
            level, message = OK, res.status
        self.node.publish([status(level, self.node.status_name, message, values)])


def run_planner(opts: PlannerOptions) -> int:
    """Run the planner node until it is stopped; returns the number of solves.

    Raises:
        InputError, SpecError: An unknown scenario or a bad option.
    """
    from cyclonedds.util import duration

    node = Node("planner", opts.domain, wait_start=opts.wait_start, quiet=opts.quiet)
    planner = _Planner(opts, node)
    node.ready()
    while not node.stop.is_set():
        planner.waitset.wait(duration(milliseconds=50))
        marks: dict[str, int] = {}
        sample = planner.latest_sample(marks)
        if sample is not None and planner.grid.due(sample[0]):
            planner.update(*sample, marks)
        # After the solve: the path in hand reaches past the horizon (the trajectory node sends N + 2 periods).
        planner.poll_paths(now_ns())
        planner.prepare()
    node.close()
    return planner.solves
