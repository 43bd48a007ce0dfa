"""The benchmark scripts run end to end in quick mode and write results with numbers.

No timing assertions (shared, noisy machines): only that each script exits 0 and its JSON holds finite
numbers where the README reads them. `gradients_scans.py --quick` is compile-bound (several minutes on 2
cores), so it is in the slow tier.
"""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(script, tmp_path, timeout):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--quick", "--out", str(tmp_path)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    name = script.removesuffix(".py")
    data = json.loads((tmp_path / f"{name}_quick.json").read_text())
    assert data["quick"] is True
    m = data["machine"]
    assert m["cpu_count"] >= 1 and len(m["loadavg"]) == 3 and m["thread_env"]["OPENBLAS_NUM_THREADS"] == "1"
    assert m["versions"]["jax"] and m["versions"]["numpy"] and m["versions"]["scipy"]
    return data


def _num(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def test_rop_accuracy_quick(tmp_path):
    d = _run("rop_accuracy.py", tmp_path, 600)
    assert (tmp_path / "rop_accuracy_quick.png").stat().st_size > 0
    runs = d["runs"]
    fams = {r["family"] for r in runs}
    assert {"rhjax rk4", "rhjax rodas4", "scipy LSODA", "numba rk4"} <= fams
    rodas4 = [r for r in runs if r["family"] == "rhjax rodas4" and "polish" not in r]  # the scenes' default path
    assert rodas4 and all(r.get("converged") and r["error"] < 1e-6 for r in rodas4), rodas4  # same equilibrium
    ok = [r for r in runs if r.get("converged") and "error" in r]
    assert len(ok) >= 5 and all(_num(r["error"]) and _num(r["run_s"]) for r in ok)
    # the reference is a Newton-polished equilibrium; rhjax's default RK4 lands on the same pattern
    assert d["reference"]["residual"] <= 1e-12
    assert d["matched_accuracy"]["default_error"] < 1e-2
    assert any(r["status"] == "StabilityError" for r in runs)  # the dt beyond the limit is refused
    for k in ("rhjax_fori_us", "numba_us", "ratio_fori_vs_numba", "agree_maxdiff"):
        assert _num(d["per_step"][k])
    assert d["per_step"]["agree_maxdiff"] < 1e-8  # same equations, same steps
    for k in ("rhjax_batched_cs_per_s", "numba_single_cs_per_s", "ratio_batched_vs_numba"):
        assert _num(d["batched"][k])
    assert d["batched"]["batch"] >= 64 and d["batched"]["member_vs_single_maxdiff"] < 1e-10


@pytest.mark.slow  # ~50 s; the shell solver itself is covered by the default tier
def test_shell_accuracy_quick(tmp_path):
    d = _run("shell_accuracy.py", tmp_path, 900)
    rows = d["mesh_sweep"]
    assert rows and all(_num(r[k]) for r in rows for k in ("w_centre", "alignment", "total_s", "assembly_s",
                                                            "factorisation_s", "floor_s", "ratio_total_vs_floor"))
    # (no `converged` column: `solve_shell` raises `ConvergenceError` instead of returning an unconverged row)
    assert any(r["status"] == "ok" and _num(r["err_w"]) for r in d["tolerance_sweep"]["rows"])
    assert d["float32"]["supported"] is False  # reported, not silently run in float64


@pytest.mark.slow
def test_gradients_scans_quick(tmp_path):
    d = _run("gradients_scans.py", tmp_path, 1800)
    g = d["gradient"]
    assert _num(g["forward_s"]) and _num(g["value_and_grad_s"]) and _num(g["value_and_grad_over_forward"])
    assert all(_num(r["points_per_s"]) and r["converged"] == r["batch"] for r in d["scan_batch"])
    t = d["threshold"]
    assert t["newton"]["converged"] and t["bisection"]["converged"] and t["agreement"] < 1e-5


@pytest.mark.slow  # four fresh processes that compile the wall's programs: ~3-5 min
def test_first_result_quick(tmp_path):
    d = _run("first_result.py", tmp_path, 1800)
    rows = {(r["solver"], r["cache"]): r for r in d["rows"]}
    assert set(rows) == {(s, c) for s in ("auto", "dense") for c in ("cold", "warm")}
    assert all(_num(r[k]) for r in rows.values() for k in ("first_alignment_s", "first_gradient_s", "warm_alignment_s"))
    assert rows["dense", "warm"]["solver_ran"] == "dense" and rows["auto", "warm"]["solver_ran"] in ("pardiso", "superlu")
    r = d["ratios"]["h=4"]
    assert r["alignment_difference"] < 1e-12 and r["gradient_relative_difference"] < 1e-8


def test_rop_controller_check_quick(tmp_path):
    """fig2a with Rodas4's default step control lands on the tight reference (rtol 1e-6 from a 0.01 s start)."""
    d = _run("rop_controller_check.py", tmp_path, 300)
    (row,) = d["rows"]
    assert row["case"] == "fig2a" and row["converged"] and row["polished"] and row["max_growth"] < 0
    assert _num(row["distance"]) and row["distance"] <= 1e-10 and d["max_distance"] == row["distance"]
    assert 0 < row["steps"] < row["reference_steps"] and row["factorizations"] >= row["steps"]
