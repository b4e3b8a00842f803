"""``lac-casadi ros planner``: the look-ahead optimiser, streaming the nullspace plan.

Each time a ``/joint_states`` sample arrives whose stamp has reached the next update (one
every ``1 / lac_rate`` seconds of stamps), the node plans that update with the scenario's
generated solver (the kind of the run mode ``horizon``, :func:`~lac_casadi.sim.choice.pick_solver`;
built on first use): the look-ahead NLP of that sample and the target paths at the N horizon
steps after its stamp, solved from the sample or solved ahead with the same inputs (below), and
publishes

* ``/lac/nullspace_plan``: N + 1 points, the q_d it started from at the sample's stamp
  (``time_from_start`` 0) and the N planned knots, one update period apart, with each
  segment's velocity; the header stamp is the sample's, so a receiver knows what it is for;
* ``/lac/diagnostics``: the solve time, status, failed solves so far, the smallest capsule
  distance at the measured q, the time from the sample's stamp to the publication, and whether
  the plan was solved ahead.

A failed solve (or a non-finite plan) publishes no plan, only an ERROR diagnostic: the
receiver keeps its last plan. Bad samples and paths are reported and skipped. Valid samples
taken after the one planned from wait (while fresh) for the updates after it, so a planner that
wakes late makes each update from its due sample (:meth:`UpdateGrid.pick`); the first update
waits up to :data:`FIRST_PATHS_WAIT` of a period for the first paths.

**Solved ahead.** The NLP of an update depends on its sample only through the sample's stamp:
the q_d history, the q_d the plan starts from and the targets are all read at that stamp, and
the measured q is only the initial guess of a cold start, which a warm-started update does not
use. So once an update is made, the node solves the next one, due at the next grid time, with
the paths in hand (``solve_ahead``, the default; :class:`_Ahead`), once they reach
:data:`AHEAD_PATH_MARGIN` periods past its horizon. When that update's sample comes, its inputs
are assembled as always and compared with the ones solved ahead, bit for bit (the same stamp,
history, target poses and warm start; the NLP does not read the target twists). If they are the
same, the plan solved ahead is published at once: it is the plan a solve then would return, as
the solve ahead was the solver's next solve after the update before, as that one would have
been (with a solve deadline, one of the plans it could return: where a solve is cut depends on
the wall time). Otherwise (a sample off the grid, a path that moved the targets after the solve
ahead) the update is solved from the sample; so is an update the planner is late for
(:data:`AHEAD_LEAD`). That solve follows the unused one on the solver, whose carried state
(gn's corrections and active set, each moved a step per solve) then starts a step off: its plan
meets the same tolerance and may differ, within it, from the plan of a planner that did not
solve ahead. After :data:`AHEAD_GIVE_UP` unused solves ahead in a row (targets that change
after every solve ahead) the node solves on each sample for :data:`AHEAD_PAUSE` updates, with a
WARN; ``solve_ahead=False`` (``--no-solve-ahead``) always does. ``solve_ms`` is the solve's time
wherever it ran; ``solved_ahead`` and ``ahead_unused`` say which.
"""

from __future__ import annotations

import time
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

__all__ = [
    "AHEAD_GIVE_UP",
    "AHEAD_LEAD",
    "AHEAD_PATH_MARGIN",
    "AHEAD_PAUSE",
    "CATCH_UP",
    "PlannerOptions",
    "UpdateGrid",
    "run_planner",
]

# An update is solved ahead only if there is this share of an update period left before its stamp;
# later (the planner behind, after a long solve), its sample is waited for (the sim writes each
# sample 0.8-0.9 ms before its stamp; a solve ahead then would only make the planner later still).
AHEAD_LEAD = 0.1
# After this many updates in a row whose solve ahead went unused, the planner solves on each sample
# for the next AHEAD_PAUSE updates, then tries again (with a WARN each time it stops): targets that
# change between updates, or an update grid that falls between the poses of paths whose
# interpolation differs in its last bits, would otherwise have every update solved twice.
AHEAD_GIVE_UP = 10
AHEAD_PAUSE = 100
# A solve ahead waits for paths that reach this many periods past its horizon: then the segments and
# the five-pose slope stencils its targets are sampled from are interior, the same in the next path
# (ArmPath's arithmetic is the same wherever a path starts), and an update grid between the paths'
# poses still finds its targets unchanged. The trajectory node sends N + 4 periods.
AHEAD_PATH_MARGIN = 2
# The first sample can come before the first paths (the sim writes it just before the run's time 0,
# the trajectory node its first paths at time 0): the first update waits up to this share of a period
# for them, so that the update grid starts at the first sample, as the updates of `run` start at t = 0
# (a grid a period later takes another nullspace path: flange errors 10 % off `run`'s were measured).
FIRST_PATHS_WAIT = 1.0


# A planner that wakes late catches up on the updates due at most this many periods before its newest
# sample (the /joint_states reader keeps the last 10 samples: 20 ms at 500 Hz); further behind, it skips
# to the recent ones (UpdateGrid.pick).
CATCH_UP = 2


class UpdateGrid:
    """When the planner's updates are due: on a fixed grid of sample stamps, one period apart.

    The first update is due at the first sample; update k at ``first + k period``. A sample
    within a twentieth of a period before a grid time counts as that time's (stamps are whole
    control steps, the period a whole number of them). An update made from a later sample than
    its grid time (the due sample rejected or lost, or stale by the time the planner got to it)
    does not move the grid: the next is due at the next grid time after that sample, as
    ``run --realtime`` updates at fixed times whatever its solves take (:meth:`pick` has a planner
    that wakes late take the due samples in turn).

    Args:
        period_ns: The update period [ns] (> 0).
    """

    def __init__(self, period_ns: int) -> None:
        self.period_ns = int(period_ns)
        self.next_ns: int | None = None

    def due(self, stamp: int) -> bool:
        """Whether a sample stamped ``stamp`` [ns] is due for an update."""
        return self.next_ns is None or stamp >= self.next_ns - self.period_ns // 20

    def on_grid(self, stamp: int) -> bool:
        """Whether ``stamp`` [ns] is within a twentieth of a period of a grid time: the due one or a later one."""
        if self.next_ns is None:
            return False
        tol = self.period_ns // 20
        return stamp >= self.next_ns - tol and (stamp - self.next_ns + tol) % self.period_ns <= 2 * tol

    def pick(self, stamps: list[int]) -> int | None:
        """Which of the samples waiting (their stamps, oldest first) to plan from next: the oldest on
        the grid (:meth:`on_grid`) at most :data:`CATCH_UP` periods before the newest, else the
        newest; ``None`` for none. A planner that wakes late, with the due sample and later ones
        waiting, plans from the due one and then from each later one on the grid in turn, as
        ``run --realtime`` makes every update whatever its solves take; one further behind skips
        to the recent grid times, so that its plans do not stay behind."""
        if not stamps:
            return None
        recent = stamps[-1] - CATCH_UP * self.period_ns
        on = [i for i, s in enumerate(stamps) if self.on_grid(s) and s >= recent]
        return on[0] if on else len(stamps) - 1

    def skipped(self, stamp: int) -> int:
        """How many grid times an update from the sample stamped ``stamp`` passes over without an update."""
        if self.next_ns is None:
            return 0
        return max((stamp + self.period_ns // 20 - self.next_ns) // self.period_ns, 0)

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
        max_sample_age_s: A joint state older than this when taken, or when it is to be planned from
            after waiting (:meth:`_Planner.next_sample`), is skipped as stale [s].
        domain: The DDS domain (``None``: ``$ROS_DOMAIN_ID`` or 0).
        wait_start: Say ``ready`` and take the stop from stdin (``lac-casadi ros launch``).
        quiet: No diagnostics on stderr.
        deadline_ms: The solve deadline [ms] (:attr:`~lac_casadi.sim.RunSettings.deadline_ms`): a
            solve that would run longer publishes its last accepted iterate; ``None``: none.
        solve_ahead: Solve each update before its sample comes, with the inputs it will have (see
            the module's description); ``False``: solve each update once its sample is in.
    """

    scenario: str = "collision"
    max_sample_age_s: float = 0.05
    domain: int | None = None
    wait_start: bool = False
    quiet: bool = False
    deadline_ms: float | None = None
    solve_ahead: bool = True


@dataclass(frozen=True)
class _Ahead:
    """An update solved before its sample came (see the module's description).

    Attributes:
        stamp: The grid time it was solved for [ns].
        history: (3, nq) the q_d history it planned from [rad].
        targets: The target poses (p, R) at its N horizon steps (the NLP does not read the twists).
        warm: The result it was warm-started from.
        result: Its result.
    """

    stamp: int
    history: np.ndarray
    targets: tuple[np.ndarray, np.ndarray]
    warm: PlannerResult
    result: PlannerResult

    def matches(
        self, stamp: int, history: np.ndarray, targets: tuple[np.ndarray, ...], warm: PlannerResult | None
    ) -> bool:
        """Whether an update with these inputs (``targets``: p, R, ...) is this one: then its solve, the
        next on the solver, would return :attr:`result`."""
        return (
            stamp == self.stamp
            and warm is self.warm
            and np.array_equal(history, self.history)
            and all(np.array_equal(a, b) for a, b in zip(targets[:2], self.targets, strict=True))
        )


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
        self.history = np.zeros((3, len(self.names)))  # the q_d of the last three updates
        self.solve_ahead = opts.solve_ahead
        self.ahead: _Ahead | None = None
        self.waiting: list[tuple[int, np.ndarray]] = []  # valid samples taken, not yet planned from or passed
        self.failed = 0
        self.solves = 0
        self.solved_ahead = 0  # updates whose plan was solved ahead
        self.ahead_unused = 0  # solves ahead whose update's inputs turned out other
        self.unused_in_a_row = 0
        self.ahead_paused_until = 0  # no solve ahead before this many updates (AHEAD_GIVE_UP)

    def poll_paths(self, now: int) -> None:
        for arm, reader in self.path_readers.items():

            def reject(exc: Exception, arm: str = arm) -> None:
                level = ERROR if isinstance(exc, BadMessage) else WARN
                self.node.report(level, f"{arm} target_path rejected: {exc}")

            newest = newest_path(Bus.take(reader), self.horizon + 1, self.path_guards[arm], now, reject)
            if newest is not None:
                self.paths.update(arm, ArmPath(*newest))

    def next_sample(self, marks: dict[str, int]) -> tuple[int, np.ndarray] | None:
        """The valid joint state to plan from next (:meth:`UpdateGrid.pick`: the oldest on the update grid,
        else the newest), or ``None``; each new one is checked (and a bad one reported). The samples after
        the one returned wait for the next call (:attr:`waiting`), and are dropped there once older than
        ``max_sample_age_s``."""
        msgs = Bus.take(self.js_reader)
        now = marks["taken"] = now_ns()
        valid = [w for w in self.waiting if now - w[0] <= self.js_guard.max_age_ns]
        for msg in msgs:
            try:
                stamp, q, _ = read_joint_state(msg, self.names)
                self.js_guard.check(stamp, now)
            except (BadMessage, LateMessage) as exc:
                self.node.report(ERROR if isinstance(exc, BadMessage) else WARN, f"joint_states rejected: {exc}")
                continue
            valid.append((stamp, q))
        marks["decoded"] = now_ns()
        pick = self.grid.pick([s for s, _ in valid])
        self.waiting = [] if pick is None else valid[pick + 1 :]
        return None if pick is None else valid[pick]

    def horizon_targets(self, stamp: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The targets at the N horizon steps after ``stamp``: the ones prepared ahead if they are for it."""
        if self.prepared is not None and self.prepared[:2] == (stamp, self.paths.version):
            return self.prepared[2]
        p, R, v, _ = self.paths.sample_many(stamp + self.period_ns * np.arange(1, self.horizon + 1))
        return p, R, v

    def prepare(self) -> None:
        """Sample the targets of the next update ahead (its sample is expected at the stamp it is due),
        and with ``solve_ahead`` solve that update, once: if a path moves its targets after that, its
        sample finds them changed and is solved from (a second solve ahead would not be the solver's
        next solve after the update before, which is what makes the plan solved ahead the sample's)."""
        stamp = self.grid.next_ns
        if stamp is None or not self.paths.covers(stamp + self.period_ns * self.horizon):
            return
        if self.prepared is None or self.prepared[:2] != (stamp, self.paths.version):
            self.prepared = (stamp, self.paths.version, self.horizon_targets(stamp))
        if not self.solve_ahead or self.warm is None or self.solves < self.ahead_paused_until:
            return  # a cold start plans from the measured q: it waits for the sample
        if now_ns() > stamp - int(AHEAD_LEAD * self.period_ns):
            return  # the planner is late: the sample is (nearly) here, and may not be the one due
        if self.ahead is not None and self.ahead.stamp == stamp:
            return
        if not self.paths.covers(stamp + self.period_ns * (self.horizon + AHEAD_PATH_MARGIN)):
            return  # the path to come would sample other targets near its horizon's end
        _, history = self.history_at(stamp, self.history[-1])
        targets = self.prepared[2]
        # the measured q is only a cold start's guess: with a warm start any finite q gives this plan
        res = self.planner.plan(PlanInput(self.history[-1], history, *targets, self.period), self.warm)
        self.ahead = _Ahead(stamp, history, targets[:2], self.warm, res)

    def history_at(self, stamp: int, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q_d at ``stamp``, the (3, nq) q_d history the update at ``stamp`` plans from); changes nothing.

        The first update (no plan yet) holds the measured ``q``.
        """
        if self.last_plan is None:
            return q.copy(), np.array([q, q, q])
        q_d_now = self.last_plan((stamp - self.base_ns) * 1e-9)
        return q_d_now, np.vstack([self.history[1:], q_d_now[None]])

    def update(self, stamp: int, q: np.ndarray, marks: dict[str, int]) -> None:
        """A look-ahead update from the sample ``(stamp, q)``; ``marks``: the wall times [ns] of its stages so far."""
        horizon_ns = stamp + self.period_ns * np.arange(1, self.horizon + 1)
        if not self.paths.covers(int(horizon_ns[-1])):
            self.poll_paths(now_ns())  # the paths are read after each solve; before the first, one may be waiting
        if self.last_plan is None:
            self._wait_for_paths(int(horizon_ns[-1]))
        if not self.paths.covers(int(horizon_ns[-1])):
            self.node.report(WARN, "no target path reaches the horizon yet; not planning")
            return
        q_d_now, history = self.history_at(stamp, q)
        targets = self.horizon_targets(stamp)
        marks["assembled"] = now_ns()
        ahead, self.ahead = self.ahead, None
        solved_ahead = ahead is not None and ahead.matches(stamp, history, targets, self.warm)
        if ahead is not None and solved_ahead:
            res = ahead.result
        else:
            res = self.planner.plan(PlanInput(q, history, *targets, self.period), self.warm)
        marks["solved"] = now_ns()
        if self.last_plan is None:
            self.base_ns = stamp
        t = (stamp - self.base_ns) * 1e-9
        self.history = history
        self.solves += 1
        self.solved_ahead += solved_ahead
        unused = ahead is not None and not solved_ahead
        self._count_unused(unused, solved_ahead)
        skipped = self.grid.skipped(stamp)
        if skipped:
            self.node.report(WARN, f"{skipped} updates skipped: no fresh sample for them (the planner behind)")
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
        self._diagnose(res, usable, stamp, q, latency_ms, marks, solved_ahead, unused)

    def _wait_for_paths(self, end_ns: int) -> None:
        """Read the paths until they reach ``end_ns``, for up to :data:`FIRST_PATHS_WAIT` of a period."""
        give_up = now_ns() + int(FIRST_PATHS_WAIT * self.period_ns)
        while not self.paths.covers(end_ns) and now_ns() < give_up and not self.node.stop.is_set():
            time.sleep(2e-4)
            self.poll_paths(now_ns())

    def _count_unused(self, unused: bool, used: bool) -> None:
        """Count a solve ahead that went unused; after :data:`AHEAD_GIVE_UP` in a row, pause solving ahead."""
        self.ahead_unused += unused
        self.unused_in_a_row = self.unused_in_a_row + 1 if unused else (0 if used else self.unused_in_a_row)
        if self.unused_in_a_row >= AHEAD_GIVE_UP:
            self.unused_in_a_row, self.ahead_paused_until = 0, self.solves + AHEAD_PAUSE
            self.node.report(
                WARN,
                f"the last {AHEAD_GIVE_UP} solves ahead went unused (the targets changed after them, or the updates "
                f"fall between the paths' poses): solving on each sample for the next {AHEAD_PAUSE} updates",
            )

    def _diagnose(
        self,
        res: PlannerResult,
        usable: bool,
        stamp: int,
        q: np.ndarray,
        latency_ms: float,
        marks: dict[str, int],
        solved_ahead: bool = False,
        ahead_unused: bool = False,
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
            "solved_ahead": bool(solved_ahead),  # solve_ms ran before the sample came
            "ahead_unused": bool(ahead_unused),  # a solve ahead was made for this update, with other inputs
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
        if not planner.waiting:  # samples left from the last wake: a planner catching up takes them first
            planner.waitset.wait(duration(milliseconds=50))
        marks: dict[str, int] = {}
        sample = planner.next_sample(marks)
        if sample is not None and planner.grid.due(sample[0]):
            planner.update(*sample, marks)
        # After the solve: the path in hand reaches past the horizon (the trajectory node sends N + 4 periods).
        planner.poll_paths(now_ns())
        planner.prepare()
    node.close()
    return planner.solves
