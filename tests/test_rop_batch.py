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


def test_chunks_in_threads_equal_one_vmap_and_compile_once():
    """The batch as chunks run in threads (the default) equals the whole batch as one vmap member by member (the
    padded members of the last chunk are dropped), and a new batch of parameter values with the same chunk size
    compiles nothing."""
    from helpers import count_compiles

    mesh = cell_mesh(n_compartments=40, aspect=2.0)
    k2 = np.linspace(0.015, 0.016, 5)
    whole = solve_rop_batch(mesh, 1.2, RopParams(k2=k2), seeds=range(5), chunk=5, threads=1)
    chunked = solve_rop_batch(mesh, 1.2, RopParams(k2=k2), seeds=range(5), chunk=2, threads=2)
    assert chunked.Ra.shape == (5, mesh.n) and chunked.n_steps.shape == (5,)
    assert float(jnp.max(jnp.abs(chunked.Ra - whole.Ra))) <= 1e-12 * float(jnp.max(whole.Ra))
    assert np.array_equal(np.asarray(chunked.n_steps), np.asarray(whole.n_steps))
    with count_compiles() as n:
        again = solve_rop_batch(mesh, 1.25, RopParams(k2=k2 * 1.01), seeds=range(5, 10), chunk=2, threads=2)
    assert len(n) == 0 and bool(jnp.all(again.converged))
    with pytest.raises(ParameterError, match="'chunk'"):
        solve_rop_batch(mesh, 1.2, RopParams(k2=k2), chunk=0)


def test_batch_on_the_host_sparse_solver_equals_the_banded_one():
    """The sparse path under `vmap` (the callback receives the chunk's matrices and factorises each distinct one)
    gives the banded path's members, step for step."""
    from rhjax.linalg.sparse import POOL

    mesh = cell_mesh(n_compartments=40, aspect=2.0)
    k2 = np.array([0.015, 0.0158, 0.0152, 0.0156])
    kw = dict(seeds=[0, 1, 2, 3], chunk=2, threads=2)  # 4 matrices alive at once, each for six stages
    banded = solve_rop_batch(mesh, 1.2, RopParams(k2=k2), linear_solver="banded", **kw)
    before = POOL.counts["factorizations"]
    sparse = solve_rop_batch(mesh, 1.2, RopParams(k2=k2), linear_solver="sparse", **kw)
    from rhjax.linalg.sparse import resolve_solver

    assert (banded.linear_solver, sparse.linear_solver) == ("band-elimination", resolve_solver("auto"))
    assert bool(jnp.all(sparse.converged)) and np.array_equal(np.asarray(sparse.n_steps), np.asarray(banded.n_steps))
    assert float(jnp.max(jnp.abs(sparse.Ra - banded.Ra))) <= 1e-10 * float(jnp.max(banded.Ra))
    # one factorisation per member step (accepted or rejected), not one per stage: no member evicts another's
    assert POOL.counts["factorizations"] - before <= 2 * int(jnp.sum(sparse.n_steps))


def test_rk4_batch_last_equals_single_rk4_runs_and_compiles_once():
    """`solver="rk4"`: the batch with the batch as the last axis, one chunk per thread (or one program). A chunk
    steps until its last member is steady, so each member equals a single RK4 run of the same step over the
    member's `n_steps` (to round-off); the stiffest member sets the step; new values compile nothing; a too-large
    step is refused."""
    from helpers import count_compiles

    from rhjax.errors import StabilityError

    mesh = cell_mesh(n_compartments=40, aspect=2.0)
    k2 = np.array([0.015, 0.0155])
    whole = solve_rop_batch(mesh, 1.2, RopParams(k2=k2), seeds=[0, 1], solver="rk4", steady_tol=1e-8, threads=1)
    apart = solve_rop_batch(mesh, 1.2, RopParams(k2=k2), seeds=[0, 1], solver="rk4", steady_tol=1e-8, threads=2)
    assert int(whole.n_steps[0]) == int(whole.n_steps[1]) > int(apart.n_steps[0])  # one chunk vs one per member
    for batch in (whole, apart):
        assert bool(jnp.all(batch.converged)) and batch.Ra.shape == (2, mesh.n) and batch.linear_solver == "none"
        dt = float(batch.t_equilibrium[0]) / int(batch.n_steps[0])
        for k in range(2):
            P = RopParams(k2=float(k2[k]))
            one = solve_rop(mesh, 1.2, P, solver="rk4", polish=False, steady_tol=1e-30, dt=dt,
                            t_max=float(batch.t_equilibrium[k]) * (1 - 1e-9), y0=initial_state(mesh, 1.2, P, seed=k))
            assert one.n_steps == int(batch.n_steps[k])
            assert float(jnp.max(jnp.abs(batch.Ra[k] - one.Ra))) <= 1e-12 * float(jnp.max(one.Ra)), k
    assert float(jnp.max(jnp.abs(whole.Ra[0] - whole.Ra[1]))) > 1e-3  # the members differ
    with count_compiles() as n:
        again = solve_rop_batch(mesh, 1.25, RopParams(k2=k2 * 1.01), seeds=[3, 4], solver="rk4", steady_tol=1e-7,
                                t_max=5e3, threads=1)
    assert len(n) == 0 and again.Ra.shape == (2, mesh.n)
    with pytest.raises(StabilityError, match="dt"):
        solve_rop_batch(mesh, 1.2, RopParams(k2=k2), solver="rk4", dt=10.0)
    with pytest.raises(ParameterError, match="empty"):
        solve_rop_batch(mesh, 1.2, RopParams(k2=np.zeros(0)), solver="rk4")


def test_the_batch_stability_check_after_rk4_and_after_rodas4():
    """`stability=True` after the RK4 batch (no linear solver: SuperLU) and after the Rodas4 batch (its in-program
    band LU: the band LU): every member stable, the same rate from both paths (the same equilibria)."""
    mesh = cell_mesh(n_compartments=40, aspect=2.0)
    P = RopParams(k2=np.array([0.015, 0.0152]))
    rates = [np.asarray(solve_rop_batch(mesh, 1.2, P, solver=s, stability=True, seeds=[0, 1], t_max=2e4).max_growth)
             for s in ("rk4", "rodas4")]
    assert np.all(rates[0] < 0) and np.allclose(rates[0], rates[1], rtol=1e-4)


def test_the_rk4_batch_stops_at_max_steps():
    """auxin 1e9 makes the stable step tiny: the batch-last RK4 ran ~1e12 steps (found by probing); it now stops
    at `min(t_max, max_steps·dt)` as a single RK4 solve does, reported as not converged."""
    mesh = cell_mesh(24, aspect=1.5)
    out = solve_rop_batch(mesh, 1e9, RopParams(k2=np.array([0.015, 0.016])), solver="rk4", max_steps=500,
                          check_every=100)
    assert not np.any(out.converged) and np.all(np.asarray(out.n_steps) <= 500)
