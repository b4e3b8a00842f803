"""What a run tells its user besides the metrics: notices, and the builds it missed as records."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["MissingBuild", "Notices", "generate_command"]

# The defaults of `lac-casadi generate`: a command that keeps them leaves their options out.
GENERATE_DEFAULT_DT = 0.01  # [s]


def generate_command(kind: str, horizon: int, dt: float, robot_spec: Path | None = None) -> str:
    """The ``lac-casadi generate`` command line that builds the solver ``kind`` for N = ``horizon``.

    Args:
        kind: The generated solver kind (``gn``, ``gn-rti``, ...).
        horizon: N.
        dt: The horizon step [s]; left out when it is the command's default (0.01 s).
        robot_spec: The robot spec; ``None`` for the bundled robot (the command's default).
    """
    args = f" --dt {dt:g}" if abs(dt - GENERATE_DEFAULT_DT) > 1e-12 else ""
    if robot_spec is not None:
        args += f" --robot {robot_spec}"
    return f"lac-casadi generate --horizon {horizon} --solver {kind}{args}"


@dataclass(frozen=True)
class MissingBuild:
    """A generated solver the run would have used but found no build of (it ran in-process instead).

    Attributes:
        kind: The generated solver kind.
        horizon: N.
        dt: The horizon step [s].
        robot_spec: The robot's spec file; ``None`` for the bundled robot.
        cache_dir: The cache folder that was searched.
    """

    kind: str
    horizon: int
    dt: float
    robot_spec: Path | None
    cache_dir: str

    def command(self) -> str:
        """The command that builds it (:func:`generate_command`)."""
        return generate_command(self.kind, self.horizon, self.dt, self.robot_spec)

    def notice(self) -> str:
        """The notice the user reads."""
        return (
            f"no generated '{self.kind}' solver for N = {self.horizon} in {self.cache_dir}/; using the "
            f"in-process one (build it with `{self.command()}`)"
        )


@dataclass
class Notices:
    """The notices of one run, in order, and the missing builds among them as records.

    Attributes:
        texts: Every notice, as the user reads it.
        missing_builds: The generated solvers that were not built.
    """

    texts: list[str] = field(default_factory=list)
    missing_builds: list[MissingBuild] = field(default_factory=list)

    def add(self, text: str) -> None:
        """Record a notice."""
        self.texts.append(text)

    def missing(self, build: MissingBuild) -> None:
        """Record a missing build and its notice."""
        self.missing_builds.append(build)
        self.texts.append(build.notice())
