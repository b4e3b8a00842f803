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
