"""Compile generated solvers and keep them in the hash-addressed cache (:mod:`lac_casadi.codegen.cache`).

A solver's cache entry is the folder ``<out>/<name>-<hash>/`` holding ``<name>.c``,
``lac_plan.h`` (not for kind ``ipopt``), ``<name>.so``, ``build.log`` and
``meta.json``. The hash covers everything that changes the generated code:
the solver kind and options, the problem settings, the robot (model file
bytes, arm specs, capsules, collision pairs, reference configuration), the
casadi version, the source of the modules that build the functions, the
compiler and its flags. ``out=None`` is :func:`lac_casadi.paths.cache_dir`
(``$LAC_CASADI_CACHE``, else ``generated/``).

The compiler runs with an argument list (never through a shell), so paths
with spaces or shell metacharacters are passed through untouched.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import casadi as ca

from ..errors import BuildError, InputError
from ..nlp import LacProblem, SolverOptions
from ..paths import cache_dir, source_digest
from .cache import (
    FORMAT,
    compiler_identity,
    cpu_identity,
    install_entry,
    model_file_sha256,
    reusable_entry,
    settings_digest,
    staging_folder,
    validate_entry,
)
from .emit import GN_KINDS, KINDS, emit

__all__ = [
    "DEFAULT_FLAGS",
    "NATIVE_FLAGS",
    "PORTABLE_FLAGS",
    "default_flags",
    "BuildInfo",
    "compile_library",
    "cpu_identity",
    "find_compiler",
    "generate",
    "link_args",
    "lookup",
    "settings_hash",
    "validate_entry",
]

# -fno-semantic-interposition lets gcc inline the generated code's small helpers (casadi_sq,
# casadi_fmin, ...) and call the stage functions directly: without it every call from inside the
# shared library goes through the PLT, as if another library could replace the function. It
# changes no arithmetic; the gn stage evaluation runs about 25 % faster with it.
PORTABLE_FLAGS = ("-O3", "-fno-semantic-interposition", "-fPIC", "-shared")
# The gn kinds compile for this machine's CPU: -march=native runs them 20-40 % faster than
# portable flags (`lac-casadi bench` measures both). The cache hash then includes the CPU, so an
# entry copied to a different CPU is rebuilt there, never loaded. The CasADi sqpmethod kinds keep
# portable flags: they are the references whose iterations must match the in-process solver
# exactly, and fused multiply-adds change their rounding.
NATIVE_FLAGS = ("-O3", "-march=native", "-fno-semantic-interposition", "-fPIC", "-shared")
DEFAULT_FLAGS = PORTABLE_FLAGS


def default_flags(kind: str) -> tuple[str, ...]:
    """The compiler flags a kind is built with unless others are given."""
    return NATIVE_FLAGS if kind in GN_KINDS else PORTABLE_FLAGS


# The sub-packages whose code shapes the generated C: every source under them is hashed.
SOURCE_PACKAGES = ("robots", "symbolic", "nlp", "codegen")


@dataclass(frozen=True)
class BuildInfo:
    """A valid cache entry.

    Attributes:
        name: Base name of the files.
        kind: ``"sqp"``, ``"rti"`` or ``"ipopt"``.
        directory: The entry's folder.
        so_path: The compiled library.
        meta: The parsed ``meta.json``.
        reused: True when an existing entry was reused (nothing compiled).
        seconds: Wall time of this call (generation and compile, or the reuse check).
    """

    name: str
    kind: str
    directory: Path
    so_path: Path
    meta: dict
    reused: bool
    seconds: float

    @property
    def c_path(self) -> Path:
        """The generated C source."""
        return self.directory / f"{self.name}.c"

    @property
    def header_path(self) -> Path:
        """The C API header (kinds ``sqp`` and ``rti``)."""
        return self.directory / "lac_plan.h"


def link_args(kind: str) -> list[str]:
    """Extra compiler arguments of a kind: the sqpmethod kinds include and link DAQP, their QP
    solver, from the casadi wheel (its headers and static library)."""
    if kind not in ("sqp", "rti"):
        return []
    root = Path(ca.__file__).resolve().parent
    lib, include = root / "libdaqpstat.a", root / "include"
    if not lib.is_file() or not (include / "daqp" / "api.h").is_file():
        raise BuildError(
            f"the casadi package at {root} has no DAQP library or headers (libdaqpstat.a, include/daqp/api.h); "
            "kinds 'sqp' and 'rti' link them. Reinstall casadi from PyPI (pip install --force-reinstall casadi), "
            "or use kind 'gn' / 'gn-rti'"
        )
    return [f"-I{include}", str(lib)]


def find_compiler(compiler: str | None = None) -> str:
    """Absolute path of the C compiler: ``compiler``, else ``$CC``, else ``cc``, else ``gcc``.

    Raises:
        BuildError: if none is on PATH, naming what was looked for and how to install one.
    """
    names = [compiler] if compiler else [n for n in (os.environ.get("CC"), "cc", "gcc") if n]
    for n in names:
        found = shutil.which(n)
        if found:
            return found
    raise BuildError(
        f"no C compiler found: looked for {', '.join(repr(n) for n in names)} on PATH. Install one "
        "(Debian/Ubuntu: `apt-get install gcc`; macOS: `xcode-select --install`) or set CC to its path"
    )


def _robot_fingerprint(problem: LacProblem) -> dict:
    robot = problem.robot
    return {
        "model_sha256": model_file_sha256(robot.source),
        "arms": [repr(a) for a in robot.arms],
        "pairs": [list(p.names) for p in robot.pairs],
        "q_reference": [float(v) for v in robot.q_reference],
        "lower": [float(v) for v in robot.lower],
        "upper": [float(v) for v in robot.upper],
    }


def settings_hash(
    problem: LacProblem, kind: str, options: SolverOptions, compiler_id: str, flags: tuple[str, ...]
) -> tuple[str, dict]:
    """(hash, settings): a 16-hex-digit digest of everything that changes the generated code."""
    settings = {
        "format": FORMAT,
        "kind": kind,
        "problem": dataclasses.asdict(problem.config),
        # the deadline is set on each instance (lac_set_deadline), not compiled in
        "options": {k: v for k, v in dataclasses.asdict(options).items() if k != "deadline"},
        "robot": _robot_fingerprint(problem),
        "casadi": ca.__version__,
        "source_sha256": source_digest(SOURCE_PACKAGES),
        "compiler": compiler_id,
        "flags": list(flags),
    }
    if any(f.startswith("-march=native") or f.startswith("-mcpu=native") for f in flags):
        settings["cpu"] = hashlib.sha256(cpu_identity().encode()).hexdigest()[:16]
    return settings_digest(settings), settings


class _Progress:
    """Elapsed-time ticker on stderr while the compiler runs."""

    def __init__(self, label: str, enabled: bool):
        self.label, self.enabled = label, enabled
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        t0 = time.monotonic()
        tty = sys.stderr.isatty()
        while not self._stop.wait(1.0):
            elapsed = time.monotonic() - t0
            if tty:
                print(f"\r{self.label} {elapsed:5.0f} s", end="", file=sys.stderr, flush=True)
            elif int(elapsed) % 5 == 0:
                print(f"{self.label} {elapsed:.0f} s", file=sys.stderr, flush=True)

    def __enter__(self) -> _Progress:
        if self.enabled:
            print(f"{self.label} ...", file=sys.stderr, flush=True)
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self.enabled:
            self._thread.join()
            if sys.stderr.isatty():
                print(file=sys.stderr)


def compile_library(argv: list[str], c_file: Path, so_file: Path, log_file: Path, label: str, progress: bool) -> float:
    """Run the compiler ``argv`` in ``c_file``'s folder, its output to ``log_file``; returns the seconds it took.

    Raises:
        BuildError: the compiler cannot run, or it failed (the message names the log).
    """
    tc = time.perf_counter()
    with _Progress(label, progress):
        with open(log_file, "w", encoding="utf-8") as fh:
            fh.write("$ " + " ".join(argv) + "\n")
            fh.flush()
            try:
                proc = subprocess.run(argv, cwd=c_file.parent, stdout=fh, stderr=subprocess.STDOUT, check=False)
            except OSError as exc:
                raise BuildError(f"cannot run the C compiler {argv[0]}: {exc}") from exc
    if proc.returncode != 0 or not so_file.is_file():
        raise BuildError(f"compiling {c_file} failed (exit code {proc.returncode}); the compiler's log is {log_file}")
    return time.perf_counter() - tc


def reporter(log: IO[str] | bool | None) -> Callable[[str], None]:
    """Where a build says what it did: ``log`` (a text stream), stderr for ``None``/``True``, nowhere for ``False``."""
    if log is False:
        return lambda *a: None
    stream = None if log is True else log
    return lambda *a: print(*a, file=stream or sys.stderr, flush=True)


def lookup(
    problem: LacProblem,
    kind: str = "sqp",
    options: SolverOptions | None = None,
    *,
    out: str | os.PathLike[str] | None = None,
    flags: tuple[str, ...] | None = None,
    compiler: str | None = None,
) -> Path | None:
    """The folder of a valid cache entry for these settings, or ``None`` (nothing is built).

    ``None`` also when the entry's name cannot be computed (no C compiler to identify).
    """
    flags = default_flags(kind) if flags is None else flags
    try:
        _, digest, _, _, entry = _entry(problem, kind, options or SolverOptions(), out, flags, compiler)
    except BuildError:
        return None
    return entry if entry.exists() and validate_entry(entry, digest)[0] is not None else None


def _entry(
    problem: LacProblem,
    kind: str,
    options: SolverOptions,
    out: str | os.PathLike[str] | None,
    flags: tuple[str, ...],
    compiler: str | None,
) -> tuple[str, str, dict[str, Any], str, Path]:
    """(compiler, hash, settings, name, folder) of the cache entry for these settings."""
    cc = find_compiler(compiler)
    digest, settings = settings_hash(problem, kind, options, compiler_identity(cc), tuple(flags))
    name = f"lac_{kind.replace('-', '_')}_n{problem.horizon}"
    return cc, digest, settings, name, cache_dir(out) / f"{name}-{digest}"


def generate(
    problem: LacProblem,
    kind: str = "sqp",
    options: SolverOptions | None = None,
    *,
    out: str | os.PathLike[str] | None = None,
    flags: tuple[str, ...] | None = None,
    compiler: str | None = None,
    progress: bool = True,
    log: IO[str] | bool | None = None,
) -> BuildInfo:
    """Generate and compile a solver, or reuse the cache entry built with the same settings.

    Args:
        problem: The problem (its horizon formulation is generated).
        kind: One of :data:`~lac_casadi.codegen.emit.KINDS`.
        options: Solver options baked into the code.
        out: The cache folder; ``None`` is :func:`lac_casadi.paths.cache_dir`.
        flags: Compiler flags (``-fPIC -shared`` are needed for the library); default
            :func:`default_flags` of the kind.
        compiler: The C compiler (default ``$CC``, ``cc`` or ``gcc``).
        progress: Show an elapsed-time ticker on stderr while compiling.
        log: Where to print what happened (default: stderr; ``False`` for silence).

    Raises:
        InputError: an unknown kind.
        BuildError: no C compiler, or the compile failed (the message gives the log's path).
    """
    t0 = time.perf_counter()
    if kind not in KINDS:
        raise InputError(f"unknown solver kind {kind!r}; valid kinds are: {', '.join(KINDS)}")
    options = options or SolverOptions()
    say = reporter(log)
    flags = tuple(default_flags(kind) if flags is None else flags)
    cc, digest, settings, name, final = _entry(problem, kind, options, out, flags, compiler)
    meta = reusable_entry(final, digest, say)
    if meta is not None:
        say(f"reusing {final} (built {meta.get('created', '?')}; same settings, nothing to compile)")
        return BuildInfo(name, kind, final, final / f"{name}.so", meta, True, time.perf_counter() - t0)

    tmp = staging_folder(out, final.name)
    files = emit(problem, kind, options, name)
    for fname, text in files.items():
        (tmp / fname).write_text(text, encoding="utf-8")
    c_file, so_file, log_file = tmp / f"{name}.c", tmp / f"{name}.so", tmp / "build.log"
    argv = [cc, *flags, str(c_file.name), "-o", str(so_file.name), *link_args(kind), "-lm"]
    label = f"compiling {name}.c ({c_file.stat().st_size / 1e6:.1f} MB, {' '.join(flags)})"
    compile_s = compile_library(argv, c_file, so_file, log_file, label, progress)
    meta = {
        "name": name,
        "kind": kind,
        "hash": digest,
        "created": time.strftime("%Y-%m-%d %H:%M:%S"),
        "casadi": ca.__version__,
        "compiler": str(cc),
        "compiler_version": settings["compiler"],
        "flags": list(flags),
        "compile_seconds": round(compile_s, 3),
        "c_bytes": c_file.stat().st_size,
        "settings": settings,
    }
    meta = install_entry(tmp, final, meta, [*files, so_file.name])
    say(f"built {final} in {compile_s:.1f} s")
    return BuildInfo(name, kind, final, final / so_file.name, meta, False, time.perf_counter() - t0)
