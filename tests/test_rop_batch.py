"""`solve_rop_batch`: a vmapped Rodas4 solve over parameter sets, auxin fields and initial states equals the single
solves member by member."""

import jax.numpy as jnp
import numpy as np
import pytest

from rhjax.errors import ParameterError
from rhjax.mesh.cell import cell_mesh
from rhjax.rop import RopParams, initial_state, solve_rop, solve_rop_batch


def test_batch_equals_single_solves():
    mesh = cell_mesh(n_compartments=40, aspect=2.0)
    k2 = np.array([0.015, 0.0155, 0.016])
    seeds = [0, 1, 2]
    batch = solve_rop_batch(mesh, 1.2, RopParams(k2=k2), seeds=seeds, stability=True)
    assert batch.Ra.shape == (3, mesh.n) and bool(jnp.all(batch.converged)) and bool(jnp.all(batch.max_growth < 0))
    for k in range(3):
        P = RopParams(k2=float(k2[k]))
        y0 = initial_state(mesh, 1.2, P, seed=seeds[k])
        one = solve_rop(mesh, 1.2, P, solver="rodas4", polish=False, steady_tol=1e-10, y0=y0)
        assert one.converged and int(batch.n_steps[k]) == one.n_steps
        assert float(jnp.max(jnp.abs(batch.Ra[k] - one.Ra))) <= 1e-10 * float(jnp.max(one.Ra))
    # distinct members really differ (the batch is not one solve broadcast)
    assert float(jnp.max(jnp.abs(batch.Ra[0] - batch.Ra[2]))) > 1e-3
    # per-member auxin fields and initial states; a shared y0 is broadcast
    A = jnp.stack([jnp.full(mesh.n, 1.2), jnp.full(mesh.n, 1.25)])
    y0 = initial_state(mesh, 1.2, RopParams())
    two = solve_rop_batch(mesh, A, RopParams(), y0=y0)
    one = solve_rop(mesh, 1.25, RopParams(), solver="rodas4", polish=False, steady_tol=1e-10, y0=y0)
    assert float(jnp.max(jnp.abs(two.Ra[1] - one.Ra))) <= 1e-10 * float(jnp.max(one.Ra))
    with pytest.raises(ParameterError, match="batch sizes"):
        solve_rop_batch(mesh, A, RopParams(k2=k2))
