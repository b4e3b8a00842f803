"""``lac-casadi ros sim``: the robot driver and the Cartesian impedance controller.

MuJoCo steps at the MJCF's 1 kHz, paced to the wall clock: control step i runs at the wall time
``start + i dt``. A node starved of CPU that falls more than :data:`MAX_LAG_NS` behind lets that
time pass unsimulated (a pause, reported with a WARN and counted in ros.json), so that its
stamps stay current for the other nodes. Every step runs the control loop of ``lac-casadi run``
(the compiled loop when it is built or can be built, else :class:`~lac_casadi.sim.loops.PythonLoop`,
which also runs a scenario with the bar: the impedance law with the nullspace joint impedance,
the q_d rate limit and the same metrics), with the flange targets of the received target paths
(:mod:`~lac_casadi.ros.targets`) and q_d from the received nullspace plan.
``/joint_states`` carries q, dq and the torques every ``publish_every`` steps, stamped with the
step's time.

A plan is applied from the step after it arrives, as a function of time (its knots are at its
stamp plus ``time_from_start``), like a plan of ``run --realtime``. Without a plan q_d holds
the start configuration; when the last plan has run out (a planner that died or stalls) q_d
holds where it is, with a WARN. Without target paths, or after their end, the targets hold.
A rejected message (see :mod:`~lac_casadi.ros.convert`) is reported and changes nothing.

At the end the node writes ``metrics.json`` (the keys of ``lac-casadi run``, with the
planner's solve times and failures from its diagnostics), ``log.npz`` and ``ros.json`` (the
rates, the latencies and the messages rejected).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState, WaitSet

from ..control.impedance import ImpedanceController
from ..nlp import ProblemConfig
from ..robots import load_robot
from ..sim.choice import pick_loop
from ..sim.metrics import MetricsAccumulator
from ..sim.notices import Notices
from ..sim.plan import Plan, VelocityLimits
from ..sim.scene import Scene
from ..sim.settings import RunSettings
from ..tasks.scenarios import load_scenario
from ..tasks.trajectory import load_csv
from .convert import ERROR, OK, WARN, BadMessage, LateMessage, StampGuard, joint_state_msg, newest_path, read_plan
from .dds import DIAGNOSTICS_TOPIC, JOINT_STATES_TOPIC, PLAN_TOPIC, Bus, now_ns, target_path_topic
from .loop import LiveCompiledLoop, LiveLoop, LivePythonLoop
from .messages import DiagnosticArray, JointState, JointTrajectory
from .messages import Path as PathMsg
from .node import Node
from .targets import ArmPath, TargetPaths

__all__ = ["MAX_LAG_NS", "SimOptions", "SimReport", "run_sim"]

# The planner's stage ends it reports in its diagnostics (``<stage>_ms`` after the sample's stamp).
PLANNER_STAGES = ("taken", "decoded", "assembled", "solved", "encoded", "published")
# The stages of the latency from a sample's stamp to the plan computed from it arriving here, each
# named by what it is the time of: making the sample (negative when this node computed the state
# ahead of its stamp, positive when it lags), its write and delivery until the planner has taken
# (and decoded) it, checking it, assembling the request, the solve, encoding the plan, and its
# write (until its call returns), and its delivery until this node has taken it. The sample's write is
# counted in its delivery, and ``to_sim`` may be negative: a reader on another core may take a sample
# before its writer's call returns.
LATENCY_STAGES = ("sim_sample", "to_planner", "planner_decode", "request", "solve", "encode", "write", "to_sim")
# Control steps whose targets are sampled from the paths at once [-].
TARGET_BATCH = 10
# The furthest the simulation may fall behind the wall clock before its clock skips ahead [ns].
MAX_LAG_NS = 20_000_000


@dataclass(frozen=True)
class SimOptions:
    """The sim node's settings.

    Attributes:
        scenario: The scenario (its robot, start configuration, gains, rate, horizon and bar).
        duration: Run time [s]; ``None``: as ``lac-casadi run``, the scenario's, at least the
            trajectory's and 0.5 s.
        trajectory: The trajectory CSV the trajectory node publishes (for the default duration), or ``None``.
        out: Where metrics.json, log.npz and ros.json go; ``None``: nowhere.
        publish_every: Control steps between two ``/joint_states`` [-] (2: 500 Hz).
        max_plan_age_s: A plan older than this on arrival is rejected as stale [s].
        domain: The DDS domain (``None``: ``$ROS_DOMAIN_ID`` or 0).
        wait_start: Take the start time from stdin (``lac-casadi ros launch``).
        quiet: No diagnostics on stderr.
        compiled: Step with the compiled loop when it is built or can be built (else the Python loop).
    """

    scenario: str = "collision"
    duration: float | None = None
    trajectory: str | None = None
    out: str | None = None
    publish_every: int = 2
    max_plan_age_s: float = 0.1
    domain: int | None = None
    wait_start: bool = False
    quiet: bool = False
    compiled: bool = True


@dataclass(frozen=True)
class SimReport:
    """What the sim node did.

    Attributes:
        metrics: metrics.json's ``metrics``.
        ros: ros.json: rates, latencies and counts.
    """

    metrics: dict[str, float | int]
    ros: dict[str, Any]


def slip_quantum(lag_ns: int, period_ns: int) -> int:
    """``lag_ns`` rounded up to a whole number of ``period_ns`` (> 0) [ns]: the time a paused sim skips.

    The sample stamps are the start plus whole publication periods; skipping a whole number of
    them keeps every later stamp on that grid, so the planner's fixed update grid
    (:class:`~lac_casadi.ros.planner_node.UpdateGrid`) still has a sample at each of its times.
    """
    return -(-int(lag_ns) // int(period_ns)) * int(period_ns)


def _finite_or_null(value: Any) -> Any:
    """``value`` with every float that is not finite, in nested dicts and lists, replaced by ``None``."""
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_null(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def _percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"median": float("nan"), "p99": float("nan"), "count": 0}
    return {"median": float(np.median(values)), "p99": float(np.percentile(values, 99)), "count": len(values)}


class _Sim:
    """The node's state: the scene, the loop, the plan and the received targets."""

    def __init__(self, opts: SimOptions, node: Node) -> None:
        self.opts, self.node = opts, node
        robot = self.robot = load_robot(None)
        sc = self.scenario = load_scenario(opts.scenario, robot=robot)
        self.names = list(robot.joint_names)
        self.scene = Scene(robot, sc.q_init, sc.bar)
        self.dt = self.scene.dt
        self.dt_ns = int(round(self.dt * 1e9))
        path = load_csv(opts.trajectory) if opts.trajectory else sc.trajectory
        self.steps = int(round((opts.duration or max(sc.duration, path.duration + 0.5)) / self.dt))
        self.metrics = MetricsAccumulator(len(robot.arms))
        ctrl = ImpedanceController(robot, sc.gains)
        # Until the first path arrives, the targets hold the start pose.
        self.hold_p, self.hold_R = ctrl.flange_poses(sc.q_init)
        duration, rate, n = self.steps * self.dt, sc.lac_rate, sc.horizon
        settings = RunSettings(duration=duration, mode="horizon", lac_rate=rate, horizon=n, build_generated=True)
        fraction = ProblemConfig().velocity_fraction  # the planner's, so the rate limit matches `run`
        self.limits = VelocityLimits(np.asarray(robot.velocity_limit, dtype=float), fraction, self.dt)
        notices = Notices()
        python_only = "the bar" if self.scene.holds_bar else None
        folder = pick_loop(robot, settings, sc.gains.projector, python_only, notices) if opts.compiled else None
        for text in notices.texts:
            node.report(OK, text)
        common = (robot, self.scene, ctrl, settings, sc.q_init, self.limits.q_d_step, self.metrics, self.steps)
        self.loop: LiveLoop = LiveCompiledLoop(folder, *common) if folder is not None else LivePythonLoop(*common)
        # Until the first paths arrive every step holds the start pose; then the rows are sampled from
        # the paths in batches, again from the current step whenever a path arrives or the clock slips.
        n_rows, n_arms = self.steps + 1, len(robot.arms)
        hold = (np.broadcast_to(self.hold_p, (n_rows, n_arms, 3)), np.broadcast_to(self.hold_R, (n_rows, n_arms, 3, 3)))
        self.loop.set_targets(0, *hold, np.zeros((n_rows, n_arms, 6)), np.zeros((n_rows, n_arms, 6)))
        self.rows_until = 0  # the rows before this step are sampled from the paths in hand
        self.plan = Plan([0.0], [sc.q_init])
        self.plan_end_s: float | None = None  # when the plan in effect runs out [s of the run]
        self.paths = TargetPaths([a.name for a in robot.arms])
        self.min_poses = sc.horizon + 1
        self.plan_guard = StampGuard("nullspace_plan", opts.max_plan_age_s)
        self.path_guards = {a: StampGuard(f"{a} target_path", 0.5) for a in self.paths.arms}
        bus: Bus = node.bus
        self.js_writer = bus.writer(JOINT_STATES_TOPIC, JointState)
        self.plan_reader = bus.reader(PLAN_TOPIC, JointTrajectory)
        self.path_readers = {a: bus.reader(target_path_topic(a), PathMsg) for a in self.paths.arms}
        self.diag_reader = bus.reader(DIAGNOSTICS_TOPIC, DiagnosticArray, depth=100)
        self.latency_ms: list[float] = []
        self.planner_latency_ms: list[float] = []
        # For the latency's breakdown, by sample stamp [ns]: when this node was about to write the sample, when the
        # plan computed from it arrived, and the planner's stage ends [ms after the stamp].
        self.written_ns: dict[int, int] = {}
        self.arrived_ns: dict[int, int] = {}
        self.planner_marks: dict[int, dict[str, float]] = {}
        self.plans_applied = self.plans_rejected = self.paths_rejected = self.holds = self.late_steps = 0
        self.published = self.solved_ahead = self.ahead_unused = 0
        self.held = False
        self.slip_ns, self.slips = 0, 0
        self.waitset = WaitSet(bus.participant)
        for reader in (self.plan_reader, *self.path_readers.values(), self.diag_reader):
            self.waitset.attach(ReadCondition(reader, SampleState.Any | ViewState.Any | InstanceState.Any))

    def clock_ns(self, i: int) -> int:
        """The wall time of control step i [ns since the epoch]: the start, plus the time slipped."""
        return self.node.start_ns + self.slip_ns + i * self.dt_ns

    def slip(self, lag_ns: int, t_s: float) -> None:
        """The node fell ``lag_ns`` behind the wall clock at step time ``t_s`` [s]: its clock moves on by
        that much, rounded up to whole ``/joint_states`` periods (:func:`slip_quantum`), so that the
        sample stamps stay on the grid they started on, and with them the planner's updates."""
        self.slip_ns += slip_quantum(lag_ns, max(1, self.opts.publish_every) * self.dt_ns)
        self.slips += 1
        self.rows_until = 0
        self.node.report(
            WARN,
            f"at t = {t_s:.3f} s the simulation fell {lag_ns / 1e6:.1f} ms behind the wall clock (CPU starved); "
            "it paused",
        )

    # ---- receiving --------------------------------------------------------------------------
    def wait_until(self, t_ns: int, t_s: float) -> None:
        """Until the wall clock reaches ``t_ns``, take each message as it arrives (step time ``t_s`` [s])."""
        while True:
            left = t_ns - now_ns()
            if left <= 0 or self.node.stop.is_set():
                return
            if self.waitset.wait(left):
                self.poll(t_s)

    def poll(self, t_s: float) -> None:
        """Take every message waiting: plans, paths and the planner's diagnostics."""
        plans = Bus.take(self.plan_reader)
        now = now_ns()  # after the take: a plan's arrival is when this node has it
        for msg in plans:
            self._plan(msg, now, t_s)
        for arm, reader in self.path_readers.items():
            # a burst of paths queued while this node was busy costs one spline, not one each
            newest = newest_path(Bus.take(reader), self.min_poses, self.path_guards[arm], now, self._path_rejected(arm))
            if newest is not None:
                self.paths.update(arm, ArmPath(*newest))
                self.rows_until = 0
        for msg in Bus.take(self.diag_reader, 200):
            self._planner_diagnostics(msg, t_s)

    def _plan(self, msg: JointTrajectory, now: int, t_s: float) -> None:
        try:
            stamp, times, values = read_plan(msg, self.names, self.robot.lower, self.robot.upper)
            self.plan_guard.check(stamp, now)
        except (BadMessage, LateMessage) as exc:
            self.plans_rejected += 1
            self.metrics.add_failure(t_s, f"plan rejected: {exc}")
            self.node.report(ERROR if isinstance(exc, BadMessage) else WARN, f"nullspace_plan rejected: {exc}")
            return
        t0 = (stamp - self.clock_ns(0)) * 1e-9
        plan = Plan(t0 + times, values)
        ratio = self.limits.speed_ratio(plan)
        if ratio is not None:
            self.metrics.velocity_ratio_max = max(self.metrics.velocity_ratio_max, ratio)
        self.plan, self.plan_end_s, self.held = plan, t0 + float(times[-1]), False
        self.plans_applied += 1
        self.latency_ms.append((now - stamp) * 1e-6)
        self.arrived_ns[stamp] = now

    def _path_rejected(self, arm: str) -> Callable[[Exception], None]:
        """What is done with a refused path of ``arm``: counted and reported."""

        def reject(exc: Exception) -> None:
            self.paths_rejected += 1
            self.node.report(ERROR if isinstance(exc, BadMessage) else WARN, f"{arm} target_path rejected: {exc}")

        return reject

    def _planner_diagnostics(self, msg: DiagnosticArray, t_s: float) -> None:
        """The planner's solve times, failures and latencies, into the run's metrics (a status whose
        values do not read as the planner writes them is reported and left out)."""
        for st in msg.status:
            if st.name != "lac/planner":
                continue
            try:
                self._planner_status(st, t_s)
            except (ValueError, TypeError, KeyError) as exc:
                self.node.report(WARN, f"diagnostics of lac/planner unreadable, left out of the metrics: {exc}")

    def _planner_status(self, st: Any, t_s: float) -> None:
        """One DiagnosticStatus of the planner. ValueError where a value it uses is not a number, or
        the solve time is not finite; a latency that is not finite is left out."""
        values = {kv.key: kv.value for kv in st.values}
        numbers = {k: float(values[k]) for k in ("solve_ms", "latency_ms", "stamp_ns") if k in values}
        marks = {k[:-3]: float(v) for k, v in values.items() if k[:-3] in PLANNER_STAGES}
        if "solve_ms" in numbers:
            if not np.isfinite(numbers["solve_ms"]):
                raise ValueError(f"solve_ms = {values['solve_ms']!r}")
            self.metrics.add_solve(numbers["solve_ms"] / 1e3)
            self.metrics.best_effort_solves += values.get("best_effort") == "True"
            self.metrics.deadline_cut_solves += values.get("deadline_cut") == "True"
            self.solved_ahead += values.get("solved_ahead") == "True"
            self.ahead_unused += values.get("ahead_unused") == "True"
            if st.level == ERROR:
                self.metrics.add_failure(t_s, st.message)
        if np.isfinite(numbers.get("latency_ms", np.nan)):
            self.planner_latency_ms.append(numbers["latency_ms"])
            if "stamp_ns" in values and len(marks) == len(PLANNER_STAGES) and np.all(np.isfinite(list(marks.values()))):
                self.planner_marks[int(values["stamp_ns"])] = marks

    # ---- stepping ---------------------------------------------------------------------------
    def targets_at(self, i: int) -> None:
        """Row i of the targets: the received paths at step i's time (sampled ahead), or the pose held."""
        if i < self.rows_until or not self.paths.complete:
            return
        end = min(i + TARGET_BATCH, self.steps + 1)
        times = self.node.start_ns + self.slip_ns + np.arange(i, end, dtype=np.int64) * self.dt_ns
        self.loop.set_targets(i, *self.paths.sample_many(times))
        self.rows_until = end

    def step(self, i: int) -> str | None:
        """Control step i; ``None``, or why the run stopped."""
        t = i * self.dt
        if self.plan_end_s is not None and t > self.plan_end_s and not self.held:
            # The planner is silent: keep q_d where the last plan left it.
            self.plan, self.held = Plan([t], [self.plan(t)]), True
            self.holds += 1
            msg = f"no new nullspace_plan since the last ran out at t = {self.plan_end_s:.3f} s; holding q_d"
            self.node.report(WARN, msg)
        self.targets_at(i)
        return self.loop.run(i, i + 1, self.plan)

    def publish(self, i: int) -> None:
        """``/joint_states`` of the state after step i - 1 (the state at step i); none, with an ERROR, when
        that state is not finite (the loop stops on it at its next step)."""
        q, dq = self.scene.state()
        tau = self.scene.d.ctrl[self.scene.act]
        if not (np.isfinite(q).all() and np.isfinite(dq).all() and np.isfinite(tau).all()):
            self.node.report(ERROR, f"the simulated state at t = {i * self.dt:.3f} s is not finite; not published")
            return
        stamp = self.clock_ns(i)
        msg = joint_state_msg(self.names, stamp, q, dq, tau)
        self.written_ns[stamp] = now_ns()  # ready to write
        self.js_writer.write(msg)
        self.published += 1

    def breakdown(self) -> dict[str, dict[str, float]]:
        """The latency by stage [ms]: median, p99 and count of each stage's duration, over the plans applied."""
        stages: dict[str, list[float]] = {name: [] for name in LATENCY_STAGES}
        for stamp, arrived in self.arrived_ns.items():
            marks = self.planner_marks.get(stamp)
            if marks is None or stamp not in self.written_ns:
                continue
            ends = [(self.written_ns[stamp] - stamp) * 1e-6] + [marks[m] for m in PLANNER_STAGES]
            ends += [(arrived - stamp) * 1e-6]
            for name, start, end in zip(LATENCY_STAGES, [0.0] + ends[:-1], ends, strict=True):
                stages[name].append(end - start)
        return {name: _percentiles(values) for name, values in stages.items()}

    def off_grid(self) -> int:
        """How many applied plans were computed from a sample off the grid of the first one's stamp."""
        period_ns = int(round(1e9 / self.scenario.lac_rate))
        stamps = sorted(self.arrived_ns)
        return sum(1 for s in stamps if (s - stamps[0]) % period_ns) if stamps else 0

    def ros_figures(self, wall: float) -> dict[str, Any]:
        """ros.json: the rates [Hz], the latencies [ms] and the counts."""
        sim_lat, planner_lat = _percentiles(self.latency_ms), _percentiles(self.planner_latency_ms)
        written = [(t, self.written_ns.get(stamp)) for stamp, t in self.arrived_ns.items()]
        from_write = _percentiles([(t - w) * 1e-6 for t, w in written if w is not None])
        # the sample's write to the planner's publication of the plan computed from it: the issue's
        # end-to-end latency, sample to plan, across processes (one clock: the same machine)
        computed = _percentiles(
            [
                marks[PLANNER_STAGES[-1]] - (self.written_ns[stamp] - stamp) * 1e-6
                for stamp, marks in self.planner_marks.items()
                if stamp in self.written_ns
            ]
        )
        return {
            "latency_sample_to_plan_ms_median": computed["median"],
            "latency_sample_to_plan_ms_p99": computed["p99"],
            "joint_states_rate_hz": self.published / wall if wall > 0 else 0.0,
            "plan_rate_hz": self.plans_applied / wall if wall > 0 else 0.0,
            # a /joint_states sample's stamp to the plan computed from it, in effect in this node
            "latency_in_sim_ms_median": sim_lat["median"],
            "latency_in_sim_ms_p99": sim_lat["p99"],
            # the same sample to the plan's publication by the planner
            "latency_planner_ms_median": planner_lat["median"],
            "latency_planner_ms_p99": planner_lat["p99"],
            # from this node's write of the sample (not its stamp) to the plan's arrival here
            "latency_from_write_ms_median": from_write["median"],
            "latency_from_write_ms_p99": from_write["p99"],
            "latency_breakdown_ms": self.breakdown(),
            "plans_applied": self.plans_applied,
            # plans computed from a sample off the planner's update grid (the first plan's stamp plus whole
            # periods): each one a sample taken after the one due (planner_node.UpdateGrid)
            "plans_off_grid": self.off_grid(),
            "plans_rejected": self.plans_rejected,
            # plans the planner solved before their sample came (planner_node: solved ahead)
            "plans_solved_ahead": self.solved_ahead,
            # updates solved from their sample after a solve ahead with other inputs (a solve made twice)
            "solves_ahead_unused": self.ahead_unused,
            "paths_rejected": self.paths_rejected,
            "plan_holds": self.holds,
            "late_steps": self.late_steps,
            "clock_slips": self.slips,
            "clock_slipped_ms": self.slip_ns / 1e6,
            "warnings": self.node.counts[WARN],
            "errors": self.node.counts[ERROR],
        }

    def write(self, out: Path, record_log: dict[str, np.ndarray], metrics: dict, extra: dict, ros: dict) -> None:
        """metrics.json (the keys of ``lac-casadi run``'s, the scenario's extra figures beside them),
        log.npz and ros.json; a figure that is not finite (no plan arrived, say) is written as null."""
        out.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(out / "log.npz", **record_log)
        body = {"scenario": self.scenario.name, "mode": "horizon", "loop": self.loop.name, "metrics": metrics, **extra}
        for name, content in (("metrics.json", body), ("ros.json", ros)):
            (out / name).write_text(json.dumps(_finite_or_null(content), indent=2, allow_nan=False), encoding="utf-8")


def _drive(sim: _Sim, node: Node, publish_every: int) -> str | None:
    """The paced control steps; ``None``, or why the run stopped early."""
    sim.publish(0)
    for i in range(sim.steps):
        if node.stop.is_set():
            return f"stopped at t = {i * sim.dt:.3f} s"
        sim.wait_until(sim.clock_ns(i), i * sim.dt)
        lag_ns = now_ns() - sim.clock_ns(i)
        if lag_ns > sim.dt_ns:
            sim.late_steps += 1
            if lag_ns > MAX_LAG_NS:
                # Starved of CPU: the simulated world pauses rather than fall behind the stamps
                # every other node works with.
                sim.slip(lag_ns, i * sim.dt)
        sim.poll(i * sim.dt)
        stopped = sim.step(i)
        if stopped is not None:
            return stopped
        if (i + 1) % publish_every == 0:
            sim.publish(i + 1)
    return None


def run_sim(opts: SimOptions) -> SimReport:
    """Run the sim node until its duration has passed (or it is stopped); write its outputs.

    Raises:
        InputError, SpecError: An unknown scenario or a bad option.
    """
    node = Node("sim", opts.domain, wait_start=opts.wait_start, quiet=opts.quiet)
    sim = _Sim(opts, node)
    node.ready()
    node.sleep_until(node.start_ns)
    wall0 = time.perf_counter()
    stopped = _drive(sim, node, max(1, opts.publish_every)) if not node.stop.is_set() else "stopped before start"
    wall = time.perf_counter() - wall0
    record = sim.loop.finish()
    metrics = sim.metrics.metrics(sim.dt, wall)
    ros = {**sim.ros_figures(wall), "stopped_early": stopped or ""}
    if opts.out is not None:
        log = {**record.log, **{f"sample_{k}": v for k, v in record.samples.items()}}
        log["solve_ms"] = np.array(sim.metrics.solve_ms)
        extra = {}
        if record.bar_force is not None:  # as lac-casadi run writes them
            log["bar_force"] = record.bar_force
            extra["bar_internal_force_max_n"] = record.bar_force_max
        sim.write(Path(opts.out), log, metrics, extra, ros)
    node.close()
    return SimReport(metrics, ros)
