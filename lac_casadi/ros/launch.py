"""``lac-casadi ros launch``: the three nodes as separate processes, for a fixed duration.

The launcher starts ``sim``, ``planner`` and ``trajectory`` (``python -m lac_casadi.cli ros
<node> --wait-start``) on one DDS domain, waits until each has said ``ready`` (the planner
builds its generated solver on first use), gives them one common start time on stdin,
optionally records every topic to MCAP, waits for the sim to finish its duration (it writes
``metrics.json``, ``log.npz`` and ``ros.json``), then stops the other two. Each node's
stderr goes to ``<out>/<node>.log``. No child outlives the launcher.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from ..errors import InputError
from .dds import domain_id, now_ns
from .recording import BusRecorder, McapRecorder

__all__ = ["NODES", "LaunchOptions", "LaunchResult", "launch", "node_command"]

NODES = ("sim", "planner", "trajectory")
# The time between the start line and the run's time 0, for every node to read it [s].
START_LEAD_S = 0.5
# How long a node has to exit after each request to stop (the stop line, then SIGTERM) [s].
STOP_WAIT_S = 10.0


@dataclass(frozen=True)
class LaunchOptions:
    """What to launch.

    Attributes:
        scenario: The scenario.
        trajectory: A trajectory CSV instead of the scenario's, or ``None``.
        duration: The run time [s]; ``None``: the scenario's.
        out: The output folder.
        mcap: An MCAP file to record every topic to, or ``None``.
        domain: The DDS domain (``None``: ``$ROS_DOMAIN_ID`` or 0).
        ready_timeout_s: How long the nodes may take to get ready [s] (a first build of the solver: ~30 s).
        deadline_ms: The planner's solve deadline [ms] (:attr:`~lac_casadi.sim.RunSettings.deadline_ms`), or ``None``.
        solve_ahead: The planner solves each update ahead of its sample
            (:attr:`~lac_casadi.ros.planner_node.PlannerOptions.solve_ahead`).
    """

    scenario: str = "collision"
    trajectory: str | None = None
    duration: float | None = None
    out: str = "runs/ros-collision"
    mcap: str | None = None
    domain: int | None = None
    ready_timeout_s: float = 300.0
    deadline_ms: float | None = None
    solve_ahead: bool = True


@dataclass(frozen=True)
class LaunchResult:
    """How the launch went.

    Attributes:
        ok: Every node started, the sim ran its duration and wrote its files, and every node exited cleanly.
        out: The output folder.
        metrics: metrics.json as written by the sim (empty if it was not).
        ros: ros.json as written by the sim (empty if it was not).
        return_codes: Each node's exit status.
        problems: What went wrong, as text.
        mcap_messages: Messages recorded (0 without ``mcap``).
    """

    ok: bool
    out: Path
    metrics: dict = field(default_factory=dict)
    ros: dict = field(default_factory=dict)
    return_codes: dict[str, int | None] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    mcap_messages: int = 0


def node_command(node: str, opts: LaunchOptions, out: Path) -> list[str]:
    """The command line of one node."""
    cmd = [sys.executable, "-m", "lac_casadi.cli", "ros", node, "--scenario", opts.scenario, "--wait-start"]
    if node == "sim":
        cmd += ["--out", str(out)] + (["--duration", str(opts.duration)] if opts.duration else [])
    if node in ("trajectory", "sim") and opts.trajectory:
        cmd += ["--trajectory", str(opts.trajectory)]
    if node == "planner" and opts.deadline_ms is not None:
        cmd += ["--deadline-ms", repr(float(opts.deadline_ms))]
    if node == "planner" and not opts.solve_ahead:
        cmd += ["--no-solve-ahead"]
    return cmd


def _lines(stream: IO[str], into: queue.Queue) -> None:
    for line in stream:
        into.put(line.strip())
    into.put(None)


def _wait_ready(procs: dict[str, subprocess.Popen], lines: dict[str, queue.Queue], timeout_s: float) -> list[str]:
    """Wait for every node's ``ready``; the problems found."""
    deadline, waiting = time.monotonic() + timeout_s, set(procs)
    while waiting and time.monotonic() < deadline:
        for name in sorted(waiting):
            try:
                line = lines[name].get(timeout=0.05)
            except queue.Empty:
                continue
            if line == "ready":
                waiting.discard(name)
            elif line is None:
                return [f"{name} exited before it was ready (exit status {procs[name].wait()}); see its log"]
    return [f"{name} not ready after {timeout_s:.0f} s" for name in sorted(waiting)]


def _stop(procs: dict[str, subprocess.Popen], names: list[str]) -> list[str]:
    """Ask the nodes to stop (stdin), then terminate and kill those that do not; the problems (a node
    that had to be terminated or killed)."""
    for name in names:
        proc = procs[name]
        if proc.poll() is None and proc.stdin is not None:
            try:
                proc.stdin.write("stop\n")
                proc.stdin.close()
            except (BrokenPipeError, OSError):  # already gone
                pass
    problems = []
    for name in names:
        proc = procs[name]
        for action, what in ((None, ""), (proc.terminate, "terminated"), (proc.kill, "killed")):
            if action is not None:
                if proc.poll() is None:
                    problems.append(f"{name} did not exit within {STOP_WAIT_S:g} s of being asked to stop; {what}")
                action()
            try:
                proc.wait(timeout=STOP_WAIT_S)
                break
            except subprocess.TimeoutExpired:
                continue
    return problems


def _start(opts: LaunchOptions, out: Path) -> tuple[dict[str, subprocess.Popen], dict[str, queue.Queue], list[IO]]:
    env = {**os.environ, "ROS_DOMAIN_ID": str(domain_id(opts.domain)), "PYTHONUNBUFFERED": "1"}
    procs, lines, logs = {}, {}, []
    for name in ("planner", "sim", "trajectory"):
        log = (out / f"{name}.log").open("w", encoding="utf-8")
        logs.append(log)
        procs[name] = subprocess.Popen(
            node_command(name, opts, out), stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log,
            text=True, env=env,
        )  # fmt: skip
        lines[name] = queue.Queue()
        threading.Thread(target=_lines, args=(procs[name].stdout, lines[name]), daemon=True).start()
    return procs, lines, logs


def launch(opts: LaunchOptions) -> LaunchResult:
    """Run the three nodes for the duration; see the module's description.

    Raises:
        InputError: A bad duration or domain.
    """
    if opts.duration is not None and not opts.duration > 0:
        raise InputError(f"--duration {opts.duration!r}; it must be > 0 [s]")
    domain_id(opts.domain)
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("metrics.json", "ros.json", "log.npz"):
        (out / stale).unlink(missing_ok=True)
    procs, lines, logs = _start(opts, out)
    recorder: BusRecorder | None = None
    problems: list[str] = []
    try:
        problems = _wait_ready(procs, lines, opts.ready_timeout_s)
        if not problems:
            if opts.mcap:
                from ..robots import load_robot

                arms = [a.name for a in load_robot(None).arms]
                recorder = BusRecorder(McapRecorder(opts.mcap), arms, opts.domain)
                recorder.start()
            start = now_ns() + int(START_LEAD_S * 1e9)
            for proc in procs.values():
                proc.stdin.write(f"start {start}\n")
                proc.stdin.flush()
            problems += _wait_sim(procs["sim"], opts)
    finally:
        problems += _stop(procs, list(procs))
        if recorder is not None:
            recorder.stop()
        for log in logs:
            log.close()
    return _result(out, procs, problems, recorder)


def _wait_sim(sim: subprocess.Popen, opts: LaunchOptions) -> list[str]:
    # The sim's own duration, with room for a slow start and for writing its files.
    limit = (opts.duration or 60.0) + START_LEAD_S + 60.0
    try:
        sim.wait(timeout=limit)
    except subprocess.TimeoutExpired:
        return [f"the sim did not finish within {limit:.0f} s"]
    return []


def _result(
    out: Path, procs: dict[str, subprocess.Popen], problems: list[str], recorder: BusRecorder | None
) -> LaunchResult:
    codes = {name: proc.returncode for name, proc in procs.items()}
    problems = list(problems) + [f"{n} exited with status {c}" for n, c in codes.items() if c not in (0, None)]
    metrics = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() else {}
    ros = json.loads((out / "ros.json").read_text()) if (out / "ros.json").exists() else {}
    if not problems:
        problems += [f"the sim wrote no {name}" for name in ("metrics.json", "log.npz") if not (out / name).exists()]
    if ros.get("stopped_early"):
        problems.append(f"the sim stopped early: {ros['stopped_early']}")
    count = recorder.recorder.count if recorder is not None else 0
    return LaunchResult(not problems, out, metrics, ros, codes, problems, count)
