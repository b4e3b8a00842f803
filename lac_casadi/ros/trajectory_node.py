"""``lac-casadi ros trajectory``: the flange targets, as one ``nav_msgs/Path`` per arm.

At ``rate`` Hz it publishes, on ``/lac/<arm>/target_path``, the arm's flange poses (world frame)
at the run times from one horizon step before now to ``horizon + 4`` steps after it, one update
period apart, each pose stamped with its time: the poses the planner's horizon and the
controller's interpolation need, and two more for the planner's solve ahead
(:data:`~lac_casadi.ros.planner_node.AHEAD_PATH_MARGIN`). The poses come from the scenario's trajectory or a
trajectory CSV; before the run's time 0 and after the trajectory's end they hold its ends.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..robots import load_robot
from ..tasks.scenarios import load_scenario
from ..tasks.trajectory import load_csv
from .convert import path_msg, quats_of
from .dds import now_ns, target_path_topic
from .messages import Path as PathMsg
from .node import Node

__all__ = ["TrajectoryOptions", "run_trajectory"]


@dataclass(frozen=True)
class TrajectoryOptions:
    """The trajectory node's settings.

    Attributes:
        scenario: The scenario (its trajectory, update rate and horizon).
        trajectory: A trajectory CSV instead of the scenario's, or ``None``.
        rate: Paths per second [Hz]; ``None``: the scenario's update rate.
        domain: The DDS domain (``None``: ``$ROS_DOMAIN_ID`` or 0).
        wait_start: Say ``ready`` and take the start time and stop from stdin.
        quiet: No diagnostics on stderr.
    """

    scenario: str = "collision"
    trajectory: str | None = None
    rate: float | None = None
    domain: int | None = None
    wait_start: bool = False
    quiet: bool = False


def run_trajectory(opts: TrajectoryOptions) -> int:
    """Publish the target paths until stopped; returns the number of paths published per arm.

    Raises:
        InputError, SpecError: An unknown scenario, a bad CSV or option.
    """
    robot = load_robot(None)
    sc = load_scenario(opts.scenario, robot=robot)
    source = load_csv(opts.trajectory) if opts.trajectory else sc.trajectory
    arms = [a.name for a in robot.arms]
    step_s = 1.0 / sc.lac_rate
    step_ns = int(round(step_s * 1e9))
    period_ns = int(round(1e9 / (opts.rate or sc.lac_rate)))
    node = Node("trajectory", opts.domain, wait_start=opts.wait_start, quiet=opts.quiet)
    writers = {a: node.bus.writer(target_path_topic(a), PathMsg) for a in arms}
    node.ready(default_delay_s=0.0)
    start, sent = node.start_ns, 0
    offsets = np.arange(-1, sc.horizon + 5)  # N + 4 ahead: solving ahead needs 2 past the horizon
    while not node.stop.is_set():
        k_now = (now_ns() - start) // step_ns
        stamps = start + (k_now + offsets) * step_ns
        p, R, _ = source.sample_many(np.clip((stamps - start) * 1e-9, 0.0, None))
        for a, arm in enumerate(arms):
            writers[arm].write(path_msg([int(s) for s in stamps], p[:, a], quats_of(R[:, a])))
        sent += 1
        node.sleep_until(start + ((now_ns() - start) // period_ns + 1) * period_ns)
    node.close()
    return sent
