"""The notebooks run top to bottom (quick mode) and their key numbers are checked, not just "it ran"."""

import os
import re
from pathlib import Path

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"


def _execute(name, tmp_path):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    os.environ["RHJAX_QUICK"] = "1"
    try:
        NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    finally:
        os.environ.pop("RHJAX_QUICK", None)
    results = {}
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            for m in re.finditer(r"RESULT (\S+) = (\S+)", out.get("text", "")):
                results[m.group(1)] = float(m.group(2))
    return results


def test_rop_notebook(tmp_path):
    r = _execute("01_rop_model.ipynb", tmp_path)
    assert r["n_compartments"] == 286
    assert r["area_error"] < 1e-9
    assert 0.15 < r["auxin_gradient"] < 0.25
    assert r["gradient_at_D1_over_D10"] > 3  # slower auxin diffusion, steeper gradient
    assert r["dgradient_dD_a"] < 0
    assert 0.0 <= r["rop_peak_axial_snapshot"] < 0.4  # the patch forms basally, where auxin is high (0.23 measured)
    # each snapshot is the RK4 trajectory at its time (within one step), not the polished equilibrium: with the
    # default polish the 1500 s segment handed over to Newton earlier and returned the equilibrium
    assert r["snapshot_time_error"] < 0.1
    assert r["snapshot_min_change"] > 0.1
    assert 0.4 < r["peak_axial_A1.3"] < 0.7  # constant auxin: the peak is no longer basal (0.56 measured)


def test_wall_notebook(tmp_path):
    r = _execute("02_wall_mechanics.ipynb", tmp_path)
    assert r["alignment_soft"] < 0 < r["alignment_uniform"] < r["alignment_stiff"]
    assert r["alignment_pressure"] > r["alignment_uniform"]
    assert r["bulge_soft_minus_uniform"] > 0 and r["flatten_uniform_minus_stiff"] > 0
    assert r["eigen_vs_metric_gap"] < 5e-3


def test_accuracy_notebook(tmp_path):
    r = _execute("04_accuracy_vs_cost.ipynb", tmp_path)
    assert 3.5 < r["rk4_observed_order"] < 5.0
    assert r["rk4_dt_limit"] == pytest.approx(_rk4_dt_limit_on_host(), rel=1e-9)  # printed to 10 digits
    assert r["alignment_change_last_refinement"] < 0.02


def _rk4_dt_limit_on_host():
    """The RK4 step limit the accuracy notebook should print, 2.785/λ (the real-axis stability bound of classical
    RK4, written here), for its state: the default cell, auxin equilibrium and `initial_state`. λ is the
    Gershgorin-type bound `rop_lambda_max` documents (D·λ_max(−Δ) plus the row sums of |∂reaction/∂y| of the local
    2×2 blocks), rebuilt on the host from the dense autodiff Jacobian: −Δ from its off-diagonal entries over D1
    (Laplacian rows sum to zero), the reaction blocks from what remains. Checked also against the true spectral
    radius ρ(J): the limit is safe (≤ 2.785/ρ) and within 1 % of it (measured λ/ρ = 1.0010; dt = 0.0612280147 s).

    Found by a mutation audit: the test only asserted `rk4_dt_limit > 0`, which is always true."""
    from rhjax import AuxinParams, RopParams, auxin_equilibrium, cell_mesh
    from rhjax.rop import initial_state, rop_system
    from rhjax.rop.model import rop_jacobian

    mesh = cell_mesh()
    A = auxin_equilibrium(mesh, AuxinParams())
    params = RopParams()
    system = rop_system(mesh, A, params)
    J = np.asarray(rop_jacobian(system, initial_state(mesh, A, params)))
    N, D1, D2 = mesh.n, float(params.D1), float(params.D2)
    Jaa, Jai, Jia, Jii = J[:N, :N], J[:N, N:], J[N:, :N], J[N:, N:]
    offdiag = lambda M: M - np.diag(np.diag(M))  # noqa: E731
    assert not offdiag(Jai).any() and not offdiag(Jia).any()  # the reaction is local
    lap = offdiag(Jaa) / D1
    np.testing.assert_allclose(offdiag(Jii) / D2, lap, rtol=0, atol=1e-12 * np.abs(lap).max())
    lap -= np.diag(lap.sum(axis=1))
    lam_lap = np.max(np.linalg.eigvals(-lap).real)  # −Δ is similar to a symmetric matrix
    row_a = np.abs(np.diag(Jaa) - D1 * np.diag(lap)) + np.abs(np.diag(Jai))
    row_i = np.abs(np.diag(Jia)) + np.abs(np.diag(Jii) - D2 * np.diag(lap))
    lam = max(np.max(D1 * lam_lap + row_a), np.max(D2 * lam_lap + row_i))
    rho = np.max(np.abs(np.linalg.eigvals(J)))
    assert 1.0 <= lam / rho < 1.01, (lam, rho)
    return 2.785 / lam


def test_tradeoff_notebook(tmp_path):
    r = _execute("03_tradeoff.ipynb", tmp_path)
    assert r["dalign_dP_rel_error"] < 1e-5
    assert 1.2 < r["P_star_E0.7"] < 4.0
    assert r["threshold_points"] == 2 and r["P_star_decreases_with_E"] == 1.0
    assert r["scan_points_done"] == 9
    assert r["P_star_newton_minus_bisection"] < 1e-9  # within the bisection's xtol
    assert r["newton_solves"] < r["bisection_solves"]


def test_coupled_notebook(tmp_path):
    r = _execute("05_coupled.ipynb", tmp_path)
    assert r["coupled_alignment_soft"] < 0
    assert -40 < r["coupled_patch_x_um"] < -10  # basal half of the 80 µm wall (x = -40 is basal)
    assert r["dalign_dE_ratio"] > 0  # stiffening the coupled patch makes it more radial
    assert r["coupled_alignment_stiff"] > 0  # a stiffening coupling turns the stress radial
    assert r["coupled_gradient_signs_kept"] == 1.0  # ... while every gradient keeps its sign
