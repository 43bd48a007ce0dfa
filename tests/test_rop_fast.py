"""The ROP solver compiles once per mesh: parameters, step, tolerances, time limit and seed are traced."""

import contextlib
import functools

import jax
import jax.numpy as jnp
import pytest

from rhjax.mesh.cell import cell_mesh
from rhjax.rop import RopParams, solve_rop

_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/backend_compile_duration")


@contextlib.contextmanager
def count_compiles():
    """`{event: count}` of JAX traces and backend compiles inside the block (a persistent-cache hit still
    traces, so a recompile cannot hide behind the cache)."""
    counts = {e: 0 for e in _EVENTS}

    def listener(event, duration, **kwargs):
        if event in counts:
            counts[event] += 1

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield counts
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


@pytest.fixture(scope="module")
def small():
    mesh = cell_mesh(n_compartments=40, aspect=2.0)
    return mesh, solve_rop(mesh, 1.2)


def test_no_recompile_for_new_values(small):
    mesh, ref = small
    assert ref.converged and ref.polished
    with count_compiles() as n:  # the counter sees a new program
        jax.jit(lambda x: x * 3.0 + 1.0)(jnp.ones(7))
    assert n["/jax/core/compile/jaxpr_trace_duration"] >= 1
    near = (ref.Ra * 1.001, ref.Ri)  # RK4 reaches polish_tol quickly, then Newton and the stability check run
    solve_rop(mesh, 1.2, y0=near)  # warm: every program of the polished path compiled
    solve_rop(mesh, 1.2, t_max=5.0)  # and of the unpolished one
    calls = [
        dict(params=RopParams(k2=0.0151), y0=near),
        dict(params=RopParams(k2=0.0149, D2=0.9, c=0.11), y0=near),
        dict(dt=0.5 * ref.t_equilibrium / ref.n_steps, y0=near),
        dict(steady_tol=3e-9, polish_tol=2e-5, y0=near),
        dict(t_max=7.0),
        dict(seed=3, t_max=5.0),
        dict(seed=4, noise=0.02, t_max=6.0),
    ]
    for kw in calls:
        with count_compiles() as n:
            sol = solve_rop(mesh, kw.pop("auxin", 1.2), **kw)
        assert bool(jnp.all(jnp.isfinite(sol.Ra))) and sol.polished == ("y0" in kw)
        assert n == {e: 0 for e in _EVENTS}, (kw, n)


def test_etdrk4_compiles_once_and_matches_rk4(small):
    mesh, ref = small
    sol = solve_rop(mesh, 1.2, solver="etdrk4")
    assert sol.converged and sol.polished and sol.max_growth < 0
    assert float(jnp.max(jnp.abs(sol.Ra - ref.Ra))) <= 1e-8 * float(jnp.max(ref.Ra))
    with count_compiles() as n:
        s2 = solve_rop(mesh, 1.2, RopParams(k2=0.0151), solver="etdrk4", rtol=2e-6, t_max=9e4)
    assert s2.polished and n == {e: 0 for e in _EVENTS}, n


@functools.lru_cache(maxsize=None)
def _scene_and_fine_rk4(name):
    """A Fig 2 scene's mesh, auxin field and parameters, and its equilibrium by RK4 at half the default step."""
    from rhjax.rop import initial_state, rop_lambda_max, rop_system
    from rhjax.rop.rk4 import RK4_STABILITY
    from rhjax.scenes.registry import get_scene
    from rhjax.scenes.rop import rop_fields
    from rhjax.spec import from_values

    scene = get_scene(name)
    p = scene.resolve()
    mesh, A, _ = rop_fields(scene, {**p, "t_max": 1.0, "polish_tol": 0.0})  # the scene's mesh and auxin field
    P = from_values(RopParams, p)
    lam = rop_lambda_max(rop_system(mesh, A, P), initial_state(mesh, A, P))
    return mesh, A, P, p["t_max"], solve_rop(mesh, A, P, dt=0.4 * RK4_STABILITY / lam, t_max=p["t_max"])


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["etdrk4", "rodas4"])
@pytest.mark.parametrize("name", ["fig2a", "fig2b", "fig2c", "fig2d"])
def test_fast_paths_land_on_the_fine_rk4_equilibrium(name, solver):
    """Equilibria are not unique, so a fast path must follow the trajectory into the same basin: on every ROP
    scene (its own auxin field) its polished equilibrium equals that of RK4 at half the default step, and is
    linearly stable."""
    mesh, A, P, t_max, fine = _scene_and_fine_rk4(name)
    fast = solve_rop(mesh, A, P, solver=solver, t_max=t_max)
    rel = float(jnp.linalg.norm(fast.Ra - fine.Ra) / jnp.linalg.norm(fine.Ra))
    print(f"{name}: fine RK4 {fine.n_steps} steps {fine.wall_time:.1f}s, {solver} {fast.n_steps} steps "
          f"{fast.wall_time:.2f}s, |dRa|/|Ra| {rel:.1e}, growth {fast.max_growth:.2e}")
    assert fine.polished and fast.polished and fast.residual <= 1e-10
    assert rel <= 1e-8 and fast.max_growth < 0
