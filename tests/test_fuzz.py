"""Fuzzed inputs at every public entry point: each case ends in a LacError or a result flagged as such.

Any other exception fails the test (a crash). Every case is timed; the
slowest must stay far below a hang. The counts per entry point are printed
(``pytest -s``) and add up to well over 1000 cases. Hypothesis runs
derandomised, so CI sees the same cases every time.
"""

from __future__ import annotations

import string
import time
from collections import Counter

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis", reason="the fuzz tests need hypothesis (in the [test] extra)")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from lac_casadi import ArmSpec, Capsule, LacError, RobotModel, SymbolicModel, load_robot  # noqa: E402
from lac_casadi.cli import main  # noqa: E402
from lac_casadi.nlp import LacProblem, ProblemConfig, Weights  # noqa: E402
from lac_casadi.nlp.result import LacResult  # noqa: E402
from lac_casadi.paths import data_dir  # noqa: E402
from lac_casadi.robots.load import read_robot_spec  # noqa: E402
from lac_casadi.tasks.scenarios import load_scenario, scenario_dir  # noqa: E402
from lac_casadi.tasks.trajectory import CSV_COLUMNS, load_csv  # noqa: E402

COUNTS: Counter = Counter()
SLOWEST: dict = {}
HANG_S = 60.0  # a case slower than this counts as a hang


def fuzz(n: int):
    return settings(
        max_examples=n,
        derandomize=True,
        database=None,
        deadline=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow, HealthCheck.data_too_large],
    )


def run_case(kind: str, fn):
    """Run one case; LacError or a returned value are the only acceptable ends."""
    t0 = time.perf_counter()
    try:
        out = fn()
        COUNTS[(kind, "result")] += 1
    except LacError as exc:
        assert str(exc).strip(), "a LacError must say what was wrong"
        COUNTS[(kind, "LacError")] += 1
        out = None
    dt = time.perf_counter() - t0
    SLOWEST[kind] = max(SLOWEST.get(kind, 0.0), dt)
    assert dt < HANG_S, f"{kind}: a case took {dt:.1f} s"
    return out


@pytest.fixture(scope="module", autouse=True)
def report():
    yield
    total = sum(COUNTS.values())
    print(f"\nfuzz cases: {total}")
    for kind in sorted({k for k, _ in COUNTS}):
        parts = ", ".join(f"{o} {n}" for (k, o), n in sorted(COUNTS.items()) if k == kind)
        print(f"  {kind:<14} {parts}; slowest {SLOWEST[kind]:.2f} s")


# --- strategies ------------------------------------------------------------------------------------

nasty = st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300, 1e-300, 0.0])
floats = st.one_of(st.floats(-10, 10, allow_nan=False), nasty)


def vectors(n):
    """Mostly n-vectors, sometimes a wrong length; entries mostly sane, sometimes nasty."""
    length = st.one_of(st.just(n), st.just(n), st.just(n), st.integers(0, n + 3))
    return length.flatmap(lambda k: st.lists(floats, min_size=k, max_size=k))


@pytest.fixture(scope="module")
def small_problem(robot):
    return LacProblem(robot, ProblemConfig(horizon=3))


@pytest.fixture(scope="module")
def solvers(small_problem):
    from lac_casadi.nlp import SolverOptions

    return {"rti": small_problem.solver("rti"), "sqp": small_problem.solver("sqp", options=SolverOptions(max_iter=20))}


# --- the NLP ---------------------------------------------------------------------------------------


@fuzz(300)
@given(data=st.data())
def test_nlp_request_and_solve(robot, small_problem, solvers, data):
    prob, rng = small_problem, np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    nq, N = robot.nq, prob.horizon
    kind = data.draw(st.sampled_from(["valid", "valid", "far", "q_nasty", "shape", "rotation"]))
    q = robot.random_q(rng, margin=0.05)
    hist = np.array([q, q, q])
    from lac_casadi.control.impedance import ImpedanceController

    p0, R0 = ImpedanceController(robot).flange_poses(q)
    target_p = np.array([p0] * N) + rng.normal(scale=0.02, size=(N, 2, 3))
    target_R = np.array([R0] * N)
    if kind == "far":
        target_p = target_p + rng.normal(scale=data.draw(st.sampled_from([1.0, 10.0, 1e6])), size=target_p.shape)
    elif kind == "q_nasty":
        q = np.array(data.draw(vectors(nq)))
        hist = np.array(data.draw(st.sampled_from([hist, np.full((3, nq), np.nan), hist * 1e6])))
    elif kind == "shape":
        target_p = rng.normal(size=data.draw(st.sampled_from([(N, 3), (N + 1, 2, 3), (2, 2), (0,)])))
    elif kind == "rotation":
        target_R = target_R + rng.normal(scale=data.draw(st.sampled_from([1e-3, 1.0])), size=target_R.shape)
    method = data.draw(st.sampled_from(["rti", "sqp"]))
    weights = data.draw(st.sampled_from([Weights(), Weights(collision=0.0), Weights(pose=1e6, jerk=0.0)]))

    def case():
        req = prob.request(q, hist, target_p, target_R)
        res = solvers[method].solve(req, weights)
        assert isinstance(res, LacResult)
        assert np.all(np.isfinite(res.q_traj)), "a returned plan is never NaN"
        if not res.success:
            assert res.status, "a failed solve says why"
        return res

    run_case("nlp", case)


# --- the model builders ----------------------------------------------------------------------------

names = st.one_of(
    st.sampled_from(["left_joint_1", "left_joint_2", "right_joint_1", "left_flange", "right_link_3", "universe"]),
    st.text(string.ascii_letters + "_", max_size=12),
)


@fuzz(200)
@given(data=st.data())
def test_model_builders(robot, sym, data):
    kind = data.draw(st.sampled_from(["arms", "frame", "distance"]))
    if kind == "arms":
        n_arms = data.draw(st.integers(0, 3))
        arms = []
        for k in range(n_arms):
            joints = tuple(data.draw(st.lists(names, max_size=8)))
            caps = tuple(
                Capsule(
                    data.draw(names),
                    data.draw(names),
                    tuple(data.draw(st.lists(floats, min_size=3, max_size=3))),
                    tuple(data.draw(st.lists(floats, min_size=3, max_size=3))),
                    data.draw(floats),
                )
                for _ in range(data.draw(st.integers(0, 2)))
            )
            arms.append(ArmSpec(data.draw(names) or f"arm{k}", joints, data.draw(names), data.draw(names), caps))

        def case():
            model = RobotModel(robot.pin_model, arms)
            SymbolicModel(model).fk(model.arms[0].flange_frame)
            return model

        run_case("model", case)
    elif kind == "frame":
        frame = data.draw(names)
        run_case("model", lambda: sym.fk(frame))
    else:
        q = np.array(data.draw(vectors(robot.nq)))

        def case():
            arr = robot.check_q(q)
            d = np.asarray(sym.capsule_distances(arr)).ravel()
            assert d.shape == (len(robot.pairs),)
            return d

        run_case("model", case)


# --- files: trajectory CSV, scenario TOML, robot TOML ------------------------------------------------


def _mutations(text: str):
    """Random bytes, truncations, and unit-mangled copies of a real file."""
    data = text.encode()
    return st.one_of(
        st.binary(max_size=400),
        st.integers(0, len(data)).map(lambda k: data[:k]),
        st.tuples(st.integers(0, max(len(data) - 1, 0)), st.binary(min_size=1, max_size=8)).map(
            lambda t: data[: t[0]] + t[1] + data[t[0] + len(t[1]) :]
        ),
        st.sampled_from([1000.0, 57.29578, 1e-3, -1.0]).map(lambda f: _scale_numbers(text, f).encode()),
    )


def _scale_numbers(text: str, factor: float) -> str:
    import re

    return re.sub(r"(?<![\w.])(\d+\.\d+)", lambda m: repr(float(m.group(1)) * factor), text)


CSV_SAMPLE = (
    ",".join(CSV_COLUMNS) + "\n" + "\n".join(f"{t},0.5,0.2,1.0,1,0,0,0,0.5,-0.2,1.0,1,0,0,0" for t in (0.0, 0.5, 1.0))
)


@fuzz(200)
@given(blob=_mutations(CSV_SAMPLE))
def test_trajectory_csv(blob, tmp_path_factory):
    path = tmp_path_factory.mktemp("csv") / "t.csv"
    path.write_bytes(blob)
    run_case("csv", lambda: load_csv(path))


@fuzz(150)
@given(blob=_mutations((scenario_dir() / "collision.toml").read_text()))
def test_scenario_toml(blob, robot, tmp_path_factory):
    path = tmp_path_factory.mktemp("sc") / "s.toml"
    path.write_bytes(blob)
    run_case("scenario", lambda: load_scenario(path, robot=robot))


@fuzz(150)
@given(blob=_mutations((data_dir("specs") / "dual_panda.toml").read_text()), build=st.integers(0, 9))
def test_robot_toml(blob, build, tmp_path_factory):
    folder = tmp_path_factory.mktemp("spec")
    path = folder / "r.toml"
    path.write_bytes(blob)
    # parse every case; load the full robot (model, capsules, MuJoCo scene) for one in ten
    run_case("robot-spec", lambda: load_robot(path, cache=folder) if build == 0 else read_robot_spec(path))


# --- the command line ------------------------------------------------------------------------------

cli_values = st.one_of(
    st.sampled_from(["0", "-1", "nan", "inf", "1e9", "0.001", "abc", "", "collision", "none", "rti", "x.toml"]),
    st.text(string.printable, max_size=10),
)


@fuzz(60)
@given(data=st.data())
def test_cli_arguments(data, tmp_path_factory):
    command = data.draw(st.sampled_from(["info", "run", "compare", "generate", "bench", "build-model", "nope"]))
    flags = {
        "info": ["--robot"],
        "run": ["--mode", "--scenario", "--duration", "--budget-ms", "--robot"],
        "compare": ["--modes", "--horizons", "--scenarios", "--workers", "--weights"],
        "generate": ["--horizon", "--dt", "--max-iter", "--tol", "--solver"],
        "bench": ["--horizon", "--updates", "--solvers"],
        "build-model": ["--spec"],
        "nope": ["--x"],
    }[command]
    argv = [command]
    if command == "compare":  # small defaults first; drawn flags given later override them
        argv += ["--scenarios", "collision", "--modes", "none", "--horizons", "1"]
    for _ in range(data.draw(st.integers(0, 3))):
        argv += [data.draw(st.sampled_from(flags)), data.draw(cli_values)]
    out = str(tmp_path_factory.mktemp("cli"))
    if command in ("run", "compare"):
        # what can run must run briefly: a valid combination simulates 1 ms, in-process
        argv += ["--duration", "0.001", "--out", out, "--no-generated"]
        if command == "compare":
            argv += ["--workers", "1"]
    if command in ("generate", "bench"):
        argv += ["--horizon", data.draw(st.sampled_from(["0", "-2", "x", "1.5"]))]  # never a real build

    def case():
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's usage errors
            code = exc.code
        assert code in (0, 1, 2), f"exit code {code!r} for {argv}"
        return code

    run_case("cli", case)


def test_the_campaign_is_big_enough():
    """Runs last in this module: the cases above add up to at least 1000."""
    assert sum(COUNTS.values()) >= 1000, COUNTS
    assert all(o in ("result", "LacError") for _, o in COUNTS)
