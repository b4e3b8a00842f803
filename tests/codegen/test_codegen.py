"""Generated C solvers: equal to the in-process ones, callable from C, cached safely, stage-structured."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import HOME, hold_request, mirrored

from lac_casadi.codegen import generate, load_solver, lookup, validate_entry
from lac_casadi.codegen.emit import emit
from lac_casadi.codegen.registry import (
    GENERATED_KIND,
    MODE_KINDS,
    SOLVER_KINDS,
    kind_for_mode,
    lookup_generated,
    make_solver,
)
from lac_casadi.errors import BuildError, InputError
from lac_casadi.nlp import LacProblem, ProblemConfig, SolverOptions, Weights
from lac_casadi.nlp.backend import Backend

ROOT = Path(__file__).resolve().parents[2]
N = 5
# A cache folder whose name a shell would mangle: the compiler must get it as one argument, unparsed.
ODD = "cache dir; touch PWNED $(touch PWNED2) 'q\""


@pytest.fixture(scope="module")
def small(sym):
    return LacProblem(sym, ProblemConfig(horizon=N))


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("gen") / ODD


@pytest.fixture(scope="module")
def sqp_build(small, cache):
    return generate(small, "sqp", SolverOptions(), out=cache, progress=False, log=False)


def _requests(problem, n, seed):
    rng = np.random.default_rng(seed)
    robot = problem.robot
    out = []
    while len(out) < n:
        q0 = np.clip(mirrored(HOME) + rng.normal(scale=0.3, size=robot.nq), robot.lower + 0.4, robot.upper - 0.4)
        if np.asarray(problem.sym.capsule_distances(q0)).min() < 0.1:
            continue
        v = rng.normal(scale=0.2, size=robot.nq) * problem.config.dt  # moving at ~0.2 rad/s
        hist = np.array([q0 - k * v for k in (2, 1, 0)])
        base = hold_request(problem, q0)
        ramp = np.linspace(1, problem.horizon, problem.horizon)[:, None, None] / problem.horizon
        drift = base.target_p + ramp * rng.uniform(-0.01, 0.01, (2, 3))
        out.append(problem.request(q0, hist, drift, base.target_R))
    return out


def test_build_folder_layout_and_metadata(sqp_build, cache):
    d = sqp_build.directory
    assert d.parent == cache and d.name == f"{sqp_build.name}-{sqp_build.meta['hash']}"
    for f in (f"{sqp_build.name}.c", "lac_plan.h", f"{sqp_build.name}.so", "meta.json", "build.log"):
        assert (d / f).is_file(), f
    meta = json.loads((d / "meta.json").read_text())
    assert meta["settings"]["problem"]["horizon"] == N and meta["kind"] == "sqp"
    assert meta["casadi"] and "-O3" in meta["flags"] and meta["compiler"]
    # the odd folder name went to the compiler untouched, and no shell ran it
    assert not list(cache.parent.rglob("PWNED*")) and not (ROOT / "PWNED").exists()


def test_second_generate_reuses_the_build(small, sqp_build, cache):
    so_mtime = sqp_build.so_path.stat().st_mtime_ns
    again = generate(small, "sqp", SolverOptions(), out=cache, progress=False, log=False)
    assert again.reused and again.directory == sqp_build.directory
    assert again.so_path.stat().st_mtime_ns == so_mtime
    # different settings, different entry
    other = generate(small, "sqp", SolverOptions(tol=1e-7), out=cache, progress=False, log=False, compiler="cc")
    assert other.directory != sqp_build.directory and not other.reused


def test_generated_sqp_equals_in_process_sqpmethod(small, cache):
    generated = load_solver(small, "sqp", SolverOptions(), out=cache, progress=False, log=False)
    in_process = small.solver("sqp", "horizon", SolverOptions())
    worst = 0.0
    for req in _requests(small, 5, 21):
        a, b = generated.solve(req), in_process.solve(req)
        assert a.success and b.success, (a.status, b.status)
        assert a.iterations == b.iterations and a.status == b.status
        worst = max(worst, np.abs(a.q_traj - b.q_traj).max())
    print(f"generated vs in-process sqpmethod: max |dq| = {worst:.2e}")
    assert worst < 1e-8


def test_generated_rti_equals_in_process_rti(small, cache):
    generated = load_solver(small, "rti", SolverOptions(), out=cache, progress=False, log=False)
    in_process = small.solver("rti", "horizon", SolverOptions())
    for req in _requests(small, 3, 22):
        a, b = generated.solve(req), in_process.solve(req)
        assert a.success and b.success and a.iterations == b.iterations == 1
        assert np.abs(a.q_traj - b.q_traj).max() < 1e-8
        # and warm-started from its own plan, shifted
        a2, b2 = generated.solve(req, warm=a), in_process.solve(req, warm=b)
        assert np.abs(a2.q_traj - b2.q_traj).max() < 1e-8


def test_generated_ipopt_matches_in_process_ipopt(small, cache):
    generated = load_solver(small, "ipopt", SolverOptions(), out=cache, progress=False, log=False)
    in_process = small.solver("ipopt", "horizon", SolverOptions())
    for req in _requests(small, 2, 23):
        a, b = generated.solve(req), in_process.solve(req)
        assert a.success and b.success, (a.status, b.status)
        assert a.status == b.status == "Solve_Succeeded" and a.iterations == b.iterations, (a.status, b.status)
        assert np.abs(a.q_traj - b.q_traj).max() < 1e-8


def test_c_program_prints_the_python_plan(small, sqp_build, tmp_path):
    cc = shutil.which("cc") or shutil.which("gcc")
    d = sqp_build.directory
    exe = tmp_path / "plan_once"
    subprocess.run(
        [
            cc,
            "-O2",
            "-Wall",
            "-I",
            str(d),
            str(ROOT / "examples" / "c" / "plan_once.c"),
            str(sqp_build.so_path),
            f"-Wl,-rpath,{d}",
            "-lm",
            "-o",
            str(exe),
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    solver = load_solver(small, "sqp", SolverOptions(), out=sqp_build.directory.parent, progress=False, log=False)
    weights = Weights(collision=2.0, jerk=2e-8)
    for req in _requests(small, 2, 24):
        expected = solver.solve(req, weights)
        numbers = np.concatenate(
            [req.q_commanded.ravel(), small.pack_targets(req).T.ravel(), weights.as_tuple(), np.tile(req.q_current, N)]
        )
        inp = tmp_path / "input.txt"
        inp.write_text(" ".join(repr(float(v)) for v in numbers))
        out = subprocess.run([str(exe), str(inp)], capture_output=True, text=True, check=True, timeout=60)
        lines = out.stdout.strip().splitlines()
        assert lines[0].startswith("status 0") or lines[0].startswith("status 1")
        plan = np.array([[float(v) for v in line.split()] for line in lines[1:]])
        assert plan.shape == (N, small.nq)
        assert np.abs(plan - expected.q_traj).max() < 1e-8
    # without an input file it plans the built-in sample
    sample = subprocess.run([str(exe)], capture_output=True, text=True, check=True, timeout=60)
    assert sample.stdout.startswith("status ")


def _function_bodies(code: str) -> dict[str, str]:
    """CasADi-generated functions by their signature comment, with the casadi_fNN names masked."""
    out = {}
    for m in re.finditer(r"^/\* (\w+):\(.*?\*/\nstatic int (casadi_f\d+)\((.*?)\n}\n", code, flags=re.M | re.S):
        out[m.group(1)] = re.sub(r"casadi_f\d+", "casadi_fX", m.group(3))
    return out


def test_stage_code_is_identical_for_any_horizon(sym, small, tmp_path):
    big = LacProblem(sym, ProblemConfig(horizon=20))
    code5 = emit(small, "sqp", SolverOptions(), "lac_sqp")["lac_sqp.c"]
    code20 = emit(big, "sqp", SolverOptions(), "lac_sqp")["lac_sqp.c"]
    f5, f20 = _function_bodies(code5), _function_bodies(code20)
    stage = [
        n
        for n in f5
        if n.startswith(("lac_", "adj1_lac", "capsule_", "adj1_capsule"))
        and "map" not in n
        and "horizon" not in n
        and n != "lac_sqp"
    ]
    assert {"lac_stage_cost", "lac_stage_gn_hessian", "lac_pair_distance_grad", "lac_collision"} <= set(stage)
    for n in stage:
        assert f5[n] == f20[n], f"stage function {n} differs between N=5 and N=20"
    print(f"generated C: N=5 {len(code5)} bytes, N=20 {len(code20)} bytes ({len(code20) / len(code5):.2f}x)")
    assert len(code20) <= 2 * len(code5)


def test_n20_compiles_within_a_minute(sym, cache):
    """A generous bound (about 10 s measured here); an inlined horizon took minutes."""
    big = LacProblem(sym, ProblemConfig(horizon=20))
    t0 = time.perf_counter()
    build = generate(big, "rti", SolverOptions(), out=cache, progress=False, log=False)
    print(f"N=20 build: {time.perf_counter() - t0:.1f} s (compile {build.meta['compile_seconds']} s)")
    assert build.meta["compile_seconds"] < 60


def test_missing_compiler_is_a_clear_error(small, tmp_path, monkeypatch):
    with pytest.raises(BuildError, match="no C compiler found: looked for 'no-such-cc'.*apt-get install gcc"):
        generate(small, "sqp", out=tmp_path, compiler="no-such-cc", log=False)
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    monkeypatch.delenv("CC", raising=False)
    with pytest.raises(BuildError, match="looked for 'cc', 'gcc'"):
        generate(small, "sqp", out=tmp_path, log=False)


def test_failed_compile_names_the_log(small, tmp_path):
    with pytest.raises(
        BuildError,
        match=r"compiling .*lac_sqp_n5\.c failed \(exit code \d+\); the compiler's log is "
        r".*build\.log",
    ) as err:
        generate(
            small,
            "sqp",
            out=tmp_path,
            flags=("-O3", "-fPIC", "-shared", "-fno-such-flag-xyz"),
            log=False,
            progress=False,
        )
    log = Path(str(err.value).rsplit(" ", 1)[-1])
    assert log.is_file() and "no-such-flag" in log.read_text()
    assert not list(tmp_path.glob("lac_sqp_n5-*")), "a failed build must not look like a cache entry"


def test_tampered_entries_are_rebuilt_not_loaded(small, sqp_build, cache, tmp_path):
    entry = tmp_path / "c" / sqp_build.directory.name
    shutil.copytree(sqp_build.directory, entry)
    assert validate_entry(entry)[0] is not None
    so = entry / sqp_build.so_path.name
    blob = bytearray(so.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    so.write_bytes(bytes(blob))
    meta, why = validate_entry(entry)
    assert meta is None and "does not match its recorded SHA-256" in why
    from lac_casadi.codegen.build import BuildInfo
    from lac_casadi.codegen.solver_lib import _checked_library

    with pytest.raises(BuildError, match="refusing to load"):
        _checked_library(BuildInfo(sqp_build.name, "sqp", entry, so, sqp_build.meta, True, 0.0))
    rebuilt = generate(small, "sqp", SolverOptions(), out=entry.parent, progress=False, log=False)
    assert not rebuilt.reused and validate_entry(rebuilt.directory)[0] is not None
    # a meta.json edited by hand (or half written) is just as untrusted
    meta_path = rebuilt.directory / "meta.json"
    meta_path.write_text(meta_path.read_text()[:-20])
    assert validate_entry(rebuilt.directory)[0] is None
    (rebuilt.directory / "meta.json").unlink()
    assert "incomplete" in validate_entry(rebuilt.directory)[1]


# --- the cache folder -----------------------------------------------------------------


def test_cache_env_moves_the_cache(small, sqp_build, tmp_path, monkeypatch):
    """Without ``out``, the cache is $LAC_CASADI_CACHE (else generated/ under the current folder)."""
    moved = tmp_path / "elsewhere"
    shutil.copytree(sqp_build.directory, moved / sqp_build.directory.name)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.setenv("LAC_CASADI_CACHE", str(moved))
    again = generate(small, "sqp", SolverOptions(), progress=False, log=False)
    assert again.reused and again.directory == moved / sqp_build.directory.name
    assert lookup(small, "sqp") == again.directory and lookup_generated(small, "sqp")
    assert not (work / "generated").exists(), "nothing is written to the default folder"
    monkeypatch.delenv("LAC_CASADI_CACHE")
    assert lookup(small, "sqp") is None and not lookup_generated(small, "sqp"), "generated/ is empty"


# --- one factory ----------------------------------------------------------------------


def test_registry_tables_name_every_kind_and_mode():
    assert set(SOLVER_KINDS) == {"gn", "gn-rti", "sqp", "rti", "ipopt", "slsqp", "slsqp-fd", "fatrop", "sqp-hpipm"}
    # the library peers solve the horizon NLP in-process only
    assert all(
        SOLVER_KINDS[k].formulations == ("horizon",) and not SOLVER_KINDS[k].generated for k in ("fatrop", "sqp-hpipm")
    )
    assert set(MODE_KINDS) == {"none", "sequential", "horizon", "rti", "mink"}
    assert GENERATED_KIND == {"horizon": "gn", "rti": "gn-rti"}
    assert kind_for_mode("horizon", generated=True) == "gn" and kind_for_mode("horizon", generated=False) == "sqp"
    from lac_casadi.sim.settings import RunSettings

    assert kind_for_mode("rti", generated=False) == "rti"
    # the table names the kind a sequential run actually uses
    assert kind_for_mode("sequential", generated=False) == RunSettings().sequential_method
    with pytest.raises(InputError, match="unknown run mode 'horizn'.*Did you mean 'horizon'"):
        kind_for_mode("horizn", generated=True)
    with pytest.raises(InputError, match="run mode 'none' plans with no generated solver kind"):
        kind_for_mode("none", generated=True)


def test_make_solver_makes_every_kind_behind_one_interface(small, sqp_build):
    cache = sqp_build.directory.parent
    in_process = make_solver(small, "sqp")
    assert in_process.build is None and in_process.label == "sqp" and isinstance(in_process.backend, Backend)
    generated = make_solver(small, "sqp", generated=True, generated_dir=cache, progress=False, log=False)
    assert generated.build.reused and generated.build.directory == sqp_build.directory
    assert generated.label == "sqp-generated" and isinstance(generated.backend, Backend)
    # the old signatures: positional formulation and options, out=
    old = load_solver(small, "sqp", SolverOptions(), out=cache, progress=False, log=False)
    assert old.build.directory == sqp_build.directory
    from lac_casadi.codegen import make_solver as codegen_make_solver

    assert codegen_make_solver(small, "slsqp", "sequential", SolverOptions()).formulation == "sequential"
    assert codegen_make_solver(small, "sqp", "horizon", None, generated=True, out=cache, log=False).build.reused
    req = hold_request(small, mirrored(HOME))
    a, b = generated.solve(req), in_process.solve(req)
    assert a.success and b.success and np.abs(a.q_traj - b.q_traj).max() < 1e-6


@pytest.mark.parametrize(
    "kind, kwargs, message",
    [
        ("sqpp", {}, r"unknown solver kind 'sqpp'.*Did you mean 'sqp'"),
        ("slsqp", {"generated": True}, "solver kind 'slsqp' has no generated solver; the generated kinds are: gn"),
        ("gn", {"generated": False}, "solver kind 'gn' exists only as generated C"),
        ("gn", {"formulation": "sequential"}, "solver kind 'gn' solves the horizon formulation, not 'sequential'"),
        ("sqp", {"generated": True, "formulation": "sequential"}, "generated solvers cover the horizon formulation"),
        ("sqp", {"generated_dir": "a", "out": "b"}, "give the cache folder once"),
    ],
)
def test_make_solver_refuses_what_no_kind_has(small, kind, kwargs, message):
    with pytest.raises(InputError, match=message):
        make_solver(small, kind, **kwargs)
