import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rhjax.rop import AuxinParams, auxin_equilibrium
from rhjax.mesh.cell import cell_mesh
from rhjax.errors import ConvergenceError, ParameterError, StabilityError
from rhjax.analysis.peaks import find_peaks, rop_balance_error
from rhjax.rop import (
    RK4, RK4_STABILITY, RopParams, initial_state, max_growth, newton_polish, rk4_step, rop_lambda_max, rop_steady_state_newton,
    rop_system, rop_vector_field, solve_rop, uniform_fixed_point,
)


TABLE1 = dict(b=0.01, r=0.01, p=0.01)  # the balance error's rates of RopParams()


@pytest.fixture(scope="module")
def mesh():
    return cell_mesh()


@pytest.fixture(scope="module")
def fig2a(mesh):
    A = auxin_equilibrium(mesh, AuxinParams())
    return A, solve_rop(mesh, A)


def test_uniform_fixed_point_zeroes_reactions(mesh):
    for P in (RopParams(p=0.0), RopParams(p=0.0, e=0.003, a=0.002)):
        for A in (1.1, 1.2, 1.3):
            ra, ri = uniform_fixed_point(P, A)
            sys_ = rop_system(mesh, A, P)
            dRa, dRi = rop_vector_field(0.0, (jnp.full(mesh.n, ra), jnp.full(mesh.n, ri)), sys_)
            assert float(jnp.max(jnp.abs(dRa))) < 1e-14 and float(jnp.max(jnp.abs(dRi))) < 1e-14
    ra, ri = uniform_fixed_point(RopParams(), 1.2)
    assert float(ra) == pytest.approx(1.0) and float(ri) == pytest.approx(0.11 / (0.01 + 0.015 * 1.2))


def _rk4_error(mesh, n_steps_list, T=10.0):
    P = RopParams(D2=0.1)  # softer diffusion so that every step below sits in the asymptotic regime
    A = auxin_equilibrium(mesh)
    sys_ = rop_system(mesh, A, P)
    y0 = initial_state(mesh, A, P, noise=0.25)  # the largest round value that keeps seed 0 positive
    f = lambda y: rop_vector_field(0.0, y, sys_)  # noqa: E731
    run = jax.jit(lambda n, y: jax.lax.fori_loop(0, n, lambda _, u: rk4_step(f, u, T / n), y), static_argnums=0)
    ref = run(4096, y0)
    return [float(jnp.max(jnp.abs(run(n, y0)[0] - ref[0]))) for n in n_steps_list], ref, (sys_, y0, T)


def test_rk4_order_four(mesh):
    ns = [32, 64, 128, 256]
    err, ref, (sys_, y0, T) = _rk4_error(mesh, ns)
    order = -np.polyfit(np.log(ns), np.log(err), 1)[0]
    print(f"RK4 errors {err}, fitted order {order:.3f}")
    assert 3.7 < order < 4.3
    # the diffrax RK4 tableau is the same scheme
    sol = diffrax.diffeqsolve(diffrax.ODETerm(rop_vector_field), RK4(), 0.0, T, T / 64, y0, args=sys_,
                              stepsize_controller=diffrax.ConstantStepSize(), saveat=diffrax.SaveAt(t1=True))
    e64 = float(jnp.max(jnp.abs(sol.ys[0][-1] - ref[0])))
    assert e64 == pytest.approx(err[1], rel=1e-3)


def test_rk4_beyond_stability_limit_raises(mesh):
    A = auxin_equilibrium(mesh)
    sys_ = rop_system(mesh, A, RopParams())
    lam = rop_lambda_max(sys_, initial_state(mesh, A, RopParams()))
    limit = RK4_STABILITY / lam
    print(f"lambda_max {lam:.4f}, dt limit {limit:.5f}")
    for solver in ("rk4", "rk4-diffrax"):
        with pytest.raises(StabilityError, match="stability limit"):
            solve_rop(mesh, A, solver=solver, dt=1.05 * limit, t_max=10.0)
    # just under the limit runs (briefly) without exploding
    sol = solve_rop(mesh, A, dt=0.99 * limit, t_max=50.0)
    assert np.all(np.isfinite(sol.Ra))



def test_the_balance_holds_with_every_source_and_sink_and_per_compartment_rates():
    """Conservation of total ROP, independent of the solver: with a, e ≠ 0 and a per-compartment p (which
    raised a raw TypeError in rop_metrics, found by probing) the equilibrium balances production and loss."""
    from rhjax.analysis.peaks import rop_metrics

    cell = cell_mesh(24, aspect=1.5)
    p = np.random.default_rng(3).uniform(0.0, 0.03, cell.n)
    params = RopParams(a=0.004, e=0.002, p=p)
    sol = solve_rop(cell, 1.2, params, solver="rodas4")
    assert sol.converged and sol.residual <= 1e-10
    rates = dict(a=0.004, b=0.01, r=0.01, p=p, e=0.002)
    assert rop_balance_error(cell, sol.Ra, Ri=sol.Ri, **rates) < 1e-9
    assert rop_metrics(cell, sol.Ra, sol.Ri, 1.2, sol, params)["rop_balance_error"] < 1e-9
    # the check can fail: leaving out a source or a sink breaks the balance by percents
    assert rop_balance_error(cell, sol.Ra, Ri=sol.Ri, **{**rates, "a": 0.0}) > 1e-2
    assert rop_balance_error(cell, sol.Ra, **{**rates, "e": 0.0}) > 1e-2
    with pytest.raises(ParameterError, match="e ≠ 0 .* pass its field Ri"):
        rop_balance_error(cell, sol.Ra, **rates)
    with pytest.raises(ParameterError, match="field 'p' has shape"):
        rop_balance_error(cell, sol.Ra, Ri=sol.Ri, **{**rates, "p": p[:5]})

def test_fig2a_equilibrium_and_balance(mesh, fig2a):
    A, sol = fig2a
    print(f"fig2a: t_eq {sol.t_equilibrium:.0f}, steps {sol.n_steps}, residual {sol.residual:.2e}, "
          f"wall {sol.wall_time:.1f}s")
    assert sol.converged and sol.residual <= 1e-8 and sol.solver == "rk4"
    # default: RK4 to residual 1e-5 (t ≈ 1.7e3), then the Newton polish; a stable equilibrium
    assert sol.polished and sol.max_growth < 0 and sol.t_equilibrium < 3000
    assert rop_balance_error(mesh, sol.Ra, **TABLE1) < 1e-5
    Ra, Ri = rop_steady_state_newton(mesh, A, RopParams(), (sol.Ra, sol.Ri))
    err = rop_balance_error(mesh, Ra, **TABLE1)
    print(f"balance error after RK4 {rop_balance_error(mesh, sol.Ra, **TABLE1):.2e}, after Newton {err:.2e}")
    assert err <= 1e-8
    # Newton polishes, it does not jump to another pattern
    assert float(jnp.max(jnp.abs(Ra - sol.Ra))) < 1e-4 * float(jnp.max(sol.Ra))


def test_newton_implicit_gradient(mesh, fig2a):
    A, sol = fig2a
    y0 = (sol.Ra, sol.Ri)

    def peak(k2):
        Ra, _ = rop_steady_state_newton(mesh, A, RopParams(k2=k2), y0)
        return jnp.sum(Ra * jnp.asarray(mesh.area))

    g = jax.grad(peak)(0.015)
    h = 1e-7
    fd = (peak(0.015 + h) - peak(0.015 - h)) / (2 * h)
    assert float(g) == pytest.approx(float(fd), rel=1e-5)


def test_nonconvergence_reported_or_raised(mesh):
    sol = solve_rop(mesh, 1.2, t_max=20.0)
    assert not sol.converged and sol.residual > 1e-8
    with pytest.raises(ConvergenceError, match="residual"):
        solve_rop(mesh, 1.2, t_max=20.0, throw=True)


def test_bad_inputs(mesh):
    with pytest.raises(ParameterError, match="solver"):
        solve_rop(mesh, 1.2, solver="euler")
    with pytest.raises(ParameterError, match="D1"):
        solve_rop(mesh, 1.2, RopParams(D1=-1.0))
    with pytest.raises(ParameterError, match="y0"):
        solve_rop(mesh, 1.2, y0=(jnp.ones(3), jnp.ones(3)))


@pytest.mark.slow
def test_polish_reaches_the_plain_rk4_equilibrium(mesh, fig2a):
    A, pol = fig2a
    plain = solve_rop(mesh, A, polish=False)  # RK4 all the way to residual 1e-8 (t ≈ 8.1e3)
    print(f"plain RK4: t_eq {plain.t_equilibrium:.0f}, steps {plain.n_steps}, wall {plain.wall_time:.1f}s; "
          f"polished: t_eq {pol.t_equilibrium:.0f}, steps {pol.n_steps}, wall {pol.wall_time:.1f}s")
    assert plain.converged and not plain.polished and plain.t_equilibrium > 2 * pol.t_equilibrium
    # same equilibrium, to the accuracy of the plain run (residual 1e-8 / slowest decay rate ~1e-3)
    assert float(jnp.max(jnp.abs(plain.Ra - pol.Ra))) < 1e-4 * float(jnp.max(pol.Ra))


@pytest.mark.slow
def test_polish_refuses_a_saddle():
    # a two-spike state on a 12.8 × 3.2 cell is an unstable equilibrium at A = 1.3 (max Re λ ≈ +0.02):
    # Newton from near it converges, and the stability check is what must reject it
    mesh = cell_mesh(seed=2)
    c = mesh.centroids
    Ra = 0.3 + sum(6 * np.exp(-((c[:, 0] - x * mesh.length) ** 2 + (c[:, 1] - 0.5 * mesh.width) ** 2) / 0.245)
                   for x in (0.25, 0.75))
    ri = 0.7 * float(uniform_fixed_point(RopParams(), 1.3)[1])
    sys_ = rop_system(mesh, 1.3, RopParams())
    y, res = newton_polish(sys_, (jnp.asarray(Ra), jnp.full(mesh.n, ri)), 1e-8)
    assert float(res) <= 1e-8 and find_peaks(mesh, y[0]).size == 2
    assert max_growth(sys_, y) > 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["rk4-diffrax", "tsit5", "kvaerno5"])
def test_other_solvers_reach_same_equilibrium(mesh, fig2a, solver):
    A, ref = fig2a
    # tsit5 at its default rtol (1e-6) reaches the reference state to 7e-13 but sits at the stability edge of the
    # diffusion, where its residual stalls near 1e-7 until t_max (1.3M steps, reported as not converged); at rtol
    # 1e-8 the accuracy, not the stability, sets its steps (107k steps to residual 1e-8, 10 s)
    sol = solve_rop(mesh, A, solver=solver, steady_tol=1e-8, t_max=1e5, rtol=1e-8 if solver == "tsit5" else None)
    print(f"{solver}: converged {sol.converged}, t_eq {sol.t_equilibrium:.0f}, steps {sol.n_steps}, "
          f"residual {sol.residual:.2e}, wall {sol.wall_time:.1f}s")
    assert sol.converged and sol.residual <= 1e-8, (sol.residual, sol.t_equilibrium)
    # the polished reference's equilibrium, to the accuracy of an unpolished run (as the plain RK4 test above)
    assert int(jnp.argmax(sol.Ra)) == int(jnp.argmax(ref.Ra))
    assert float(jnp.max(jnp.abs(sol.Ra - ref.Ra))) < 1e-4 * float(jnp.max(ref.Ra))


def test_rk4_stops_at_t_max_whatever_the_check_interval():
    """The last chunk of steps between two residual tests ends at t_max: before, a run went on to the end of its
    chunk (t_max = 5 s ran 200 steps to t = 51 s), and `check_every = 10**12` never ended (found by probing)."""
    cell = cell_mesh(24, aspect=1.5)
    for every in (200, 7, 10**12):
        sol = solve_rop(cell, 1.2, t_max=5.0, check_every=every)
        dt = sol.t_equilibrium / sol.n_steps
        assert sol.n_steps == int(np.ceil(5.0 / dt - 1e-9)) and 5.0 <= sol.t_equilibrium < 5.0 + dt, (every, sol)
        assert not sol.converged
    full = solve_rop(cell, 1.2)  # where the residual test stops the run, every chunk is whole: as before
    assert full.converged and full.n_steps % 200 == 0


def test_rk4_gives_up_after_max_steps_when_its_stable_step_is_tiny():
    """A huge auxin level makes the diffusion-reaction Jacobian's λ_max huge and RK4's stable step tiny (here
    1e-298 s): `max_steps` caps the run, reported as not converged, instead of ⌈t_max / dt⌉ steps that never end."""
    cell = cell_mesh(24, aspect=1.5)
    sol = solve_rop(cell, 1e300, max_steps=1000)
    assert sol.n_steps == 1000 and not sol.converged and np.isfinite(sol.residual)
    with pytest.raises(ConvergenceError, match=r"after 1000 steps \(solver rk4; max_steps reached\)"):
        solve_rop(cell, 1e300, max_steps=1000, throw=True)
    # an adaptive solver counts its rejected attempts against max_steps too: the message still says so
    with pytest.raises(ConvergenceError, match=r"after [0-5] steps \(solver rodas4; max_steps reached\)"):
        solve_rop(cell, 1.2, solver="rodas4", max_steps=5, throw=True)
    with pytest.raises(ConvergenceError, match=r"by t=3 after [0-9]+ steps \(solver rodas4\): residual"):
        solve_rop(cell, 1.2, solver="rodas4", t_max=3.0, throw=True)


# ---------------------------------------------- inputs without a steady state (found by probing, 2026-12-25)

@pytest.mark.parametrize("solver", ["rodas4", "rk4"])
@pytest.mark.parametrize("case, message", [
    (dict(auxin=0.0, params=dict(k1=0.0)), r"no finite uniform steady state in 24 of 24 .* Ri\* = inf"),
    (dict(params=dict(k1=0.0, k2=0.0)), r"no finite uniform steady state"),
    (dict(params=dict(a=0.0, b=0.0)), r"a = b = 0: no ROP is made"),
    (dict(params=dict(b=1e300)), r"parameter 'b' = 1e\+300: must be in \[0, 1e\+06\]"),
    (dict(params=dict(c=1e300)), r"parameter 'c' = 1e\+300: must be in \[0, 1e\+06\]"),  # 'converged' to Ri ~ 3.6e301
    (dict(params=dict(r=1e-300)), r"the rates dRa/dt, dRi/dt at the initial state are not finite"),
    (dict(y0=1e300), r"the rates dRa/dt, dRi/dt at the initial state are not finite"),
])
def test_a_start_without_finite_rates_is_refused_at_once(solver, case, message):
    """Each of these ground through 2e6 rejected Rodas4 attempts (65-160 s on 24 compartments) before a
    StabilityError that advised a smaller rtol, or ran RK4 at dt = nan."""
    import time

    cell = cell_mesh(24, aspect=1.5)
    kw = {"y0": (np.full(cell.n, case["y0"]),) * 2} if "y0" in case else {}
    if "boundary" in case:
        kw["boundary"] = np.full(cell.n, case["boundary"])
    tic = time.perf_counter()
    with pytest.raises(ParameterError, match=message):
        solve_rop(cell, case.get("auxin", 1.2), RopParams(**case.get("params", {})), solver=solver, **kw)
    assert time.perf_counter() - tic < 30  # refused before an integration, not after one


def test_a_collapsing_step_stops_the_solve_as_stalled(monkeypatch):
    """A state whose stages overflow mid-run rejects every step: the step then falls below DT_MIN and the
    solve stops with a StabilityError saying so, instead of spending max_steps attempts."""
    import rhjax.rop.solve as solve_module

    cell = cell_mesh(24, aspect=1.5)
    monkeypatch.setattr(solve_module, "DT_MIN", 1e3)  # every step of this solve is below it: stalls at once
    with pytest.raises(StabilityError, match=r"stalled .* its step fell below 1000 s"):
        solve_rop(cell, 1.2, solver="rodas4")


def test_a_stability_check_that_cannot_run_is_a_named_error(monkeypatch):
    """ARPACK failing (as it did on a Jacobian of 1e300 boundary-loss rates, found by probing) is a StabilityError
    naming the Jacobian's span, not scipy's raw ArpackError. (ARPACK is made to fail here: whether a solve with
    such rates reaches the check at all depends on where its steps land.)"""
    import scipy.sparse.linalg

    def failing(*args, **kwargs):
        raise scipy.sparse.linalg.ArpackError(-9999)

    cell = cell_mesh(24, aspect=1.5)
    system = rop_system(cell, 1.2, RopParams())
    monkeypatch.setattr(scipy.sparse.linalg, "eigs", failing)
    with pytest.raises(StabilityError, match=r"the stability check could not run at this state .* span"):
        max_growth(system, initial_state(cell, 1.2, RopParams()), method="arnoldi")


# ------------------------------------------------- which factorisation ran (it was in no result: found by probing)

def test_the_solution_and_the_scene_file_say_which_factorisation_ran(tmp_path):
    import h5py

    from rhjax.linalg.band import native_available
    from rhjax.linalg.sparse import resolve_solver
    from rhjax.scenes.run import run_scene

    cell = cell_mesh(60, aspect=2.0)
    band = "lapack-band" if native_available() else "lapack-band-callback"
    cases = {  # (solver, options) -> the factorisation that ran
        ("rodas4", "auto"): band,  # a narrow band (60 compartments)
        ("rodas4", "host-banded"): band,
        ("rodas4", "banded"): "band-elimination",
        ("rodas4", "sparse"): resolve_solver("auto"),  # PARDISO where installed, else SuperLU
        ("rodas4", "dense"): "dense",
        ("rk4", "auto"): "dense",  # the explicit steps factorise nothing, the polish is dense
    }
    for (solver, linear), name in cases.items():
        sol = solve_rop(cell, 1.2, solver=solver, linear_solver=linear)
        assert sol.polished and sol.linear_solver == name, (solver, linear, sol.linear_solver)
    assert solve_rop(cell, 1.2, solver="rk4", polish=False, t_max=50.0).linear_solver == "none"
    res = run_scene("fig2b", {"n_compartments": 60, "aspect": 2.0})
    with h5py.File(res.save(tmp_path / "b.h5", figure=False)) as f:
        assert f.attrs["linear_solver"] == band == res.notes["linear_solver"]


# --------------------------------------------------- inputs a user's own jit or an unused option (found by probing)

def test_traced_parameters_are_checked_when_the_program_runs():
    """Under a caller's `jax.jit` / `vmap` nothing can be refused before tracing: a jitted `auxin_equilibrium`
    with `D_a = -1` returned negative auxin (min -1.45), `D_a = nan` all NaN. Each traced field now stops the
    program naming the parameter and its range (`rhjax.spec.guard_params`); values and gradients unchanged."""
    cell = cell_mesh(60, aspect=2.0)
    jitted = jax.jit(lambda d: auxin_equilibrium(cell, AuxinParams(D_a=d)))
    np.testing.assert_allclose(np.asarray(jitted(5.0)), np.asarray(auxin_equilibrium(cell, AuxinParams(D_a=5.0))),
                               rtol=1e-14)
    for bad in (-1.0, float("nan")):
        with pytest.raises(Exception, match=r"parameter 'D_a' must be finite, in \[0, 1e\+06\]"):
            jitted(bad)
    with pytest.raises(Exception, match="parameter 'D_a'"):
        jax.vmap(lambda d: auxin_equilibrium(cell, AuxinParams(D_a=d)))(jnp.array([5.0, -1.0]))
    g = jax.grad(lambda d: auxin_equilibrium(cell, AuxinParams(D_a=d)).sum())(5.0)
    h = 1e-5
    fd = (auxin_equilibrium(cell, AuxinParams(D_a=5.0 + h)).sum() - auxin_equilibrium(cell, AuxinParams(D_a=5.0 - h)).sum()) / (2 * h)
    assert float(g) == pytest.approx(float(fd), rel=1e-7)
    y0 = solve_rop(cell, 1.2, solver="rodas4")
    newton = jax.jit(lambda k2: rop_steady_state_newton(cell, 1.2, RopParams(k2=k2), (y0.Ra, y0.Ri))[0])
    with pytest.raises(Exception, match=r"parameter 'k2' must be finite, in \[0, 1e\+06\]"):
        newton(-0.01)


def test_solve_rop_refuses_a_traced_argument_and_options_its_solver_does_not_use():
    """A `solve_rop` inside the caller's `jax.jit` ended in a raw `TracerArrayConversionError` deep in the model;
    `solver="rk4"` with `rtol=0.5` or `linear_solver="dense"` ran the default. `solve_rop_batch` takes an auxin
    function as `solve_rop` does (it was refused as an "object dtype")."""
    from rhjax.rop import solve_rop_batch

    cell = cell_mesh(40, aspect=2.0)
    with pytest.raises(ParameterError, match=r"solve_rop: parameter 'params' is traced .* rop_steady_state_newton"):
        jax.jit(lambda k2: solve_rop(cell, 1.2, RopParams(k2=k2)).Ra)(0.015)
    with pytest.raises(ParameterError, match=r"solve_rop: parameter 'auxin' is traced"):
        jax.grad(lambda a: solve_rop(cell, a).Ra.sum())(1.2)
    with pytest.raises(ParameterError, match=r"parameter 'rtol': solver 'rk4' takes fixed steps"):
        solve_rop(cell, 1.2, solver="rk4", rtol=0.5)
    with pytest.raises(ParameterError, match=r"parameter 'linear_solver' = 'dense': only solver 'rodas4'"):
        solve_rop(cell, 1.2, solver="etdrk4", linear_solver="dense")
    field = lambda x, y: 1.1 + 0.2 * np.exp(-x / cell.length)  # noqa: E731
    batch = solve_rop_batch(cell, field, RopParams(k2=np.array([0.015, 0.0152])), seeds=[0, 1])
    one = solve_rop_batch(cell, field(cell.centroids[:, 0], cell.centroids[:, 1]), RopParams(k2=np.array([0.015, 0.0152])),
                          seeds=[0, 1])
    np.testing.assert_array_equal(np.asarray(batch.Ra), np.asarray(one.Ra))


def test_rk4_unstable_at_the_pattern_says_so_and_the_coupled_reference_does_not_need_rk4():
    """Found by probing: `coupled_model(n_compartments=60)` failed after 862,000 RK4 steps ("did not reach a steady
    state", residual 0.95). RK4's default step is 0.8x the stability limit at y0 (9.6/s there), but the bound
    grows to 24/s as the pattern sharpens, twice the step's limit: bounded unstable steps to t_max. An unconverged
    RK4 run now says so (a warning; in the error with throw=True); a smaller dt converges to the Rodas4 equilibrium;
    the coupled model's reference solve runs Rodas4 (no step limit)."""
    import warnings

    import rhjax
    from rhjax.coupled import CoupledParams

    cell = cell_mesh(60)
    A = auxin_equilibrium(cell, AuxinParams(s_in=CoupledParams().s_in))
    P = RopParams(k2=float(CoupledParams().k2))
    with pytest.warns(RuntimeWarning, match=r"RK4's step dt = 0.232 is beyond the stability limit at the state reached"):
        assert not solve_rop(cell, A, P, solver="rk4", t_max=2000.0).converged
    with pytest.raises(ConvergenceError, match=r"beyond the stability limit .* use solver='rodas4'"):
        solve_rop(cell, A, P, solver="rk4", t_max=2000.0, throw=True)
    ref = solve_rop(cell, A, P, solver="rodas4")
    small = solve_rop(cell, A, P, solver="rk4", dt=0.3 * RK4_STABILITY / rop_lambda_max(rop_system(cell, A, P),
                                                                                         initial_state(cell, A, P)))
    assert ref.converged and small.converged and ref.max_growth < 0
    assert float(jnp.max(jnp.abs(small.Ra - ref.Ra))) <= 1e-10 * float(jnp.max(ref.Ra))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no unstable RK4 inside
        model = rhjax.coupled_model(h=4.0, n_compartments=60)
    np.testing.assert_allclose(np.asarray(model.y0[0]), np.asarray(ref.Ra), rtol=0, atol=1e-10 * float(jnp.max(ref.Ra)))
    with pytest.raises(ParameterError, match=r"parameter 'mesh_seed' = -1"):
        rhjax.coupled_model(mesh_seed=-1)
