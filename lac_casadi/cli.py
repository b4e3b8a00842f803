"""The ``lac-casadi`` command line: argument parsing and printing, with one library call per command."""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import LacError
from .sim.simulate import MODES

__all__ = ["build_parser", "main"]

if TYPE_CHECKING:
    SubParsers = argparse._SubParsersAction[argparse.ArgumentParser]


def _fmt_vec(v: Iterable[float]) -> str:
    return "(" + ", ".join(f"{x:+.4f}" for x in v) + ")"


def _rel(path: Path | None) -> str:
    if path is None:
        return "-"
    try:
        return str(Path(path).resolve().relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def cmd_info(args: argparse.Namespace) -> int:
    from .robots import load_robot

    robot = load_robot(args.robot, from_mjcf=args.from_mjcf)
    print(f"robot {robot.name}: {robot.nq} arm joints in {len(robot.arms)} arms")
    dims = ", ".join(f"{a.name} {len(a.joints) - 6}" for a in robot.arms)
    print(f"  nullspace dimensions (joints - 6): {dims}")
    print(f"  model file: {_rel(robot.source)}   MuJoCo scene: {_rel(robot.mjcf_path)}")
    print("  joint order of q: " + ", ".join(a.name for a in robot.arms) + " (each arm base to flange)")
    for arm in robot.arms:
        sl = robot.arm_slice(arm.name)
        print(f"\narm {arm.name}: base frame {arm.base_frame}, flange frame {arm.flange_frame}")
        print(f"  {'joint':<16}{'lower[deg]':>11}{'upper[deg]':>11}{'vel[deg/s]':>11}{'torque[Nm]':>11}")
        for k in range(sl.start, sl.stop):
            print(
                f"  {robot.joint_names[k]:<16}{math.degrees(robot.lower[k]):>11.1f}"
                f"{math.degrees(robot.upper[k]):>11.1f}{math.degrees(robot.velocity_limit[k]):>11.1f}"
                f"{robot.effort_limit[k]:>11.1f}"
            )
    frames = [f for f in robot.frame_names if f not in robot.joint_names]
    print(f"\nframes ({len(frames)}): " + ", ".join(frames))
    print(f"\ncapsules ({len(robot.capsules)}), endpoints a, b in the link frame [m]:")
    for cap in robot.capsules:
        print(f"  {cap.name:<14} on {cap.link:<14} a={_fmt_vec(cap.a)} b={_fmt_vec(cap.b)} r={cap.radius:.3f}")
    if robot.capsule_report:
        fitted = [f for f in robot.capsule_report if f.status == "fitted"]
        if fitted:
            print("\nfitted capsules, volume of capsule / convex hull of the link's collision geometry:")
            for f in fitted:
                print(f"  {f.link:<28} {f.volume_ratio:6.2f}")
        others = [f for f in robot.capsule_report if f.status not in ("fitted", "explicit")]
        if others:
            print(f"\nlinks without a capsule ({len(others)}):")
            for f in others:
                print(f"  {f.link:<28} {f.status}")
    for arm in robot.arms:
        n = len(arm.joints)
        if n == 6:
            print(
                f"\nnote: arm {arm.name} has 6 joints for the 6-D flange task: its nullspace is empty, so the "
                "look-ahead planner has nothing to optimise for it (q_d follows the pose)"
            )
    print(f"\ncollision pairs: {len(robot.pairs)} used, {len(robot.excluded)} excluded")
    for pair in robot.pairs:
        print(f"  {pair.names[0]} - {pair.names[1]}")
    for a, b, why in robot.excluded:
        print(f"  excluded {a} - {b}: {why}")
    return 0


def cmd_build_model(args: argparse.Namespace) -> int:
    from .robots.bundled import write_model_files

    changed = write_model_files(args.spec, check=args.check)
    if args.check:
        if changed:
            print("stale (regenerate with `lac-casadi build-model`): " + ", ".join(map(_rel, changed)))
            return 1
        print("model files are up to date")
        return 0
    print("wrote " + ", ".join(map(_rel, changed)) if changed else "model files already up to date")
    return 0


def cmd_generate(args: argparse.Namespace) -> int:
    from .experiments.generate import generate_solver

    build = generate_solver(
        args.solver,
        robot=args.robot,
        horizon=args.horizon,
        dt=args.dt,
        max_iter=args.max_iter,
        tol=args.tol,
        rti_steps=args.rti_steps,
        portable=args.portable,
        out=args.out,
        log=sys.stdout,
    )
    print(f"{'reused' if build.reused else 'built'} {build.kind} solver, N = {args.horizon}, in {build.seconds:.2f} s")
    print(f"  library: {_rel(build.so_path)}")
    if build.kind != "ipopt":
        print(f"  C API:   {_rel(build.header_path)} (see examples/c/plan_once.c)")
    else:
        print("  (Ipopt runs in-process and calls the generated functions through casadi.external)")
    return 0


def _update_count(text: str) -> int:
    """``--worst-case-updates``: an integer >= 0 (0 skips the section)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0 or value == 1:
        raise argparse.ArgumentTypeError(f"{value} must be 0 (skip) or >= 2 (one update per rollout at least)")
    return value


def _int_list(text: str) -> tuple[int, ...]:
    """``--horizons`` of the bench: ``"5,10,20"`` -> ``(5, 10, 20)``; empty text gives ``()``."""
    try:
        return tuple(int(h) for h in text.split(",")) if text else ()
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of integers") from None


def _name_list(text: str) -> tuple[str, ...]:
    """``--solvers`` of the bench: comma-separated names."""
    return tuple(text.split(","))


def cmd_bench(args: argparse.Namespace) -> int:
    from .experiments.bench import DEFAULT_ENTRIES, format_table, run_bench, write_json

    print(f"bench: N = {args.horizon}, {args.updates} recorded updates, solved by each entry", flush=True)
    report = run_bench(
        args.horizon,
        args.updates,
        out=args.out,
        entries=args.solvers or DEFAULT_ENTRIES,
        horizons=args.horizons,
        closed_loop=not args.no_closed_loop,
        worst_case_updates=args.worst_case_updates,
        progress=lambda m: print(m, flush=True),
    )
    print()
    print(format_table(report))
    if args.json:
        write_json(report, args.json)
        print(f"\nwrote {args.json}")
    return 0


def _progress_bar(fraction: float) -> None:
    n = int(30 * fraction)
    print(f"\r  [{'#' * n}{'.' * (30 - n)}] {100 * fraction:5.1f} %", end="", file=sys.stderr, flush=True)


def cmd_run(args: argparse.Namespace) -> int:
    from .experiments.run import run_scenario

    run = run_scenario(
        args.scenario,
        robot=args.robot,
        trajectory=args.trajectory,
        mode=args.mode,
        duration=args.duration,
        lac_rate=args.lac_rate,
        horizon=args.horizon,
        realtime=args.realtime,
        budget_ms=args.budget_ms,
        deadline_ms=args.deadline_ms,
        use_generated=not args.no_generated,
        generated_dir=args.generated,
        out=args.out,
        video=args.video,
        viewer=args.viewer,
        mcap=args.mcap,
        progress=_progress_bar,
        say=lambda line: print(line, flush=True),
    )
    for written in run.videos:
        print(f"video: {written}")
    _progress_bar(1.0)
    print(file=sys.stderr)
    for notice in run.result.notices:
        print(f"notice: {notice}")
    if run.plots:
        print(f"plots: {', '.join(p.name for p in run.plots)}")
    table = run.table
    width = max(len(k) for k in table)
    for k, v in table.items():
        print(f"  {k:<{width}}  {v:.4g}" if isinstance(v, float) else f"  {k:<{width}}  {v}")
    print(f"wrote {run.out / 'metrics.json'} and {run.out / 'log.npz'}" + (f" and {args.mcap}" if args.mcap else ""))
    if run.result.stopped_early:
        print(f"lac-casadi: error: {run.result.stopped_early}", file=sys.stderr)
        return 1
    return 0


def cmd_ros(args: argparse.Namespace) -> int:
    from .ros import run_node

    code = run_node(args.node, vars(args))
    if args.node == "launch":
        return code
    # A node's process ends here, its work done and its files written. It skips the interpreter's
    # teardown: Cyclone DDS's can block there (once in about 30 launches a finished node stayed
    # alive until the launcher terminated it, 10 s later), and the node has nothing left to save.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def cmd_compare(args: argparse.Namespace) -> int:
    from .experiments.compare import compare, format_table, machine_summary

    outcome = compare(
        args.scenarios,
        args.modes,
        args.horizons,
        out=args.out,
        ablate=args.ablate,
        weights_file=args.weights,
        realtime=args.realtime,
        duration=args.duration,
        generated_dir=args.generated,
        use_generated=not args.no_generated,
        robot=args.robot,
        laws=args.laws,
        workers=args.workers,
        scheduler=args.scheduler,
        say=lambda line: print(line, flush=True),
    )
    print()
    print(format_table(outcome.rows))
    print(f"\n{machine_summary()}")
    print("wrote " + ", ".join(_rel(f) for f in outcome.files))
    if outcome.failed:
        failed, total = len(outcome.failed), len(outcome.rows)
        print(f"lac-casadi: {failed} of {total} runs did not finish cleanly (see the status column)", file=sys.stderr)
        return 1
    return 0


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be >= 1")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"{value} must be a finite number > 0")
    return value


ROBOT_HELP = "robot spec TOML or a bundled name: dual_iiwa14, baxter, dual_panda (default: dual_iiwa14)"
CACHE_HELP = "default: $LAC_CASADI_CACHE or generated/"


def _add_info(sub: SubParsers) -> None:
    info = sub.add_parser("info", help="print the robot model summary")
    info.add_argument("--robot", metavar="SPEC", help=ROBOT_HELP)
    info.add_argument("--from-mjcf", action="store_true", help="load the Pinocchio model from the MJCF scene")
    info.set_defaults(func=cmd_info)


def _add_build_model(sub: SubParsers) -> None:
    build = sub.add_parser("build-model", help="generate the URDF and MJCF from the robot description")
    build.add_argument("--spec", metavar="SPEC", help="robot description TOML (default: the bundled dual iiwa 14)")
    build.add_argument("--check", action="store_true", help="only report whether the files are stale")
    build.set_defaults(func=cmd_build_model)


def _add_generate(sub: SubParsers) -> None:
    gen = sub.add_parser("generate", help="generate the horizon solver as C and compile it (cached)")
    gen.add_argument("--horizon", type=_positive_int, default=10, help="horizon steps N (default 10)")
    gen.add_argument(
        "--solver",
        choices=("gn", "gn-rti", "sqp", "rti", "ipopt"),
        default="gn",
        help="solver kind. gn: banded Gauss-Newton SQP (what `run --mode horizon` uses), gn-rti: one step of it "
        "(`--mode rti`), sqp/rti: CasADi's sqpmethod + DAQP, ipopt: generated functions for in-process Ipopt "
        "(default gn)",
    )
    gen.add_argument("--portable", action="store_true", help="compile gn kinds without -march=native")
    gen.add_argument("--out", default=None, help=f"cache folder ({CACHE_HELP})")
    gen.add_argument("--dt", type=_positive_float, default=0.01, help="horizon step [s] (default 0.01)")
    gen.add_argument("--max-iter", type=_positive_int, default=100, help="SQP iteration cap (default 100)")
    gen.add_argument("--tol", type=_positive_float, default=1e-8, help="convergence tolerance (default 1e-8)")
    gen.add_argument("--rti-steps", type=_positive_int, default=1, help="SQP steps per RTI update (default 1)")
    gen.add_argument("--robot", metavar="SPEC", help=ROBOT_HELP)
    gen.set_defaults(func=cmd_generate)


# the bench's default entries (lac_casadi.experiments.bench.DEFAULT_ENTRIES; not imported here, so that
# parsing stays fast; tests/experiments/test_bench.py checks that the two agree)
_BENCH_DEFAULTS = (
    "gn-generated", "gn-rti-generated", "gn-portable", "sqp-generated", "rti-generated", "ipopt-horizon",
    "sqpmethod-hpipm", "fatrop", "slsqp-sequential",
)  # fmt: skip


def _add_bench(sub: SubParsers) -> None:
    bench = sub.add_parser("bench", help="time every solver on the same recorded updates, like for like")
    bench.add_argument("--horizon", type=_positive_int, default=10)
    bench.add_argument("--updates", type=_positive_int, default=200)
    bench.add_argument("--json", metavar="FILE", help="also write the table as JSON")
    bench.add_argument("--out", default=None, help=f"cache folder of the generated solvers ({CACHE_HELP})")
    bench.add_argument(
        "--no-closed-loop", action="store_true", help="skip the MuJoCo runs (real-time factors, closed-loop agreement)"
    )
    bench.add_argument(
        "--solvers",
        type=_name_list,
        default=None,
        help="comma-separated entries (default: " + ", ".join(_BENCH_DEFAULTS) + "); gn-generated is the "
        "reference of the speed-ups and always records the updates",
    )
    bench.add_argument(
        "--horizons",
        type=_int_list,
        default=(),
        metavar="N,N,...",
        help="also time gn and gn-rti at these horizons (e.g. 5,10,20,40)",
    )
    bench.add_argument(
        "--worst-case-updates",
        type=_update_count,
        default=10_000,
        metavar="K",
        help="warm-started N = 10 gn updates of the worst-case section, half on the bench motion, half where "
        "joint bounds and velocity limits bind (default 10000; 0 skips it)",
    )
    bench.set_defaults(func=cmd_bench)


def _add_run(sub: SubParsers) -> None:
    run = sub.add_parser("run", help="simulate the closed loop on a scenario (default: collision)")
    run.add_argument("--scenario", default="collision", help="bundled scenario name or a scenario .toml path")
    run.add_argument("--robot", metavar="SPEC", help=ROBOT_HELP)
    run.add_argument("--trajectory", metavar="FILE", help="a trajectory CSV instead of the scenario's")
    run.add_argument("--mode", choices=MODES, default="horizon", help="run mode (default horizon)")
    run.add_argument("--realtime", action="store_true", help="apply each plan only after its measured solve time")
    run.add_argument("--budget-ms", type=_positive_float, default=None, help="discard slower solves [ms]")
    run.add_argument(
        "--deadline-ms",
        type=_positive_float,
        default=None,
        help="horizon/rti: a generated gn solve returns its last accepted iterate after this long [ms] (default: none)",
    )
    run.add_argument("--duration", type=_positive_float, default=None, help="simulated time [s]")
    run.add_argument(
        "--lac-rate", type=_positive_float, default=None, help="look-ahead updates per second [Hz] (scenario's)"
    )
    run.add_argument("--horizon", type=_positive_int, default=None, help="horizon steps N (default: the scenario's)")
    run.add_argument("--out", help="output folder (default runs/<scenario>-<mode>)")
    run.add_argument("--generated", default=None, help=f"cache folder of generated solvers ({CACHE_HELP})")
    run.add_argument(
        "--no-generated",
        action="store_true",
        help="always use the in-process solver (default: the generated one, built on first use)",
    )
    run.add_argument("--viewer", action="store_true", help="show MuJoCo's viewer with the closest capsule segments")
    run.add_argument("--video", metavar="FILE.gif", help="render offscreen into an animated GIF (MUJOCO_GL)")
    run.add_argument("--mcap", metavar="FILE", help="also record the run as ROS 2 messages in an MCAP file ([ros])")
    run.set_defaults(func=cmd_run)


def _add_compare(sub: SubParsers) -> None:
    cmp = sub.add_parser("compare", help="closed-loop runs of scenarios x modes x horizons, tabulated and plotted")
    cmp.add_argument("--scenarios", default="reach,collision,bar", help="comma-separated scenario names or .toml paths")
    cmp.add_argument("--modes", default=",".join(MODES), help=f"comma-separated run modes, of: {', '.join(MODES)}")
    cmp.add_argument("--horizons", default="1,5,10,20", help="comma-separated horizons N (default 1,5,10,20)")
    cmp.add_argument("--robot", metavar="SPEC", help=ROBOT_HELP)
    cmp.add_argument("--weights", metavar="FILE", help="TOML with a [weights] table overriding the scenarios' weights")
    cmp.add_argument(
        "--ablate", action="store_true", help="also run each planner with f2, f3, f4, f5 switched off in turn"
    )
    cmp.add_argument(
        "--laws",
        default="default",
        help="comma-separated control laws: default (the scenario's controller) and method (the method's own: "
        "kinematic projector, no compensation); default: default",
    )
    cmp.add_argument("--realtime", action="store_true", help="apply each plan only after its measured solve time")
    cmp.add_argument("--duration", type=_positive_float, default=None, help="simulated time per run [s]")
    cmp.add_argument("--workers", type=_positive_int, default=None, help="processes (default: the CPU count)")
    cmp.add_argument(
        "--scheduler", metavar="ADDRESS", help="run on a Dask cluster at ADDRESS, or 'local' for a LocalCluster"
    )
    cmp.add_argument("--out", default="runs/compare", help="output folder (default runs/compare)")
    cmp.add_argument("--generated", default=None, help=f"cache folder of generated solvers ({CACHE_HELP})")
    cmp.add_argument("--no-generated", action="store_true", help="always use the in-process solvers")
    cmp.set_defaults(func=cmd_compare)


def _add_ros(sub: SubParsers) -> None:
    ros = sub.add_parser("ros", help="the ROS 2 nodes over Cyclone DDS, no ROS install needed ([ros] extra)")
    nodes = ros.add_subparsers(dest="node", required=True, metavar="NODE")
    helps = {
        "sim": "MuJoCo at 1 kHz with the impedance controller; publishes /joint_states",
        "trajectory": "publishes /lac/<arm>/target_path from a scenario or a CSV",
        "planner": "the look-ahead optimiser; publishes /lac/nullspace_plan and /lac/diagnostics",
        "launch": "the three nodes as processes for a duration; writes metrics.json, log.npz, ros.json",
    }
    for name, text in helps.items():
        node = nodes.add_parser(name, help=text)
        node.add_argument("--scenario", default="collision", help="bundled scenario name or a scenario .toml path")
        node.add_argument("--domain", type=int, default=None, help="DDS domain (default: $ROS_DOMAIN_ID or 0)")
        if name in ("trajectory", "launch"):
            node.add_argument("--trajectory", metavar="CSV", help="a trajectory CSV instead of the scenario's")
        if name == "sim":
            node.add_argument(
                "--trajectory", metavar="CSV", help="the trajectory CSV the trajectory node sends (sets the duration)"
            )
        if name in ("sim", "launch"):
            node.add_argument("--duration", type=_positive_float, default=None, help="run time [s] (scenario's)")
            node.add_argument("--out", default=None, help="output folder (launch: default runs/ros-<scenario>)")
        if name in ("planner", "launch"):
            node.add_argument(
                "--deadline-ms", type=_positive_float, default=None, help="the planner's solve deadline [ms] (none)"
            )
            node.add_argument(
                "--no-solve-ahead",
                action="store_true",
                help="solve each update once its sample is in, not ahead with the inputs it will have",
            )
        if name == "launch":
            node.add_argument("--mcap", metavar="FILE", help="record every topic to an MCAP file")
        else:
            node.add_argument("--wait-start", action="store_true", help="say ready, then read start/stop on stdin")
    ros.set_defaults(func=cmd_ros)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``lac-casadi``."""
    parser = argparse.ArgumentParser(prog="lac-casadi", description="Look-ahead nullspace control of dual-arm robots.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (_add_info, _add_build_model, _add_generate, _add_bench, _add_run, _add_compare, _add_ros):
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``lac-casadi`` console script."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except LacError as exc:
        print(f"lac-casadi: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into `head` and closed early
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
