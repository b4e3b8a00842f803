"""The compiled loop's per-instance state: no mutable static memory, and two threads against one.

ctypes releases the GIL during a call, so two :class:`GeneratedLoop` of one library that
shared state would corrupt each other's runs. Each owns its C context instead; these tests
check the source for static variables and run two loops of one library at once, on two
threads, against one loop run alone.
"""

from __future__ import annotations

import ctypes
import re
import threading
from pathlib import Path

import mujoco
import numpy as np
import pytest
from conftest import HOME, mirrored

from lac_casadi.codegen import loop as loop_lib
from lac_casadi.codegen.loop_lib import GeneratedLoop, build_loop
from lac_casadi.control.impedance import ImpedanceController
from lac_casadi.errors import BuildError, InputError
from lac_casadi.sim.simulate import scene_model
from lac_casadi.tasks.trajectory import min_jerk

STEPS = 300
SWITCH = 150  # the control step at which the second plan takes over


def mutable_statics(source: str) -> list[str]:
    """The declarations of mutable ``static`` variables in C ``source`` (file or block scope).

    A ``static`` declaration is fine when it declares a function (``static T f(...)``) or a
    constant object: ``const`` and no pointer (``static const T x[] = ...``), or a constant
    pointer (``static T* const p``). Everything else, for instance ``static const T* p[16]``
    (mutable pointers to constants) or ``static struct {...} s``, is mutable memory.
    """
    code = re.sub(r"/\*.*?\*/|//[^\n]*", " ", source, flags=re.S)
    code = re.sub(r'"(?:\\.|[^"\\])*"', '""', code)
    found = []
    for hit in re.finditer(r"\bstatic\b", code):
        decl = re.match(r"[^;={(]*[;={(]", code[hit.end() :])
        if decl is None:
            continue
        text, end = decl.group(0)[:-1], decl.group(0)[-1]
        rest = code[hit.end() + decl.end() :].lstrip()
        if end == "(" and not rest.startswith("*"):
            continue  # a function
        words = re.findall(r"\w+|\*", text)
        constant = "const" in words and "*" not in words
        const_pointer = bool(re.search(r"\*\s*const\s+\w+\s*(\[[^\]]*\]\s*)*$", text))
        if not (constant or const_pointer) or end == "{":  # static struct {...} x: a variable
            found.append(" ".join(("static" + text).split()))
    return found


def test_the_static_check_finds_mutable_statics():
    """The check itself, on the declarations loop.c used to have and on the ones that are fine."""
    bad = """
    static const casadi_real* lac_loop_arg[16];
    static casadi_real* lac_loop_res[16];
    static casadi_int lac_loop_iw[LAC_IW_SIZE];
    static casadi_real lac_loop_w[LAC_W_SIZE] = {0};
    static struct { const mjModel* m; int n; } lac_ctx;
    int f(void) { static int calls; return ++calls; }
    static int (*hook)(void);
    """
    good = """
    static const casadi_int casadi_s0[3] = {1, 2, 3};
    static const char* const names[2] = {"a", "b"};
    static int lac_rate_limit(const double* step, double* prev, double* qd) { return 0; }
    static inline double sq(double x) { return x * x; }
    /* static int in_a_comment; */
    const char* s = "static int in_a_string;";
    """
    assert len(mutable_statics(bad)) == 7, mutable_statics(bad)
    assert mutable_statics(good) == []


@pytest.fixture(scope="module")
def folder(robot, tmp_path_factory):
    return build_loop(robot, "kinematic", tmp_path_factory.mktemp("loop_threads"), log=False, progress=False)


def test_loop_sources_have_no_mutable_static_memory(folder):
    """Neither loop.c nor the generated library source (the CasADi control law plus loop.c)."""
    loop_c = loop_lib.LOOP_C.read_text(encoding="utf-8")
    assert "static" in loop_c  # the check looks at a file that has static functions
    assert mutable_statics(loop_c) == []
    generated = (Path(folder) / "lac_loop.c").read_text(encoding="utf-8")
    assert "lac_loop_create" in generated and mutable_statics(generated) == []


def _reach(robot):
    q0 = mirrored(HOME)
    p0, R0 = ImpedanceController(robot).flange_poses(q0)
    return q0, min_jerk([0.02, 0.25], [p0, p0 + [0.0, 0.08, -0.04]], rotations=[R0, R0])


def _loop(robot, folder, n: int = STEPS, **options):
    """A loop of ``folder`` on its own MuJoCo model and data, at rest at HOME, with its first plan;
    ``options`` go to :class:`GeneratedLoop`."""
    q0, traj = _reach(robot)
    m = scene_model(robot)
    d = mujoco.MjData(m)
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name) for name in robot.joint_names]
    qa, va = [m.jnt_qposadr[j] for j in ids], [m.jnt_dofadr[j] for j in ids]
    act = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name) for name in robot.joint_names]
    geom = {c.name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, c.name) for c in robot.capsules}
    pairs = [(geom[p.names[0]], geom[p.names[1]]) for p in robot.pairs if min(geom[x] for x in p.names) >= 0]
    assert pairs, "the distance samples run mj_geomDistance too"
    d.qpos[qa] = q0
    mujoco.mj_forward(m, d)
    dt = m.opt.timestep
    p, R, v = traj.sample_many(np.arange(n) * dt)
    target = np.concatenate([p, np.transpose(R, (0, 1, 3, 2)).reshape(n, 2, 9)], axis=2).reshape(n, 24)
    ctrl = ImpedanceController(robot)
    loop = GeneratedLoop(
        folder, robot, m, d, qa, va, act, pairs, ctrl.gain_vector(), robot.effort_limit, dt, target,
        v.reshape(n, 12), n, n, 1, 5, q_init=q0, q_d_step=robot.velocity_limit * dt, **options,
    )  # fmt: skip
    return loop, d, qa, q0


def _plans(q0):
    """Two plans whose knots jump faster than the joint speed limits: the rate limit works in
    both, and the second starts far from where the first left q_d (at the switch)."""
    jump = np.zeros_like(q0)
    jump[[0, 3, 8, 12]] = [0.15, -0.2, -0.1, 0.25]
    first = (np.array([0.0, 0.02]), np.array([q0, q0 + jump]))
    second = (np.array([SWITCH * 1e-3, SWITCH * 1e-3 + 0.05]), np.array([q0 - jump, q0]))
    return first, second


def _outcome(loop, d, qa):
    return {
        **{f"log_{k}": v for k, v in loop.log.items()},
        **{f"sample_{k}": v for k, v in loop.samples.items()},
        "acc": loop.acc,
        "qpos": d.qpos[qa].copy(),
    }


def test_two_threads_give_the_results_of_one_loop_alone(robot, folder):
    """Two loops of one library, each on its own thread, many short runs at once (a barrier
    before each), and a plan switch: bit for bit the results of one loop run alone in two calls."""
    first, second = _plans(mirrored(HOME))
    alone, d, qa, _ = _loop(robot, folder)
    alone.set_plan(*first)
    assert alone.run(0, SWITCH) == 0
    alone.set_plan(*second)
    assert alone.run(SWITCH, STEPS) == 0
    reference = _outcome(alone, d, qa)
    assert reference["acc"][loop_lib.ACC_QDLIM] > 0, "the rate limit works in this run"
    assert int(reference["acc"][loop_lib.ACC_STEPS]) == STEPS

    bounds = sorted(set(range(0, STEPS, 3)) | {SWITCH, STEPS})
    barrier = threading.Barrier(2, timeout=60)
    results, errors = {}, []

    # the models are built and compiled here, on one thread; the threads only run the loops
    loops = {name: _loop(robot, folder) for name in ("a", "b")}

    def drive(name: str) -> None:
        try:
            loop, d, qa, _ = loops[name]
            loop.set_plan(*first)
            for i0, i1 in zip(bounds[:-1], bounds[1:]):
                barrier.wait()  # both threads enter the library together
                if i0 == SWITCH:
                    loop.set_plan(*second)
                code = loop.run(i0, i1)
                if code:
                    raise AssertionError(f"{name}: run({i0}, {i1}) returned {code}")
            results[name] = _outcome(loop, d, qa)
        except BaseException as exc:  # reported by the main thread; the barrier releases the other one
            errors.append(exc)
            barrier.abort()

    threads = [threading.Thread(target=drive, args=(name,)) for name in ("a", "b")]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=300)
    assert not errors, errors
    assert set(results) == {"a", "b"}
    for name, outcome in results.items():
        for key, value in reference.items():
            assert np.array_equal(outcome[key], value), f"thread {name}: {key} differs from the loop run alone"


def test_two_loops_of_one_library_keep_their_own_state(robot, folder):
    """Interleaved on one thread: a loop's run does not see the other's model, data or plan."""
    (a, da, qa, _), (b, _, _, _) = _loop(robot, folder, 40), _loop(robot, folder, 40)
    first, second = _plans(mirrored(HOME))
    a.set_plan(*first)
    b.set_plan(*second)  # another plan for b: a must not follow it
    (c, dc, _, _) = _loop(robot, folder, 40)
    c.set_plan(*first)
    assert a.run(0, 20) == 0 and b.run(0, 40) == 0 and a.run(20, 40) == 0 and c.run(0, 40) == 0
    assert int(a.acc[loop_lib.ACC_STEPS]) == 40 == int(b.acc[loop_lib.ACC_STEPS])
    for key in a.log:
        assert np.array_equal(a.log[key], c.log[key]), key
    assert np.array_equal(a.acc, c.acc) and np.array_equal(da.qpos[qa], dc.qpos[qa])
    assert not np.array_equal(a.log["q_d"], b.log["q_d"])


def test_a_closed_loop_refuses_to_run(robot, folder):
    loop, _, _, q0 = _loop(robot, folder, 10)
    loop.set_plan(np.array([0.0]), q0[None])
    assert loop.run(0, 5) == 0
    loop.close()
    loop.close()  # the context is freed once; closing again does nothing
    with pytest.raises(InputError, match="closed"):
        loop.run(5, 10)
    with pytest.raises(InputError, match="closed"):
        loop.set_plan(np.array([0.0]), q0[None])


def test_a_loop_without_a_plan_does_not_run(robot, folder):
    loop, _, _, _ = _loop(robot, folder, 10)
    assert loop.run(0, 5) == 4 and int(loop.acc[loop_lib.ACC_STEPS]) == 0


def test_a_failed_allocation_raises(robot, folder, monkeypatch):
    """lac_loop_create returning NULL (no memory for the context) is a BuildError, not a crash later."""
    real = ctypes.CDLL

    class NoMemory:
        def __init__(self, path):
            self._lib = real(path)
            self.lac_loop_create = _Null()

        def __getattr__(self, name):
            return getattr(self._lib, name)

    class _Null:
        argtypes = restype = None

        def __call__(self, *args):
            return None  # ctypes' c_void_p NULL

    monkeypatch.setattr(loop_lib.ctypes, "CDLL", NoMemory)
    with pytest.raises(BuildError, match="lac_loop_create .* returned NULL"):
        _loop(robot, folder, 10)


def test_bad_shapes_are_refused(robot, folder):
    loop, _, _, q0 = _loop(robot, folder, 10)
    with pytest.raises(InputError, match=r"plan values have shape \(2, 14\), expected \(3, 14\)"):
        loop.set_plan(np.zeros(3), np.zeros((2, 14)))
    with pytest.raises(InputError, match=r"steps 0..11 asked for, targets given for 0..10"):
        loop.run(0, 11)
    with pytest.raises(InputError, match=r"target_a has shape \(10, 6\); it needs target_v's \(10, 12\)"):
        _loop(robot, folder, 10, target_a=np.zeros((10, 6)))
