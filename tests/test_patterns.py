import numpy as np
import pytest

from rhjax.rop import AuxinParams, auxin_equilibrium
from rhjax.mesh.cell import cell_mesh
from rhjax.errors import ParameterError
from rhjax.analysis.peaks import find_peaks, peak_prominences, rop_metrics
from rhjax.rop import RopParams, solve_rop


@pytest.fixture(scope="module")
def mesh():
    return cell_mesh()


def _bumps(mesh, centres, heights, sigma=0.6):
    x = mesh.centroids
    u = np.full(mesh.n, 0.1)
    for c, h in zip(centres, heights):
        u += h * np.exp(-np.sum((x - np.asarray(c)) ** 2, axis=1) / (2 * sigma**2))
    return u


def test_find_peaks_counts_distinct_bumps(mesh):
    L, W = mesh.length, mesh.width
    one = _bumps(mesh, [(0.2 * L, 0.5 * W)], [5.0])
    three = _bumps(mesh, [(0.2 * L, 0.5 * W), (0.5 * L, 0.5 * W), (0.8 * L, 0.5 * W)], [5.0, 4.0, 3.0])
    assert find_peaks(mesh, one).size == 1
    idx = find_peaks(mesh, three)
    assert idx.size == 3 and mesh.centroids[idx[0], 0] < 0.3 * L  # highest first
    # a tiny ripple on top of one bump is not a distinct peak
    ripple = one + 1e-3 * np.random.default_rng(0).standard_normal(mesh.n)
    assert find_peaks(mesh, ripple).size == 1
    assert find_peaks(mesh, np.full(mesh.n, 2.0)).size == 0  # flat: "no clear peaks"
    _, prom = peak_prominences(mesh, three)
    assert prom[0] == pytest.approx(three.max() - three.min())
    with pytest.raises(ParameterError):
        find_peaks(mesh, one, prominence=0.0)


def test_metrics_keys(mesh):
    u = _bumps(mesh, [(0.25 * mesh.length, 0.5 * mesh.width)], [5.0])
    met = rop_metrics(mesh, u, u, np.linspace(1.0, 0.8, mesh.n))
    assert set(met) >= {"rop_peaks", "rop_peak_axial", "rop_peak_lateral", "auxin_gradient", "t_equilibrium",
                        "residual", "rop_balance_error"}
    assert met["rop_peaks"] == 1 and abs(met["rop_peak_axial"] - 0.25) < 0.05
    assert met["auxin_gradient"] == pytest.approx(0.2)


@pytest.fixture(scope="module")
def fig2a(mesh):
    A = auxin_equilibrium(mesh, AuxinParams())
    sol = solve_rop(mesh, A)
    return rop_metrics(mesh, sol.Ra, sol.Ri, A, sol, RopParams())


def test_fig2a_one_basal_central_peak(fig2a):
    print("fig2a metrics:", fig2a)  # measured: axial 0.231, lateral 0.538, gradient 0.206
    assert fig2a["rop_peaks"] == 1
    assert fig2a["rop_peak_axial"] < 0.4
    assert 1 / 3 < fig2a["rop_peak_lateral"] < 2 / 3
    assert fig2a["residual"] <= 1e-8
    assert 0.15 < fig2a["auxin_gradient"] < 0.25


def _constant(mesh, level):
    sol = solve_rop(mesh, level, t_max=1e5)
    return rop_metrics(mesh, sol.Ra, sol.Ri, level, sol, RopParams())


@pytest.mark.slow
def test_fig2c_one_peak_further_apical(mesh, fig2a):
    met = _constant(mesh, 1.2)
    print("A=1.2:", met)  # measured: 1 peak, axial 0.530, lateral 0.471
    assert met["rop_peaks"] == 1
    assert met["rop_peak_axial"] > fig2a["rop_peak_axial"] + 0.1


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "model disagreement, no principled geometry/IC fixes it (Table 1 rates kept). On the default 12.8×3.2 cell "
    "(fixed by the ~20 % gradient: g ≈ (L/D_a)/(L/D_a + 1/(s_out·h_sink)), h_sink = one compartment row) A = 1.3 "
    "gives ONE peak on mesh seeds 0,1,2, and so do A = 1.4–2.0 (seed 0), zero-ROP start, 10 %/30 % noise, and "
    "RK4 started from 2- or 3-spike states (all coarsen to one); the 2-spike equilibrium Newton finds is a saddle "
    "(max Re λ ≈ +0.018/s, 3 spikes +0.11/s). Several peaks need cell area ≳ 65 (e.g. 15.4×4.4, 14.1×4.7), where "
    "the one-row sink gives a 27–32 % gradient, the Fig 2A patch sits at 0.30–0.43 of the length, and whether "
    "A = 1.2 gives 1 or 2 peaks and A = 1.3 1 or 2 changes with the mesh seed (the 1→2 transition in A is "
    "narrower than the seed-to-seed spread). Table in the molecular-model report."))
def test_fig2d_several_peaks(mesh):
    met = _constant(mesh, 1.3)
    print("A=1.3:", met)
    assert met["rop_peaks"] >= 2


@pytest.mark.slow
def test_fig2b_report(mesh):
    met = _constant(mesh, 1.1)
    print("A=1.1:", met)  # measured: 1 peak at axial 0.530 (paper: no clear peak), see design.md §1
    assert met["residual"] <= 1e-8
    # the model's outcome, pinned (it differs from the paper's; the report says so)
    assert met["rop_peaks"] == 1 and met["rop_peak_axial"] == pytest.approx(0.53, abs=0.05), met
