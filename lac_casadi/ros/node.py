"""What every node shares: its DDS participant, its diagnostics, and how it is started and stopped.

A node reports each problem on ``/lac/diagnostics`` (one DiagnosticStatus named
``lac/<node>``, level WARN or ERROR, the reason as its message) and on stderr. The same reason
is repeated at most every :data:`REPEAT_S` seconds; the count of repeats left out goes with the next.

Started by ``lac-casadi ros launch`` (``wait_start``), a node prints ``ready`` on stdout once it
is set up and then reads its control lines on stdin: ``start <ns since the epoch>`` (when the run's
time 0 is), ``stop``, or the end of stdin (the launcher is gone), both of which stop it. SIGINT and
SIGTERM stop it too.
"""

from __future__ import annotations

import gc
import re
import signal
import sys
import threading
import time

from .convert import ERROR, OK, WARN, diagnostic_array, status
from .dds import DIAGNOSTICS_TOPIC, Bus, now_ns
from .messages import DiagnosticArray, DiagnosticStatus

__all__ = ["REPEAT_S", "Node", "level_name"]

# The shortest interval between two reports of the same reason [s].
REPEAT_S = 0.5
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR", 3: "STALE"}


def level_name(level: int) -> str:
    """``OK``, ``WARN``, ``ERROR`` or ``STALE``."""
    return LEVEL_NAMES.get(int(level), str(level))


class Node:
    """A node's participant, diagnostics writer, start time and stop flag.

    Args:
        name: The node's name (``sim``, ``planner``, ``trajectory``).
        domain: The DDS domain (default: ``$ROS_DOMAIN_ID`` or 0).
        wait_start: Print ``ready`` and take the start time and stop from stdin.
        quiet: Do not echo diagnostics on stderr.
    """

    def __init__(self, name: str, domain: int | None = None, *, wait_start: bool = False, quiet: bool = False) -> None:
        self.name, self.status_name, self.quiet = name, f"lac/{name}", quiet
        self.bus = Bus(domain)
        self.diagnostics = self.bus.writer(DIAGNOSTICS_TOPIC, DiagnosticArray)
        self.stop = threading.Event()
        self.started = threading.Event()
        self.start_ns: int | None = None
        self.wait_start = wait_start
        self.counts = {WARN: 0, ERROR: 0}
        self._last: dict[str, tuple[float, int]] = {}  # reason -> (last reported [s], repeats since)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.stop.set())

    def ready(self, default_delay_s: float = 0.2) -> None:
        """Set up: with ``wait_start`` say ``ready`` and wait for the start line; else start in ``default_delay_s``.

        Everything the node made so far (models, solvers, buffers) is moved out of the garbage
        collector's reach first (``gc.collect``, then ``gc.freeze``): a full collection would
        otherwise walk that whole heap (10-100 ms measured at set-up in each node,
        ``benchmarks/gc_probe``) and stall the paced loop or the solve it fell in.
        """
        gc.collect()
        gc.freeze()
        if not self.wait_start:
            self.start_ns = now_ns() + int(default_delay_s * 1e9)
            self.started.set()
            return
        print("ready", flush=True)
        threading.Thread(target=self._control, daemon=True).start()
        while not (self.started.wait(0.05) or self.stop.is_set()):
            pass

    def _control(self) -> None:
        for line in sys.stdin:
            words = line.split()
            if words[:1] == ["start"] and len(words) == 2:
                self.start_ns = int(words[1])
                self.started.set()
            elif words[:1] == ["stop"]:
                break
        self.stop.set()

    def sleep_until(self, t_ns: int) -> None:
        """Sleep until the wall clock reaches ``t_ns`` (or the node is stopped)."""
        while not self.stop.is_set():
            left = (t_ns - now_ns()) * 1e-9
            if left <= 0:
                return
            time.sleep(min(left, 0.05))

    def publish(self, statuses: list[DiagnosticStatus]) -> None:
        """Publish ``statuses`` as one DiagnosticArray."""
        self.diagnostics.write(diagnostic_array(now_ns(), statuses))

    def report(self, level: int, message: str, values: dict[str, object] | None = None) -> None:
        """Report a problem (WARN or ERROR), at most every :data:`REPEAT_S` seconds per reason."""
        self.counts[level] = self.counts.get(level, 0) + 1
        key = re.sub(r"[-+]?\d[\d.e+-]*", "#", message)  # one reason whatever its numbers
        now = time.monotonic()
        last, repeats = self._last.get(key, (-1e9, 0))
        if now - last < REPEAT_S:
            self._last[key] = (last, repeats + 1)
            return
        self._last[key] = (now, 0)
        vals = {**(values or {}), **({"repeats_left_out": repeats} if repeats else {})}
        self.publish([status(level, self.status_name, message, vals)])
        if not self.quiet:
            print(f"[{self.name}] {level_name(level)}: {message}", file=sys.stderr, flush=True)

    def close(self) -> None:
        """Leave the domain."""
        self.bus.close()
