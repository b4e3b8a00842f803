"""The closed loop's control steps as generated C, linked against MuJoCo: build, cache and load.

The library is the CasADi-generated control law (:func:`~lac_casadi.symbolic.control_law.controller_function`)
plus ``templates/loop.c``, which runs a stretch of 1 kHz control steps (q_d from the plan and its rate
limit, dq_d as the finite difference of the applied q_d, controller with the precomputed target
poses, twists and accelerations, clipping, metrics, log rows,
distance samples, ``mj_step``) in one call.
:func:`~lac_casadi.sim.simulate.simulate` uses it between planner events; the Python loop stays the
reference it is tested against. Every :class:`GeneratedLoop` owns its C context, so several of
one library may run at once, on several threads.

It is cached like the solvers (:mod:`lac_casadi.codegen.cache`: ``<out>/lac_loop_<projector>-<hash>/``,
SHA-256 checked on load; ``out=None`` is :func:`lac_casadi.paths.cache_dir`); the hash covers the
robot, the casadi and MuJoCo versions, the sources, the compiler, its flags and the CPU.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import time
import weakref
from pathlib import Path
from typing import IO

import casadi as ca
import mujoco
import numpy as np
from numpy.typing import ArrayLike

from ..errors import BuildError, DependencyError, InputError
from ..paths import cache_dir, source_digest
from ..robots.model import RobotModel
from ..symbolic.control_law import controller_function
from .build import NATIVE_FLAGS, compile_library, find_compiler, reporter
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

__all__ = [
    "ACC_CLIP",
    "ACC_DQDJUMP",
    "ACC_MARGIN",
    "ACC_NLOG",
    "ACC_NSAMPLE",
    "ACC_PEMAX",
    "ACC_QDLIM",
    "ACC_ROT",
    "ACC_STEPS",
    "ACC_STOP",
    "ACC_VIOL",
    "GeneratedLoop",
    "build_loop",
    "loop_entry",
]

# The sources that shape the compiled loop: every file under them is hashed.
SOURCE_PACKAGES = ("robots", "symbolic", "codegen/templates/loop.c", "codegen/loop_lib.py", "codegen/cache.py")
LOOP_C = Path(__file__).parent / "templates" / "loop.c"
# The inputs of the generated law, in the order loop.c's arg[] slots pass them.
LAC_CONTROL_INPUTS = ("q", "dq", "q_d", "dq_d", "target", "target_v", "target_a", "gains")


def _mujoco_paths() -> tuple[Path, Path]:
    """(include folder, libmujoco) of the installed MuJoCo wheel."""
    root = Path(mujoco.__file__).resolve().parent
    libs = sorted(root.glob("libmujoco.so*")) + sorted(root.glob("libmujoco*.dylib"))
    include = root / "include"
    if not libs or not (include / "mujoco" / "mujoco.h").is_file():
        raise DependencyError(
            f"the MuJoCo package at {root} has no libmujoco or no C headers; the fast loop needs both "
            "(pip install mujoco); the Python loop still runs"
        )
    return include, libs[0]


def _settings(robot: RobotModel, projector: str, cc: str, flags: tuple[str, ...]) -> tuple[str, dict]:
    """(hash, settings) of the loop library of ``robot``."""
    settings = {
        "format": FORMAT,
        "kind": "loop",
        "projector": projector,
        "robot": {
            "model_sha256": model_file_sha256(robot.source),
            "arms": [repr(a) for a in robot.arms],
            "q_reference": [float(v) for v in robot.q_reference],
        },
        "casadi": ca.__version__,
        "mujoco": mujoco.__version__,
        "source_sha256": source_digest(SOURCE_PACKAGES),
        "compiler": compiler_identity(cc),
        "flags": list(flags),
        "cpu": hashlib.sha256(cpu_identity().encode()).hexdigest()[:16],
    }
    return settings_digest(settings), settings


def loop_entry(
    robot: RobotModel,
    projector: str = "kinematic",
    out: str | os.PathLike[str] | None = None,
    compiler: str | None = None,
) -> tuple[Path, bool]:
    """(folder, valid): the cache entry of this robot's loop library and whether it is built and intact.

    Raises:
        BuildError: no C compiler (the entry's name includes the compiler's identity).
    """
    cc = find_compiler(compiler)
    digest, _ = _settings(robot, projector, cc, NATIVE_FLAGS)
    entry = cache_dir(out) / f"lac_loop_{projector}-{digest}"
    return entry, entry.exists() and validate_entry(entry, digest)[0] is not None


def _loop_source(robot: RobotModel, projector: str) -> str:
    """The library's C: the generated control law, its sizes as macros, then ``templates/loop.c``."""
    fn = controller_function(robot, projector)
    if fn.sz_arg() > 16 or fn.sz_res() > 16:
        raise BuildError("lac_control needs more than 16 argument slots; raise the limit in loop.c")
    if tuple(fn.name_in()) != LAC_CONTROL_INPUTS:
        # loop.c fills the argument slots by position: a reordered law would be fed the wrong arrays
        raise BuildError(
            f"lac_control takes {fn.name_in()}; loop.c passes {list(LAC_CONTROL_INPUTS)}: update loop.c's arg[] too"
        )
    cg = ca.CodeGenerator("lac_loop.c", {"with_header": False})
    cg.add(fn)
    code = cg.dump()
    if "#include <math.h>" not in code:
        code = "#include <math.h>\n" + code
    macros = (
        f"\n#define LAC_NQ {robot.nq}\n#define LAC_NA {len(robot.arms)}\n"
        f"#define LAC_NG {fn.numel_in(LAC_CONTROL_INPUTS.index('gains'))}\n"
        f"#define LAC_IW_SIZE {max(1, fn.sz_iw())}\n#define LAC_W_SIZE {max(1, fn.sz_w())}\n"
    )
    return code + macros + LOOP_C.read_text(encoding="utf-8")


def build_loop(
    robot: RobotModel,
    projector: str = "kinematic",
    out: str | os.PathLike[str] | None = None,
    *,
    compiler: str | None = None,
    progress: bool = True,
    log: IO[str] | bool | None = None,
) -> Path:
    """Build the loop library of ``robot`` with the controller's ``projector`` (or reuse it); returns its folder.

    Args:
        robot: The robot.
        projector: The controller's nullspace projector.
        out: The cache folder; ``None`` is :func:`lac_casadi.paths.cache_dir`.
        compiler: The C compiler (default ``$CC``, ``cc`` or ``gcc``).
        progress: Show an elapsed-time ticker on stderr while compiling.
        log: Where to print what happened (default: stderr; ``False`` for silence).

    Raises:
        BuildError: no compiler, or the compile failed (the message names the log).
        DependencyError: the MuJoCo wheel has no C headers or library.
    """
    say = reporter(log)
    cc = find_compiler(compiler)
    flags = NATIVE_FLAGS
    digest, settings = _settings(robot, projector, cc, flags)
    name = "lac_loop"
    final = cache_dir(out) / f"{name}_{projector}-{digest}"
    if reusable_entry(final, digest, say) is not None:
        return final
    include, lib = _mujoco_paths()
    code = _loop_source(robot, projector)
    tmp = staging_folder(out, final.name)
    c_file, so_file, log_file = tmp / f"{name}.c", tmp / f"{name}.so", tmp / "build.log"
    c_file.write_text(code, encoding="utf-8")
    argv = [cc, *flags, c_file.name, "-o", so_file.name, f"-I{include}", str(lib), f"-Wl,-rpath,{lib.parent}", "-lm"]
    compile_s = compile_library(argv, c_file, so_file, log_file, f"compiling {name}.c (controller and loop)", progress)
    meta = {
        "name": name,
        "kind": "loop",
        "hash": digest,
        "created": time.strftime("%Y-%m-%d %H:%M:%S"),
        "compile_seconds": round(compile_s, 3),
        "settings": settings,
    }
    install_entry(tmp, final, meta, (c_file.name, so_file.name))
    say(f"built {final} in {meta['compile_seconds']:.1f} s")
    return final


_INT = ctypes.POINTER(ctypes.c_int)
_DBL = ctypes.POINTER(ctypes.c_double)
# Accumulator slots of loop.c (LAC_ACC_*): the fixed ones, then the per-arm ones from ACC_PEMAX.
ACC_CLIP, ACC_VIOL, ACC_STEPS, ACC_MARGIN, ACC_ROT, ACC_NLOG, ACC_NSAMPLE, ACC_STOP, ACC_QDLIM = range(9)
ACC_DQDJUMP, ACC_PEMAX = 9, 10
_CREATE_ARGTYPES = [
    ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double,
    _INT, _INT, _INT, _INT, ctypes.c_int,
    _DBL, _DBL, _DBL, _DBL, _DBL, _DBL, _DBL,
    ctypes.c_int, ctypes.c_int,
    _DBL, _DBL, _DBL, _DBL, _DBL, _DBL, _DBL, _DBL, _DBL, _DBL, _DBL,
    _DBL, _DBL,
]  # fmt: skip


def _check_shapes(arrays: dict[str, np.ndarray], nq: int) -> None:
    """Refuse a bound array of the wrong shape (InputError): the C loop reads them unchecked."""
    for name in ("qadr", "vadr", "act", "tau_max", "lo", "hi", "q_d_step", "q_init"):
        if arrays[name].shape != (nq,):
            raise InputError(f"GeneratedLoop {name} has shape {arrays[name].shape}, expected ({nq},)")
    if arrays["target_a"].shape != arrays["target_v"].shape:
        raise InputError(
            f"GeneratedLoop target_a has shape {arrays['target_a'].shape}; it needs target_v's "
            f"{arrays['target_v'].shape} (one row of 6 n_arms per control step)"
        )


class GeneratedLoop:
    """The compiled control steps of one run: bound to a MuJoCo model, data and controller.

    Each instance owns its C context (``lac_loop_create`` / ``lac_loop_free``): the bound
    arrays, the CasADi work memory, the plan and the last applied q_d. Instances of one
    library are independent, also when two threads run them at once.

    Args:
        folder: A loop library folder (:func:`build_loop`).
        robot: The robot.
        m, d: The MuJoCo model and data the run steps.
        qadr, vadr, act: MuJoCo qpos, qvel and actuator indices of the arm joints.
        pair_geoms: MuJoCo geom ids of the capsule pairs sampled for distances.
        gains: The controller's gain vector (:meth:`ImpedanceController.gain_vector`).
        tau_max: Torque limits [N*m].
        dt: The control step [s].
        targets, target_v: Per control step, the flange targets (steps, 12 n_arms) and twists (steps, 6 n_arms).
        log_rows, samples: Capacity of the log and of the distance samples.
        log_every, distance_every: As :class:`~lac_casadi.sim.simulate.RunSettings`.
        q_init: (nq,) the q_d applied before the first step [rad]: where the rate limit starts.
        q_d_step: (nq,) the largest change of q_d in one control step [rad] (``inf``: no limit);
            see :func:`~lac_casadi.sim.simulate.rate_limit_q_d`.
        target_a: Per control step, the flange target accelerations (steps, 6 n_arms)
            [m/s^2, rad/s^2], the law's ``target_a``; ``None``: zero.

    Raises:
        BuildError: the folder fails its check, or the context cannot be allocated.
        InputError: an array has the wrong shape.
    """

    def __init__(
        self,
        folder: str | os.PathLike[str],
        robot: RobotModel,
        m: mujoco.MjModel,
        d: mujoco.MjData,
        qadr: ArrayLike,
        vadr: ArrayLike,
        act: ArrayLike,
        pair_geoms: ArrayLike,
        gains: ArrayLike,
        tau_max: ArrayLike,
        dt: float,
        targets: ArrayLike,
        target_v: ArrayLike,
        log_rows: int,
        samples: int,
        log_every: int,
        distance_every: int,
        *,
        q_init: ArrayLike,
        q_d_step: ArrayLike,
        target_a: ArrayLike | None = None,
    ) -> None:
        meta, why = validate_entry(Path(folder))
        if meta is None:
            raise BuildError(f"refusing to load {folder}: {why}; delete it to rebuild")
        self._path = str(Path(folder).resolve() / "lac_loop.so")
        lib = ctypes.CDLL(self._path)
        self._plan = None
        nq, na = robot.nq, len(robot.arms)
        self._nq = nq
        self.m, self.d = m, d
        self._keep = {
            "qadr": np.ascontiguousarray(qadr, dtype=np.int32),
            "vadr": np.ascontiguousarray(vadr, dtype=np.int32),
            "act": np.ascontiguousarray(act, dtype=np.int32),
            "geoms": np.ascontiguousarray(np.asarray(pair_geoms, dtype=np.int32).reshape(-1)),
            "gains": np.ascontiguousarray(gains, dtype=float),
            "tau_max": np.ascontiguousarray(tau_max, dtype=float),
            "lo": np.ascontiguousarray(robot.lower, dtype=float),
            "hi": np.ascontiguousarray(robot.upper, dtype=float),
            "targets": np.ascontiguousarray(targets, dtype=float),
            "target_v": np.ascontiguousarray(target_v, dtype=float),
            "target_a": np.ascontiguousarray(np.zeros_like(target_v) if target_a is None else target_a, dtype=float),
            "q_d_step": np.ascontiguousarray(q_d_step, dtype=float),
            "q_init": np.ascontiguousarray(q_init, dtype=float),
        }
        _check_shapes(self._keep, nq)
        self.acc = np.zeros(lib.lac_loop_acc_size())
        self.acc[ACC_MARGIN] = np.inf  # smallest margin
        self.log = {
            "t": np.zeros(log_rows),
            "q": np.zeros((log_rows, nq)),
            "q_d": np.zeros((log_rows, nq)),
            "tau": np.zeros((log_rows, nq)),
            "tau_null": np.zeros((log_rows, nq)),
            "pos_err": np.zeros((log_rows, na)),
            "rot_err": np.zeros((log_rows, na)),
        }
        self.samples = {"t": np.zeros(samples), "d": np.zeros(samples), "J": np.zeros((samples, nq, 6))}
        self.n_targets = len(self._keep["targets"])
        k = self._keep
        create = lib.lac_loop_create
        create.argtypes = _CREATE_ARGTYPES
        create.restype = ctypes.c_void_p
        ctx = create(
            m._address,
            d._address,
            float(dt),
            *(k[n].ctypes.data_as(_INT) for n in ("qadr", "vadr", "act", "geoms")),
            len(k["geoms"]) // 2,
            *(k[n].ctypes.data_as(_DBL) for n in ("gains", "tau_max", "lo", "hi", "targets", "target_v", "target_a")),
            int(log_every),
            int(distance_every),
            self.acc.ctypes.data_as(_DBL),
            *(self.log[n].ctypes.data_as(_DBL) for n in ("t", "q", "q_d", "tau", "tau_null", "pos_err", "rot_err")),
            *(self.samples[n].ctypes.data_as(_DBL) for n in ("t", "d", "J")),
            k["q_d_step"].ctypes.data_as(_DBL),
            k["q_init"].ctypes.data_as(_DBL),
        )
        if not ctx:
            raise BuildError(f"lac_loop_create of {self._path} returned NULL: out of memory for the loop's context")
        self._ctx = ctypes.c_void_p(ctx)
        free = lib.lac_loop_free
        free.argtypes, free.restype = [ctypes.c_void_p], None
        # Frees the context exactly once: at close(), or when the instance is collected. It
        # holds the library (not self), so the code stays loaded until then.
        self._free = weakref.finalize(self, free, self._ctx)
        self._run = lib.lac_loop_run
        self._run.argtypes, self._run.restype = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int], ctypes.c_int
        self._set_plan = lib.lac_loop_set_plan
        self._set_plan.argtypes = [ctypes.c_void_p, _DBL, _DBL, ctypes.c_int]
        self._set_plan.restype = ctypes.c_int

    def _context(self) -> ctypes.c_void_p:
        if not self._free.alive:
            raise InputError("this GeneratedLoop is closed; make a new one for another run")
        return self._ctx

    def close(self) -> None:
        """Free the C context now (idempotent); the instance cannot run afterwards."""
        self._free()

    def set_plan(self, times: np.ndarray, values: np.ndarray) -> None:
        """The plan q_d(t) the next steps follow: knot times (K,) [s] and values (K, nq) [rad].

        The last applied q_d carries over, so the rate limit also holds across the switch.
        """
        t = np.ascontiguousarray(times, dtype=float)
        v = np.ascontiguousarray(values, dtype=float)
        if t.ndim != 1 or len(t) < 1 or v.shape != (len(t), self._nq):
            raise InputError(f"plan values have shape {v.shape}, expected ({len(t)}, {self._nq}) with at least 1 knot")
        ctx = self._context()
        self._plan = (t, v)  # kept alive: C holds the pointers
        self._set_plan(ctx, t.ctypes.data_as(_DBL), v.ctypes.data_as(_DBL), len(t))

    def run(self, i0: int, i1: int) -> int:
        """Run control steps i0 .. i1-1; 0, or the code of why it stopped (:attr:`stop_step` is the step)."""
        if i1 > self.n_targets or i0 < 0:
            raise InputError(f"steps {i0}..{i1} asked for, targets given for 0..{self.n_targets}")
        return self._run(self._context(), i0, i1)

    @property
    def stop_step(self) -> int:
        """The control step a run stopped at (after a non-zero :meth:`run`)."""
        return int(self.acc[ACC_STOP])
