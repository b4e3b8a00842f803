"""A probe of garbage-collection pauses in every Python process started with this folder on PYTHONPATH.

Python imports ``sitecustomize`` at start-up; this one reports on stderr each full collection
(generation 2) that took more than 2 ms, with how many objects it freed, how many are frozen
(``gc.freeze``) and the wall time. The ROS 2 nodes' stderr goes to their logs, so

    PYTHONPATH=benchmarks/gc_probe lac-casadi ros launch --scenario collision --duration 3 --out runs/gc
    cat runs/gc/sim.log runs/gc/planner.log runs/gc/trajectory.log

shows each node's collections (the one just before a node says ``ready`` is its own
``gc.collect`` before the freeze).
"""

import gc
import sys
import time

_started = [0.0]


def _report(phase: str, info: dict) -> None:
    if phase == "start":
        _started[0] = time.perf_counter()
        return
    took_ms = (time.perf_counter() - _started[0]) * 1e3
    if info["generation"] == 2 and took_ms > 2.0:
        sys.stderr.write(
            f"[gc] full collection {took_ms:.1f} ms, {info['collected']} freed, {gc.get_freeze_count()} frozen, "
            f"at {time.time_ns() / 1e9:.3f} s\n"
        )


gc.callbacks.append(_report)
