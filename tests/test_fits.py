"""The fit scripts run in quick mode and print sensible numbers (subprocess; slow: each compiles its own), and
refuse a bad argument before computing anything (fast: nothing is built)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(name, tmp_path, *extra):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    p = subprocess.run([sys.executable, str(ROOT / "fits" / f"{name}.py"), "--quick", "--out", str(tmp_path), *extra],
                       capture_output=True, text=True, env=env, timeout=1200)
    assert p.returncode == 0, p.stderr[-3000:]
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    assert (tmp_path / f"{name}.h5").exists() and (tmp_path / f"{name}.png").exists()
    return json.loads(line[len("RESULT "):])


@pytest.mark.slow
def test_threshold_curve_quick(tmp_path):
    r = _run("threshold_curve", tmp_path)
    assert r["P_star_uniform"][-1] == pytest.approx(1.0, abs=1e-9)  # E ratio 1 needs no extra pressure
    assert r["P_star_uniform"][0] > r["P_star_uniform"][1] > 1.0
    assert r["P_star_uniform"][1] == pytest.approx(r["bisection_P_star_0.8"], abs=1e-8)
    assert max(r["solves_uniform"]) < r["bisection_solves"]


@pytest.mark.slow
def test_rop_patch_position_quick(tmp_path):
    r = _run("rop_patch_position", tmp_path)
    # within 1e-3 of the width in the quick run's 30 steps (it stopped 0.063 short with optax's default Adam)
    assert r["converged"] and abs(r["error"]) <= 1e-3 * 3.2 and r["s_in"] < 0.25


@pytest.mark.slow
def test_inverse_stress_quick(tmp_path):
    r = _run("inverse_stress", tmp_path)
    assert max(r["rel_error"]) < 0.05
    assert r["loss"] < 1.1 * r["noise_floor"]


@pytest.mark.slow
def test_modulus_map_quick(tmp_path):
    r = _run("modulus_map", tmp_path)
    assert r["centre_fit"] < -3 * r["centre_se"] and abs(r["centre_fit"] - r["centre_truth"]) <= 2 * r["centre_se"]
    import h5py

    with h5py.File(tmp_path / "modulus_map.h5") as f:
        assert f.attrs["kind"] == "fit_modulus_map" and f["log_modulus"].shape == f["log_modulus_truth"].shape
        assert f.attrs["smooth"] == r["smooth"] > 0 and not f.attrs["fit_pressure"]  # the default β, described
        assert f["prior_precision"].shape == f["roughness"].shape == (29, 29)


@pytest.mark.slow
def test_modulus_map_quick_fit_pressure(tmp_path):
    """`--fit-pressure`: the fitted P ratio ± SE and its correlation with the map at the centre reach the RESULT
    line and the HDF5 attrs (the trade-off: strongly negative, fits/README.md)."""
    r = _run("modulus_map", tmp_path, "--fit-pressure")
    assert r["fit_pressure"] and 1.0 < r["P_ratio_fit"] < 2.5 and r["P_ratio_se"] > 0
    assert r["corr_log_P_centre_map"] < -0.7
    import h5py

    with h5py.File(tmp_path / "modulus_map.h5") as f:
        assert f.attrs["fit_pressure"] and f.attrs["P_ratio_fit"] == r["P_ratio_fit"]
        assert f.attrs["P_ratio_se"] == r["P_ratio_se"] and "P_ratio fitted" in f.attrs["truth_columns"]
        assert f["prior_precision"].shape == (30, 30) and not f["prior_precision"][29].any()


@pytest.mark.slow
@pytest.mark.parametrize("option", [("--smooth", "-0.1"), ("--scan-smooth", "0.1", "-1"), ("--prior", "-1")])
def test_modulus_map_refuses_a_negative_prior_before_building_anything(tmp_path, option):
    """A negative β (also one in the scan list) or α stops the script with a ParameterError naming it, before
    the wall is built."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    p = subprocess.run([sys.executable, str(ROOT / "fits" / "modulus_map.py"), "--quick", "--out", str(tmp_path),
                        *option], capture_output=True, text=True, env=env, timeout=300)
    name = option[0].lstrip("-").replace("scan-", "")
    assert p.returncode != 0 and "ParameterError" in p.stderr and f"'{name}'" in p.stderr, p.stderr[-2000:]
    assert "mesh h=" not in p.stdout  # refused before the wall was built


@pytest.mark.slow
def test_coupling_strength_quick(tmp_path):
    """The end-to-end auxin → ROP → wall Newton reaches its level, and the scanned curve crosses that level
    where the Newton says (between the two curve points that bracket P*)."""
    import h5py
    import numpy as np

    r = _run("coupling_strength", tmp_path)
    assert r["converged"] and r["iterations"] < 30
    with h5py.File(tmp_path / "coupling_strength.h5") as f:
        assert f.attrs["kind"] == "coupling_strength"
        assert abs(f["newton/alignment"][-1] - r["level"]) <= 1e-8
        P, a = f["curve/P_ratio"][()], f["curve/alignment"][()] - r["level"]
    k = np.searchsorted(P, r["P_star"])
    assert 0 < k < P.size and a[k - 1] * a[k] <= 0, (P, a, r["P_star"])


@pytest.mark.slow
def test_identifiability_quick(tmp_path):
    """The identifiability map: at ≥ 80 % of the grid positive standard errors and E–P correlations in [−1, 1],
    with the radius fitted and with it known."""
    import numpy as np

    r = _run("identifiability", tmp_path)
    rho, se = np.array(r["rho_EP"], float), np.array(r["se_logE"], float)
    done = np.isfinite(rho)
    assert done.sum() >= 0.8 * done.size
    assert np.all(np.abs(rho[done]) <= 1.0) and np.all(se[done] > 0)
    rho_known = np.array(r["rho_EP_Rknown"], float)
    assert np.all(np.isfinite(rho_known[done]))


@pytest.mark.parametrize("name, option, message", [
    # ran the whole fit (55 s), then a ParameterError traceback with exit 1 and nothing written
    ("orientation_fit", ("--replicates", "1"), "parameter '--replicates' = 1: must be an integer in [2, inf)"),
    # 29 s of compute, then a raw ValueError
    ("coupling_strength", ("--level", "foo"), "parameter '--level' = 'foo': must be 'uniform' or a number in [-1, 1]"),
    # ran, and wrote the bracket's end P_star = 3.99999 as the result with exit 0
    ("coupling_strength", ("--level", "5"), "parameter '--level' = 5: must be in [-1, 1]"),
    ("coupling_strength", ("--E-ratio", "0"), "parameter '--E-ratio' = 0: must be in [0.001, 1000]"),
    # the other fits' options, each checked before the wall is built
    ("modulus_map", ("--smooth", "-0.1"), "parameter '--smooth' = -0.1: must be in [0, inf)"),
    ("inverse_stress", ("--true", "0.7", "-2"), "parameter '--true P_ratio' = -2: must be in [0.001, 1000]"),
    ("rop_patch_position", ("--shift", "inf"), "parameter '--shift' = inf: must be finite, in (-inf, inf)"),
])
def test_a_bad_argument_ends_the_script_with_one_line_and_exit_2(tmp_path, name, option, message):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, str(ROOT / "fits" / f"{name}.py"), "--quick", "--out", str(out), *option],
                       capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 2, p.stderr[-2000:]
    assert f"{name}.py: error: {message}" in p.stderr.splitlines() and "Traceback" not in p.stderr, p.stderr
    assert "mesh h=" not in p.stdout and not out.exists()  # refused before anything was built or made


def _coupling_strength():
    sys.path.insert(0, str(ROOT / "fits"))
    import coupling_strength  # noqa: PLC0415

    return coupling_strength


@pytest.mark.parametrize("level, root", [(0.5, 2 + np.arctanh(0.5)), (0.99, None), (-0.9, None)])
def test_the_coupling_search_reports_a_level_it_does_not_reach_as_not_converged(level, root):
    """a(P) = tanh(P − 2) on the bracket [1, 4] spans (−0.76, 0.96): a level outside that has no root, and the
    search, which ends at the bracket's end, must not give that end as P*."""
    cs = _coupling_strength()
    P, converged, hist, _ = cs.find_level(lambda P: (np.tanh(P - 2), 1 / np.cosh(P - 2) ** 2, None), level,
                                          log=lambda *a: None)
    if root is None:
        assert not converged and np.isnan(P)
        assert min(abs(hist[-1][0] - b) for b in cs.BRACKET) < 1e-3  # where the old script reported "P*"
    else:
        assert converged and P == pytest.approx(root, abs=1e-9) and P == hist[-1][0]


@pytest.mark.slow
def test_coupling_strength_without_a_root_exits_1_and_writes_no_threshold(tmp_path):
    """A level in [-1, 1] that the coupled alignment does not reach for P_ratio in [1, 4] (0.9; it is ~0.02 at
    P 1.5): the run writes its search, with P_star NaN and converged false, says so on stderr and exits 1."""
    import h5py

    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    p = subprocess.run([sys.executable, str(ROOT / "fits" / "coupling_strength.py"), "--quick", "--out", str(tmp_path),
                        "--level", "0.9"], capture_output=True, text=True, env=env, timeout=1200)
    assert p.returncode == 1, p.stderr[-3000:]
    assert "coupling_strength.py: warning: no threshold pressure ratio found in (1.0, 4.0)" in p.stderr
    r = json.loads([ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")][-1][len("RESULT "):])
    assert r["P_star"] is None and r["converged"] is False
    with h5py.File(tmp_path / "coupling_strength.h5") as f:
        assert np.isnan(f.attrs["P_star"]) and not f.attrs["converged"]
        assert f["newton/P_ratio"].size > 0
