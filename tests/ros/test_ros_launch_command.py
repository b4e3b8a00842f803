"""The node command lines ``launch`` starts: what it is given reaches each node's own parser."""

from __future__ import annotations

import pytest

pytest.importorskip("cyclonedds")

from lac_casadi.cli import build_parser  # noqa: E402
from lac_casadi.ros.launch import LaunchOptions, node_command  # noqa: E402


def _parsed(node: str, opts: LaunchOptions, tmp_path):
    cmd = node_command(node, opts, tmp_path)
    assert cmd[1:3] == ["-m", "lac_casadi.cli"]
    return build_parser().parse_args(cmd[3:])


def test_the_planner_gets_the_deadline_and_the_other_nodes_do_not(tmp_path):
    opts = LaunchOptions(scenario="reach", deadline_ms=0.8)
    planner = _parsed("planner", opts, tmp_path)
    assert planner.deadline_ms == 0.8 and planner.scenario == "reach" and planner.wait_start
    for node in ("sim", "trajectory"):
        assert not hasattr(_parsed(node, opts, tmp_path), "deadline_ms")


def test_without_a_deadline_the_planner_has_none(tmp_path):
    assert _parsed("planner", LaunchOptions(scenario="collision"), tmp_path).deadline_ms is None


def test_the_planner_solves_ahead_unless_the_launch_says_not(tmp_path):
    assert not _parsed("planner", LaunchOptions(scenario="collision"), tmp_path).no_solve_ahead
    assert _parsed("planner", LaunchOptions(scenario="collision", solve_ahead=False), tmp_path).no_solve_ahead
    for node in ("sim", "trajectory"):
        assert not hasattr(_parsed(node, LaunchOptions(solve_ahead=False), tmp_path), "no_solve_ahead")


@pytest.mark.parametrize(("status", "cut", "counted"), [("Deadline_Reached", True, 1), ("Solve_Succeeded", False, 0)])
def test_a_cut_solve_reaches_the_sims_metrics_through_the_planners_diagnostics(status, cut, counted):
    """The planner's diagnostic of a solve, sent as CDR, read by the sim into metrics.json's counts."""
    from types import SimpleNamespace

    import numpy as np

    from lac_casadi.ros.convert import diagnostic_array
    from lac_casadi.ros.messages import DiagnosticArray
    from lac_casadi.ros.planner_node import _Planner
    from lac_casadi.ros.sim_node import _Sim
    from lac_casadi.sim.metrics import MetricsAccumulator

    published: list = []
    node = SimpleNamespace(status_name="lac/planner", publish=published.extend)
    planner = SimpleNamespace(distances=lambda q: np.array([0.1, 0.2]), failed=0, node=node)
    res = SimpleNamespace(
        wall_time=4e-4, status=status, best_effort=False, success=True, q_traj=np.zeros((3, 14)), deadline_cut=cut
    )
    _Planner._diagnose(planner, res, True, 7, np.zeros(14), 0.5, {}, solved_ahead=cut, ahead_unused=not cut)
    wire = DiagnosticArray.deserialize(diagnostic_array(0, published).serialize())
    sim = SimpleNamespace(
        metrics=MetricsAccumulator(2), planner_latency_ms=[], planner_marks={}, solved_ahead=0, ahead_unused=0
    )
    sim._planner_status = lambda st, t: _Sim._planner_status(sim, st, t)
    _Sim._planner_diagnostics(sim, wire, 0.0)
    metrics = sim.metrics.metrics(0.001, 1.0)
    assert metrics["deadline_cut_solves"] == counted and metrics["failed_solves"] == 0
    # the planner's solved_ahead and ahead_unused flags, counted for ros.json
    assert (sim.solved_ahead, sim.ahead_unused) == (counted, 1 - counted)
    assert sim.metrics.solve_ms == [pytest.approx(0.4)]


@pytest.mark.parametrize(
    ("values", "reason"),
    [
        ({"solve_ms": "fast", "latency_ms": "0.5"}, "could not convert string to float: 'fast'"),
        ({"solve_ms": "nan"}, "solve_ms = 'nan'"),
    ],
)
def test_unreadable_planner_diagnostics_are_reported_and_the_sim_goes_on(values, reason):
    """A DiagnosticStatus named lac/planner whose values are not numbers (another publisher, a bug): the
    sim reports it and leaves it out of the metrics; the good status beside it is still counted."""
    from types import SimpleNamespace

    from lac_casadi.ros.convert import ERROR, OK, WARN, diagnostic_array, status
    from lac_casadi.ros.messages import DiagnosticArray
    from lac_casadi.ros.sim_node import _Sim
    from lac_casadi.sim.metrics import MetricsAccumulator

    reports: list = []
    sim = SimpleNamespace(
        metrics=MetricsAccumulator(2),
        planner_latency_ms=[],
        planner_marks={},
        solved_ahead=0,
        ahead_unused=0,
        node=SimpleNamespace(report=lambda level, message: reports.append((level, message))),
    )
    sim._planner_status = lambda st, t: _Sim._planner_status(sim, st, t)
    bad = status(ERROR, "lac/planner", "solve failed", values)
    good = status(OK, "lac/planner", "Solve_Succeeded", {"solve_ms": 0.3, "latency_ms": float("nan")})
    wire = DiagnosticArray.deserialize(diagnostic_array(0, [bad, good]).serialize())
    _Sim._planner_diagnostics(sim, wire, 0.0)
    assert len(reports) == 1 and reports[0][0] == WARN and reason in reports[0][1], reports
    assert sim.metrics.solve_ms == [pytest.approx(0.3)] and sim.metrics.failures == []
    assert sim.planner_latency_ms == []  # the NaN latency was never sent (status() leaves it out)
    assert [kv.key for kv in good.values] == ["solve_ms"]


def test_a_state_that_is_not_finite_is_not_published():
    from types import SimpleNamespace

    import numpy as np

    from lac_casadi.ros.convert import ERROR
    from lac_casadi.ros.sim_node import _Sim

    reports, written = [], []
    q = np.zeros(14)
    q[5] = np.nan
    scene = SimpleNamespace(state=lambda: (q, np.zeros(14)), d=SimpleNamespace(ctrl=np.zeros(14)), act=np.arange(14))
    sim = SimpleNamespace(
        scene=scene,
        dt=0.001,
        node=SimpleNamespace(report=lambda level, message: reports.append((level, message))),
        js_writer=SimpleNamespace(write=written.append),
        published=0,
    )
    _Sim.publish(sim, 7)
    assert written == [] and sim.published == 0
    assert reports == [(ERROR, "the simulated state at t = 0.007 s is not finite; not published")]


def test_a_node_that_does_not_stop_is_terminated_then_killed_and_named(monkeypatch):
    import subprocess
    import sys

    from lac_casadi.ros import launch as launch_module

    monkeypatch.setattr(launch_module, "STOP_WAIT_S", 0.5)
    stubborn = (
        "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('up', flush=True); time.sleep(60)"
    )
    procs = {
        "planner": subprocess.Popen([sys.executable, "-c", "input()"], stdin=subprocess.PIPE, text=True),
        "trajectory": subprocess.Popen(
            [sys.executable, "-c", stubborn], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        ),
    }
    assert procs["trajectory"].stdout.readline().strip() == "up"  # its SIGTERM is ignored from here on
    problems = launch_module._stop(procs, list(procs))
    assert problems == [
        "trajectory did not exit within 0.5 s of being asked to stop; terminated",
        "trajectory did not exit within 0.5 s of being asked to stop; killed",
    ]
    assert procs["planner"].returncode == 0 and procs["trajectory"].returncode == -9
