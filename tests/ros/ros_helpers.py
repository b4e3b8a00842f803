"""Helpers of the ROS 2 tests: a DDS domain of each test's own, node processes that never
outlive their test, and waiting with timeouts (discovery can take a second on a slow machine)."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

_counter = itertools.count()


def fresh_domain() -> int:
    """A DDS domain id for one test (0 .. 232), from the pid and a counter, so that parallel runs do not meet."""
    return 1 + (os.getpid() * 7 + next(_counter) * 13) % 230


def wait_for(predicate: Callable[[], object], timeout: float, step: float = 0.02) -> object:
    """Poll ``predicate`` until it returns something truthy (returned) or ``timeout`` seconds pass (None)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = predicate()
        if got:
            return got
        time.sleep(step)
    return None


@contextmanager
def node_process(args: list[str], domain: int, **popen) -> Iterator[subprocess.Popen]:
    """``python -m lac_casadi.cli <args>`` on ``domain``; terminated (then killed) when the block ends."""
    env = {**os.environ, "ROS_DOMAIN_ID": str(domain)}
    proc = subprocess.Popen([sys.executable, "-m", "lac_casadi.cli", *args], env=env, **popen)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
