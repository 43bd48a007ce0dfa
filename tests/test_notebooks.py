"""The notebooks run top to bottom (quick mode) and their key numbers are checked, not just "it ran"."""

import os
import re
from pathlib import Path

import nbformat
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


def test_wall_notebook(tmp_path):
    r = _execute("02_wall_mechanics.ipynb", tmp_path)
    assert r["alignment_soft"] < 0 < r["alignment_uniform"] < r["alignment_stiff"]
    assert r["alignment_pressure"] > r["alignment_uniform"]
    assert r["bulge_soft_minus_uniform"] > 0 and r["flatten_uniform_minus_stiff"] > 0
    assert r["eigen_vs_metric_gap"] < 5e-3


def test_accuracy_notebook(tmp_path):
    r = _execute("04_accuracy_vs_cost.ipynb", tmp_path)
    assert 3.5 < r["rk4_observed_order"] < 5.0
    assert r["rk4_dt_limit"] > 0
    assert r["alignment_change_last_refinement"] < 0.02


def test_tradeoff_notebook(tmp_path):
    r = _execute("03_tradeoff.ipynb", tmp_path)
    assert r["dalign_dP_rel_error"] < 1e-5
    assert 1.2 < r["P_star_E0.7"] < 4.0
    assert r["threshold_points"] == 2 and r["P_star_decreases_with_E"] == 1.0
    assert r["scan_points_done"] == 9


def test_coupled_notebook(tmp_path):
    r = _execute("05_coupled.ipynb", tmp_path)
    assert r["coupled_alignment_soft"] < 0
    assert -40 < r["coupled_patch_x_um"] < -10  # basal half of the 80 µm wall (x = -40 is basal)
    assert r["dalign_dE_ratio"] > 0  # stiffening the coupled patch makes it more radial
