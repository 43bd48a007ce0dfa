"""The paper's outcomes (Krupinski et al. 2016 §3.2-3.3, Figs 3-4) on the 20 × 20 × 0.5 µm patch.

E = 100 MPa, ν = 0.2, turgor 0.2 MPa (load 0.2 − 1 atm), default patch mesh (h = 1, R = 2.5 µm).
"""

import time

import numpy as np
import pytest

from rhjax.shell.stress import radial_alignment
from rhjax.scenes.shell import radial_alignment_uniform
from rhjax.shell import ShellMaterial, membrane_stresses, pressure_load, shell_system, solve_shell
from rhjax.mesh.wall import patch_mesh, rect_wall_mesh


@pytest.fixture(scope="module")
def scenes():
    mesh = patch_mesh()
    base = ShellMaterial(100.0, 0.2, 0.5)
    load = pressure_load(mesh, 0.2)
    out = {}
    a_u, sol_u = radial_alignment_uniform(mesh, base, load)
    out["uniform"] = (a_u, sol_u, base, load)
    for name, e_patch, ratio in [("soft", 70.0, None), ("stiff", 130.0, None), ("pressure", None, 2.0),
                                 ("stiff+pressure", 130.0, 2.0)]:
        mat = ShellMaterial.with_patch(mesh, 100.0, e_patch, 0.2, 0.5)
        ld = pressure_load(mesh, 0.2, patch_ratio=ratio) if ratio else load
        t0 = time.perf_counter()
        sol = solve_shell(mesh, mat, ld)
        out[name] = (radial_alignment(mesh, sol, mat), sol, mat, ld, time.perf_counter() - t0)
    return mesh, out


def test_uniform_scene_is_conservative_and_patch_free(scenes):
    mesh, out = scenes
    _, sol, mat, load = out["uniform"]
    assert mat.is_uniform and np.ndim(load.p) == 0 and not load.follower
    assert sol.load_path == "conservative"
    assert out["pressure"][1].load_path == "follower"
    assert ("ratio_of", "turgor") in out["pressure"][3].info


def test_soft_patch_circumferential(scenes):  # Fig 3B
    _, out = scenes
    assert out["soft"][0] < out["uniform"][0] and out["soft"][0] < 0


def test_stiff_patch_radial(scenes):  # Figs 3C, 3E
    _, out = scenes
    assert out["stiff"][0] > out["uniform"][0]


def test_pressure_patch_more_radial(scenes):  # Fig 4A
    _, out = scenes
    assert out["pressure"][0] > out["uniform"][0]


def test_stiff_and_pressure_more_radial_than_stiff(scenes):  # Fig 4C
    _, out = scenes
    assert out["stiff+pressure"][0] > out["stiff"][0]


def test_soft_bulges_stiff_flattens(scenes):  # Fig 3D
    mesh, out = scenes
    wc = {k: float(np.asarray(v[1].x)[np.argmin(np.hypot(*mesh.nodes.T)), 2]) for k, v in out.items()}
    assert wc["soft"] > wc["uniform"] > wc["stiff"]


def test_default_solve_converges_in_few_newton_steps(scenes):
    """The default patch converges from the membrane guess without load continuation. Its wall time is
    measured in benchmarks/shell_accuracy.py, not asserted here (shared machines are noisy)."""
    _, out = scenes
    sol = out["stiff"][1]
    assert sol.iterations <= 10 and sol.load_steps == 1


def test_rect_wall_first_principal_across_long_axis():  # Fig 3A
    mesh = rect_wall_mesh(80.0, 20.0, h=2.5)
    mat = ShellMaterial(100.0, 0.2, 0.5)
    sol = solve_shell(mesh, mat, pressure_load(mesh, 0.2))
    st = membrane_stresses(shell_system(mesh), sol.x, mat)
    d1 = np.asarray(st.sigma_directions[:, 0])
    c = mesh.centroids
    central = np.abs(c[:, 0]) < 30.0
    across = np.abs(d1[central, 1]) > np.abs(d1[central, 0])
    assert across.mean() > 0.8
