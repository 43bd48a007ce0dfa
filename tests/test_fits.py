"""The fit scripts run in quick mode and print sensible numbers (subprocess; slow: each compiles its own)."""

import json
import os
import subprocess
import sys
from pathlib import Path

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
    assert abs(r["error"]) < 0.1 and r["s_in"] < 0.25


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
