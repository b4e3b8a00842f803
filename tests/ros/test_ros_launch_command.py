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
    _Planner._diagnose(planner, res, True, 7, np.zeros(14), 0.5, {})
    wire = DiagnosticArray.deserialize(diagnostic_array(0, published).serialize())
    sim = SimpleNamespace(metrics=MetricsAccumulator(2), planner_latency_ms=[], planner_marks={})
    _Sim._planner_diagnostics(sim, wire, 0.0)
    metrics = sim.metrics.metrics(0.001, 1.0)
    assert metrics["deadline_cut_solves"] == counted and metrics["failed_solves"] == 0
    assert sim.metrics.solve_ms == [pytest.approx(0.4)]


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
