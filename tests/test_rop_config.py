"""Any configuration of the ROP model: a rectangle of any size, auxin as a function of position, boundary loss per
side of the outline, and the documented Payne–Grierson (Breña-Medina Set A) example through public names."""

import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from rhjax import RopParams, cell_mesh, solve_rop
from rhjax.mesh.cell import outline_sides
from rhjax.rop import rop_system, rop_vector_field


def test_outline_sides_and_boundary_loss_per_side():
    mesh = cell_mesh(n_compartments=60, aspect=2.5, width=20.0)
    sides = outline_sides(mesh)
    union = sides["basal"] | sides["apical"] | sides["lower"] | sides["upper"]
    assert np.array_equal(union, mesh.boundary) and all(s.sum() >= 3 for s in sides.values())
    x = mesh.centroids[:, 0]
    assert x[sides["basal"]].max() < x[sides["apical"]].min()
    # the loss p acts only where the weight is: a lower-side loss changes the field there and nowhere else
    y = (jnp.ones(mesh.n), jnp.ones(mesh.n))
    full = rop_vector_field(0.0, y, rop_system(mesh, 1.0, RopParams()))
    lower = rop_vector_field(0.0, y, rop_system(mesh, 1.0, RopParams(), boundary=sides["lower"]))
    changed = np.abs(np.asarray(full[0] - lower[0])) > 0
    assert np.array_equal(changed, mesh.boundary & ~sides["lower"])


def test_auxin_as_a_function_of_position():
    mesh = cell_mesh(n_compartments=40, aspect=2.0)
    f = lambda x, y: 1.1 + 0.2 * np.exp(-1.5 * x / mesh.length)  # noqa: E731
    a = solve_rop(mesh, f, t_max=5.0, polish=False)
    b = solve_rop(mesh, f(mesh.centroids[:, 0], mesh.centroids[:, 1]), t_max=5.0, polish=False)
    assert float(jnp.max(jnp.abs(a.Ra - b.Ra))) == 0.0


def test_payne_grierson_example():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "fits"))
    try:
        import payne_grierson as pg
    finally:
        sys.path.pop(0)
    mesh, sol = pg.payne_grierson(n_compartments=120)
    assert (mesh.length, mesh.width) == pytest.approx((50.0, 20.0))
    assert sol.converged and sol.polished and sol.max_growth < 0
    # a spot forms at the high-auxin (basal) end (on this coarse mesh a second one at x/L ≈ 0.44)
    from rhjax.analysis.peaks import find_peaks

    x = mesh.centroids[find_peaks(mesh, sol.Ra), 0] / mesh.length
    assert x.min() < 0.1 and float(jnp.max(sol.Ra)) > 10 * float(jnp.min(sol.Ra))
