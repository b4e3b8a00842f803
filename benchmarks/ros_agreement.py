"""What separates a ROS 2 launch from ``run --realtime``: the targets, and the plans' timing.

The sim node has no trajectory: it interpolates the target paths it receives (poses one update
period apart, ``ros/targets.py``), and takes the acceleration feed-forward from the spline. A
plan reaches it when it arrives, not after the measured solve time. This script runs
``lac-casadi run --scenario collision --realtime --duration 3`` in this process with one of the
two changed at a time, and prints the flange errors:

* ``targets``: the run's own targets (the trajectory, twists differentiated on the control grid),
  then the targets the sim node would make from the trajectory node's paths, with each pose's
  slope from 3 poses (central differences) and from 5 (``ArmPath``'s default); with the largest
  difference of the target acceleration from the run's [m/s^2, rad/s^2].
* ``plan delay``: every plan taking effect d ms after its sample (at least its solve time), as a
  plan that arrives late would; with the largest joint difference from d = 0 [rad].

    python benchmarks/ros_agreement.py [--scenario collision] [--duration 3]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import tempfile
from pathlib import Path
from unittest import mock

import numpy as np

from lac_casadi.cli import main as cli_main
from lac_casadi.ros.targets import ArmPath, TargetPaths
from lac_casadi.sim import simulate as simulate_module
from lac_casadi.sim.schedule import PlanSchedule
from lac_casadi.sim.targets import Targets
from lac_casadi.tasks.scenarios import load_scenario


def path_targets(trajectory, n_steps: int, dt: float, period: float, slope_poses: int) -> Targets:
    """The targets of steps 0 .. n_steps - 1 from one path of the trajectory's poses every ``period``
    (the trajectory node's stamps, one pose before the start), interpolated as the sim node does."""
    ks = np.arange(-1, int(np.ceil(n_steps * dt / period)) + 3)
    p, R, _ = trajectory.sample_many(np.clip(ks * period, 0.0, None))
    stamps = np.round(ks * period * 1e9).astype(np.int64)
    paths = TargetPaths([f"arm{a}" for a in range(p.shape[1])])
    for a, arm in enumerate(paths.arms):
        paths.update(arm, ArmPath(stamps, p[:, a], R[:, a], slope_poses=slope_poses))
    return Targets(*paths.sample_many(np.round(np.arange(n_steps) * dt * 1e9).astype(np.int64)))


def run_once(scenario: str, duration: float, out: Path) -> tuple[dict, dict]:
    """``lac-casadi run --realtime`` in this process: (metrics, log arrays)."""
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):  # its report
        code = cli_main(["run", "--scenario", scenario, "--realtime", "--duration", str(duration), "--out", str(out)])
    if code != 0:
        raise SystemExit(f"run failed with exit status {code}")
    metrics = json.loads((out / "metrics.json").read_text())["metrics"]
    return metrics, dict(np.load(out / "log.npz"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="collision")
    ap.add_argument("--duration", type=float, default=3.0)
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    period = 1.0 / sc.lac_rate
    tmp = Path(tempfile.mkdtemp(prefix="ros_agreement_"))

    def row(label: str, m: dict, base: dict | None, extra: str) -> None:
        rms, top = 1e3 * m["position_rms_m"], 1e3 * m["position_max_m"]
        rel = (
            ""
            if base is None
            else f"{rms / (1e3 * base['position_rms_m']):.3f} / {top / (1e3 * base['position_max_m']):.3f}"
        )
        print(f"| {label} | {rms:.5f} / {top:.5f} | {rel or '1 / 1'} | {extra} |")

    print("| targets | flange RMS / max error [mm] | against the run's targets | target acceleration, max difference |")
    print("| --- | ---: | ---: | ---: |")
    own = Targets.sample
    base, base_log = run_once(args.scenario, args.duration, tmp / "own")
    row("the run's", base, None, "0")
    for poses in (3, 5):

        class PathTargets(Targets):
            @classmethod
            def sample(cls, trajectory, n_steps, dt, _poses=poses):
                mine = path_targets(trajectory, n_steps, dt, period, _poses)
                ref = own(trajectory, n_steps, dt)
                PathTargets.accel_diff = float(np.abs(mine.accelerations - ref.accelerations)[: n_steps - 1].max())
                return mine

        with mock.patch.object(simulate_module, "Targets", PathTargets):
            m, _ = run_once(args.scenario, args.duration, tmp / f"path{poses}")
        row(f"paths, slopes from {poses} poses", m, base, f"{PathTargets.accel_diff:.2e}")

    print()
    print("| plan delay [ms] | flange RMS / max error [mm] | against no delay | joints, max difference [rad] |")
    print("| --- | ---: | ---: | ---: |")
    row("0 (the solve time)", base, None, "0")
    for delay_ms in (2.0, 5.0):

        class Delayed(PlanSchedule):
            def _judge(self, i, res, _delay=delay_ms * 1e-3):
                super()._judge(i, res)
                if self._pending is not None:
                    self._pending = (max(self._pending[0], i * self.dt + _delay), self._pending[1])

        with mock.patch.object(simulate_module, "PlanSchedule", Delayed):
            m, log = run_once(args.scenario, args.duration, tmp / f"delay{delay_ms:g}")
        row(f"{delay_ms:g}", m, base, f"{np.abs(log['q'] - base_log['q']).max():.2e}")


if __name__ == "__main__":
    main()
