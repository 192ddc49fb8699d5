"""The benchmark scripts (benchmarks/): their functions run at toy sizes, and their reference
evaluators (numpy, the interpreter) agree with the nodes. Timings are not checked."""

import importlib
import os
import subprocess
import sys

import numpy as np
import pytest
from csg_random import PRIMITIVES, random_primitive

import sdfcsg as sc
from sdfcsg.backend import Array3f


def _bench():
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
    return importlib.import_module("bench_perf")


def test_benchmark_functions_run_at_toy_size():
    B = _bench()
    toy = {"ns": (1, 4), "res": 24, "points": 1 << 12, "repeats": 1, "warmup": 0, "resolutions": (16, 24),
           "growth_n": 4, "edit_n": 4, "first_n": 4, "diff_n": 4}
    res = B.run(toy, sections=("eval", "render", "edit", "growth", "diff"), log=lambda m: None)
    assert set(res["eval"]) == {1, 4} and res["eval"][4]["pruned_equal"]
    assert res["render"][4]["triangles"] > 0 and res["render"][4]["depth_ratio"] > 0
    assert res["edit"]["sdf_full_s"] > 0 and res["edit"]["mesh_depth_s"] > 0
    assert res["growth"]["per_n"][4]["steps_per_ray"] > 0
    assert res["diff"]["grad_finite"] and res["diff"]["grads_agree"] and len(res["diff"]["kernels_per_step"]) == 3
    assert all("ok" in t for t in res["targets"])
    B.print_report(res)


@pytest.mark.slow
def test_benchmark_first_image_subprocesses_run():
    r = _bench().bench_first(2, 16)
    assert r["sdf_cold_s"] > 0 and r["mesh_warm_s"] > 0


def test_numpy_reference_matches_drjit(rng):
    B = _bench()
    body = B.make_body(12, seed=2)
    lo, hi = body.bounds()
    P = rng.uniform(lo, hi, size=(5000, 3)).astype(np.float32)
    np.testing.assert_allclose(B.numpy_sdf(body, P), body.sdf(P), rtol=1e-5, atol=1e-5)
    assert B.count_primitives(body) == 12


def test_benchmark_interpreter_matches_the_nodes(rng):
    """bench_interp's interpreted evaluation (the measured alternative to inlined kernels) gives
    the nodes' own values for every primitive type and hard boolean, and refuses other nodes."""
    _bench()  # (puts benchmarks/ on the path)
    interp = importlib.import_module("bench_interp")
    prims = [random_primitive(rng, kind) for kind in PRIMITIVES] + [sc.plane((0.3, 0.1, 1.0), 0.2)]
    body = sc.union(sc.intersection(prims[0], prims[1], prims[2]) - prims[3], *prims[4:])
    prog = interp.Program(body)
    assert prog.count == 2 * len(prims) - 1 and set(prog.types) == {type(p) for p in prims}
    lo, hi = np.full(3, -1.5), np.full(3, 1.5)
    P = rng.uniform(lo, hi, size=(4096, 3)).astype(np.float32)
    got = np.asarray(prog(Array3f(P.T.copy())))
    np.testing.assert_allclose(got, body.sdf(P), rtol=1e-6, atol=1e-6)
    with pytest.raises(TypeError, match="'Translate' is not interpreted"):
        interp.Program(prims[0].translate((1.0, 0.0, 0.0)))


def test_benchmark_tape_measures_at_toy_size():
    """bench_tape's measurement of one N runs, and its tape values are the inlined ones."""
    _bench()  # (puts benchmarks/ on the path)
    r = importlib.import_module("bench_tape").one(4, 10, 1, rays=16)
    assert r["primitives"] == 4 and r["instructions"] >= 4 and r["max_abs_diff"] == 0.0
    assert r["tape_new_structure"]["kernels"] >= 1 and r["inlined_eval_s"] > 0 and r["tape_eval_s"] > 0
    assert r["trace"]["hits"] > 0 and r["trace"]["hits_differ"] == 0 and r["trace"]["tape_s"] > 0
    # The grid tape: exact below its margin, never above the exact values, the same hits.
    assert r["grid_max_abs_diff_below_margin"] == 0.0 and r["grid_above_exact"] == 0 and r["grid_eval_s"] > 0
    assert r["grid"]["cells"] >= 1 and r["trace"]["grid_hits_differ"] == 0 and r["trace"]["grid_s"] > 0


def test_benchmark_large_measures_at_toy_size():
    """bench_large's run of one (N, configuration) measures the frames of both paths and memory."""
    _bench()
    r = importlib.import_module("bench_large").one(4, 16, 1, {"max_steps": 64}, mesh=True, avx2=False)
    assert r["n"] == 4 and r["triangles"] > 0 and r["peak_rss_mb"] > 0
    assert 0 < r["build_s"] < r["first_from_construction_s"] and r["frame_s"] > 0 and r["mesh_s"] > 0
    with pytest.raises(SystemExit):
        importlib.import_module("bench_large").main(["--config", "nojson"])


def test_avx2_code_generation_on_any_cpu(tmp_path):
    """``llvm_target.force_avx2`` (the benchmarks' ``--avx2``) switches the LLVM backend to AVX2
    code of width 8, and kernels then still compute the same values (a fresh process: the target
    stays for the whole process)."""
    code = ("import sys; sys.path.insert(0, 'benchmarks'); import sdfcsg as sc, numpy as np; "
            "from llvm_target import force_avx2; w = force_avx2(); "
            "d = sc.sphere(1.0).sdf(np.array([[0.0, 0, 0], [2.0, 0, 0]], np.float32)); print(w, d.tolist())")
    env = {**os.environ, "DRJIT_CACHE_DIR": str(tmp_path)}
    root = os.path.join(os.path.dirname(__file__), "..")
    r = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split()[0] == "8" and r.stdout.strip().endswith("[-1.0, 1.0]")


def test_committed_tables_are_generated_from_results():
    """The tables of README.md and benchmarks/README.md are what ``benchmarks/tables.py`` makes of
    the tracked results.json (run ``python benchmarks/tables.py`` after ``--write-results``)."""
    _bench()  # (puts benchmarks/ on the path)
    tables = importlib.import_module("tables")
    generated = tables.generate(tables.load())
    for path, names in tables.FILES.items():
        text = open(path, encoding="utf-8").read()
        for name in names:
            assert f"<!-- tables:{name} begin -->\n\n{generated[name]}\n\n<!-- tables:{name} end -->" in text, \
                f"{os.path.relpath(path)}: table {name!r} differs from results.json; run python benchmarks/tables.py"
    assert tables.stale() == []
