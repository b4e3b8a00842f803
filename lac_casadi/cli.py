"""The ``lac-casadi`` command line: argument parsing and printing only."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from .errors import LacError

__all__ = ["main"]


def _fmt_vec(v) -> str:
    return "(" + ", ".join(f"{x:+.4f}" for x in v) + ")"


def _rel(path: Path | None) -> str:
    if path is None:
        return "-"
    try:
        return str(Path(path).resolve().relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def cmd_info(args: argparse.Namespace) -> int:
    from .model import load_robot

    robot = load_robot(args.robot, from_mjcf=args.from_mjcf)
    print(f"robot {robot.name}: {robot.nq} arm joints in {len(robot.arms)} arms")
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
    print(f"\ncollision pairs: {len(robot.pairs)} used, {len(robot.excluded)} excluded")
    for pair in robot.pairs:
        print(f"  {pair.names[0]} - {pair.names[1]}")
    for a, b, why in robot.excluded:
        print(f"  excluded {a} - {b}: {why}")
    return 0


def cmd_build_model(args: argparse.Namespace) -> int:
    from .robot_files import write_model_files

    changed = write_model_files(args.spec, check=args.check)
    if args.check:
        if changed:
            print("stale (regenerate with `lac-casadi build-model`): " + ", ".join(map(_rel, changed)))
            return 1
        print("model files are up to date")
        return 0
    print("wrote " + ", ".join(map(_rel, changed)) if changed else "model files already up to date")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``lac-casadi``."""
    parser = argparse.ArgumentParser(prog="lac-casadi", description="Look-ahead nullspace control of dual-arm robots.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    info = sub.add_parser("info", help="print the robot model summary")
    info.add_argument("--robot", metavar="SPEC", help="robot description TOML (default: the bundled dual iiwa 14)")
    info.add_argument("--from-mjcf", action="store_true", help="load the Pinocchio model from the MJCF scene")
    info.set_defaults(func=cmd_info)

    build = sub.add_parser("build-model", help="generate the URDF and MJCF from the robot description")
    build.add_argument("--spec", metavar="SPEC", help="robot description TOML (default: the bundled dual iiwa 14)")
    build.add_argument("--check", action="store_true", help="only report whether the files are stale")
    build.set_defaults(func=cmd_build_model)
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
