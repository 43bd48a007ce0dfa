"""The Rodas4 path to a ROP equilibrium: the method's order and L-stability, the structured Jacobian, the Arnoldi
stability check, one compile per mesh (the same equilibrium as fine RK4 on every Fig 2 scene: test_rop_fast.py)."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rhjax.errors import ParameterError
from rhjax.linalg import sparse
from rhjax.mesh.cell import cell_mesh

from rhjax.rop import (DenseLU, RopJacobian, RopJacobianValues, RopParams, Rodas4, SparseLU, initial_state, max_growth,
                       rop_jacobian, rop_jacobian_pattern, rop_linear_solver, rop_system, solve_rop)
from test_rop_fast import _EVENTS, count_compiles, small  # noqa: F401  (the 40-compartment fixture)


def _vf(t, y, args):  # nonlinear, non-autonomous (exercises the ∂f/∂t term)
    return (-y[0] ** 2 + jnp.cos(t) + y[1], -(y[1] - jnp.sin(t)) * y[0])


def _fixed(solver, n, vf=_vf, y0=(jnp.array(1.0), jnp.array(0.0)), t1=2.0):
    return diffrax.diffeqsolve(diffrax.ODETerm(vf), solver, 0.0, t1, t1 / n, y0,
                               stepsize_controller=diffrax.ConstantStepSize(), max_steps=10_000).ys


def test_rodas4_is_fourth_order_and_l_stable():
    ref = diffrax.diffeqsolve(diffrax.ODETerm(_vf), diffrax.Dopri8(), 0.0, 2.0, 1e-3, (jnp.array(1.0), jnp.array(0.0)),
                              stepsize_controller=diffrax.PIDController(rtol=1e-14, atol=1e-14), max_steps=100_000).ys
    err = [abs(float(_fixed(Rodas4(), n)[0][0] - ref[0][0])) for n in (40, 80)]
    assert np.log2(err[0] / err[1]) > 3.7, err
    # L-stable: one step of h·λ = −1e8 damps to ~0 (RK4 would blow up, an A-stable trapezoid would give −1)
    y = _fixed(Rodas4(), 1, vf=lambda t, y, a: -1e8 * y, y0=jnp.array(1.0), t1=1.0)
    assert abs(float(y[0])) < 1e-6
    # the default Jacobian (jax.jacfwd) and a given one agree
    jac = lambda t, y, a: jnp.array([[-2 * y[0], 1.0], [-(y[1] - jnp.sin(t)), -y[0]]])  # noqa: E731
    a, b = _fixed(Rodas4(), 20), _fixed(Rodas4(jacobian=jac), 20)
    assert abs(float(a[0][0] - b[0][0])) < 1e-14


def test_rodas4_error_estimate_is_the_embedded_solutions_error():
    """The step's error estimate is what its adaptive controller reads: it must be the error of the embedded
    third-order solution, O(h⁴) per step. Found by a mutation audit: the estimate taken from another stage (K5
    for K6) passed every test (the order test runs fixed steps; the adaptive solves are compared only at their
    polished equilibrium)."""
    y0 = (jnp.array(1.0), jnp.array(0.0))

    def one_step(h):
        y1, err, *_ = Rodas4().step(diffrax.ODETerm(_vf), 0.0, h, y0, None, None, False)
        ref = diffrax.diffeqsolve(diffrax.ODETerm(_vf), diffrax.Dopri8(), 0.0, h, h / 10, y0,
                                  stepsize_controller=diffrax.PIDController(rtol=1e-15, atol=1e-15),
                                  max_steps=10_000).ys[0][0]
        return float(y1[0]), float(err[0]), float(ref)

    (y_a, e_a, r_a), (_, e_b, _) = one_step(0.1), one_step(0.05)
    assert np.log2(abs(e_a) / abs(e_b)) > 3.5, (e_a, e_b)  # local error of an order-3 solution: h⁴ (measured 3.88)
    embedded = y_a - e_a  # the embedded solution: its own error is the estimate (measured 7.66e-7 against 7.50e-7)
    assert abs(abs(e_a) - abs(embedded - r_a)) < 0.05 * abs(e_a), (e_a, embedded - r_a)


def test_structured_jacobian_and_arnoldi_growth(small):
    mesh, ref = small
    system = rop_system(mesh, 1.2, RopParams())
    y0 = initial_state(mesh, 1.2, RopParams())
    for y in (y0, (ref.Ra, ref.Ri)):
        J = RopJacobian(system.lap.to_dense())(0.0, y, system)
        assert float(jnp.max(jnp.abs(J - rop_jacobian(system, y)))) <= 1e-12 * float(jnp.max(jnp.abs(J)))
        rows, cols = rop_jacobian_pattern(system.lap)
        Js = jnp.zeros_like(J).at[rows, cols].add(RopJacobianValues()(0.0, y, system))
        assert float(jnp.max(jnp.abs(Js - J))) <= 1e-12 * float(jnp.max(jnp.abs(J)))
    # the uniform start is Turing-unstable, the equilibrium stable: the sign and the value agree with dense
    for y, sign in ((y0, 1), ((ref.Ra, ref.Ri), -1)):
        dense, arnoldi = max_growth(system, y), max_growth(system, y, method="arnoldi")
        assert np.sign(dense) == sign == np.sign(arnoldi), (dense, arnoldi)
        assert abs(arnoldi - dense) <= 1e-8 * abs(dense), (dense, arnoldi)


def test_the_structured_jacobians_with_per_compartment_diffusion_rates(small):
    """D1, D2 one value per compartment (`check_param_shapes` allows it): entry (i, j) of D·Δ is D_i Δ_ij, as
    the vector field's `D * lap.apply(u)` computes it. `D * L` scaled the columns instead (found by probing),
    so Rodas4's Jacobian, the polish and the stability check read another operator than the one integrated."""
    mesh, _ = small
    rng = np.random.default_rng(3)
    P = RopParams(D1=0.1 * (1 + rng.random(mesh.n)), D2=5.0 * (1 + rng.random(mesh.n)))
    system = rop_system(mesh, 1.2, P)
    y = initial_state(mesh, 1.2, P, noise=0.1)
    exact = rop_jacobian(system, y)  # jax.jacfwd of the vector field
    J = RopJacobian(system.lap.to_dense())(0.0, y, system)
    rows, cols = rop_jacobian_pattern(system.lap)
    Js = jnp.zeros_like(J).at[rows, cols].add(RopJacobianValues()(0.0, y, system))
    scale = float(jnp.max(jnp.abs(exact)))
    assert float(jnp.max(jnp.abs(J - exact))) <= 1e-12 * scale
    assert float(jnp.max(jnp.abs(Js - exact))) <= 1e-12 * scale
    # and the whole solve: Rodas4 + polish lands on a steady state of the same field RK4 integrates
    sol = solve_rop(mesh, 1.2, P, solver="rodas4")
    assert sol.converged and sol.polished and sol.max_growth < 0 and sol.residual <= 1e-8


def test_banded_lu_solves_like_dense(small):
    mesh, ref = small
    system = rop_system(mesh, 1.2, RopParams())
    J = RopJacobian(system.lap.to_dense())(0.0, (ref.Ra, ref.Ri), system)
    b = jnp.asarray(np.random.default_rng(0).standard_normal(J.shape[0]))
    for min_block in (0, 30):
        lu = rop_linear_solver(system.lap, "banded", min_block=min_block)
        assert lu.block * lu.blocks >= J.shape[0] and (min_block == 0 or lu.block >= min_block)
        for h in (0.1, 1e5):  # the first steps and the Newton-like last ones
            G = jnp.eye(J.shape[0]) / (0.25 * h) - J
            dense = DenseLU().solve(DenseLU().factor(G), b)
            values = RopJacobianValues()(0.0, (ref.Ra, ref.Ri), system)
            for factors in (lu.factor(G), lu.factor_shifted(values, 1 / (0.25 * h))):  # from G, from J's values
                x = lu.solve(factors, b)
                assert float(jnp.max(jnp.abs(x - dense))) <= 1e-10 * float(jnp.max(jnp.abs(x)))


def test_auto_linear_solver_is_the_native_band_lu_while_the_band_is_narrow(small, monkeypatch):
    """`rop_linear_solver("auto")` while the band is narrow (`band_flops` ≤ `BAND_FLOPS_MAX`): LAPACK's band LU
    called from the program (`HostBandLU`) for one solve and for a batch on a CPU (benchmarks/README.md §1c), the
    in-program `BandedLU` for a batch where the native band LU is missing; PARDISO/SuperLU beyond. `band_flops`
    is the band LU's `n·kl·(kl + ku)` in the ordering the solver uses."""
    import jax

    from rhjax.linalg import band as band_module
    from rhjax.rop import BandedLU, HostBandLU
    from rhjax.rop import solve as rop_solve

    mesh, _ = small
    lap = rop_system(mesh, 1.2, RopParams()).lap
    single = rop_linear_solver(lap)
    assert isinstance(single, HostBandLU)
    lay = single.layout
    assert rop_solve.band_flops(lap) == lay.n * lay.kl * (lay.kl + lay.ku) > 0
    assert rop_solve.band_flops(lap) <= rop_solve.BAND_FLOPS_MAX and jax.default_backend() == "cpu"
    assert band_module.native_available()  # numba is a dependency: the native path is what runs here
    assert isinstance(rop_linear_solver(lap, batch=True), HostBandLU)
    monkeypatch.setattr(band_module, "native_available", lambda: False)
    assert isinstance(rop_linear_solver(lap, batch=True), BandedLU)
    assert isinstance(rop_linear_solver(lap), HostBandLU)  # a single solve keeps it (through its callback)
    monkeypatch.setattr(rop_solve, "BAND_FLOPS_MAX", 0.5 * rop_solve.band_flops(lap))  # this band counted as wide
    for batch in (False, True):
        large = rop_linear_solver(lap, batch=batch)
        assert isinstance(large, SparseLU) and large.solver in ("pardiso", "superlu")


def test_native_band_lu_solves_like_dense_with_values_or_a_dense_jacobian(small):
    """`HostBandLU`: the factors of `shift·I − J` from the pattern's values and from a dense `J` are the same
    arrays, and solve `G x = b` to round-off at a small and a huge step (the Newton polish's `shift = 0`)."""
    mesh, ref = small
    system = rop_system(mesh, 1.2, RopParams())
    J = RopJacobian(system.lap.to_dense())(0.0, (ref.Ra, ref.Ri), system)
    values = RopJacobianValues()(0.0, (ref.Ra, ref.Ri), system)
    lu = rop_linear_solver(system.lap, "host-banded")
    rng = np.random.default_rng(1)
    for shift in (1 / (0.25 * 0.1), 1 / (0.25 * 1e5), 0.0):
        G = shift * jnp.eye(J.shape[0]) - J
        f_values, f_dense = lu.factor_shifted(values, shift), lu.factor_shifted(J, shift)
        np.testing.assert_allclose(f_values[0], f_dense[0], rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(G))))
        b = jnp.asarray(rng.standard_normal(J.shape[0]))
        x = jax.jit(lambda f, b: lu.solve(f, b))(f_values, b)
        assert float(jnp.max(jnp.abs(G @ x - b))) <= 1e-11 * float(jnp.max(jnp.abs(b))), shift


@pytest.mark.parametrize("kind", ["auto", "banded"])
def test_host_lu_solves_like_dense_and_factorises_once_per_matrix(small, kind):
    mesh, ref = small
    system = rop_system(mesh, 1.2, RopParams())
    J = RopJacobian(system.lap.to_dense())(0.0, (ref.Ra, ref.Ri), system)
    values = RopJacobianValues()(0.0, (ref.Ra, ref.Ri), system)
    lu = SparseLU.from_pattern(*rop_jacobian_pattern(system.lap), 2 * system.lap.n, solver=kind)
    assert lu.solver == kind or (kind == "auto" and lu.solver in ("pardiso", "superlu"))
    rng = np.random.default_rng(1)
    for h in (0.1, 1e5):
        G = jnp.eye(J.shape[0]) / (0.25 * h) - J
        for factors in (lu.factor_shifted(values, 1 / (0.25 * h)), lu.factor_shifted(J, 1 / (0.25 * h))):
            before = sparse.POOL.counts["factorizations"]
            for _ in range(3):  # three right-hand sides, one factorisation (the pool keeps it by its values)
                b = jnp.asarray(rng.standard_normal(J.shape[0]))
                x = lu.solve(factors, b)
                assert float(jnp.max(jnp.abs(G @ x - b))) <= 1e-11 * float(jnp.max(jnp.abs(b))), h
            assert sparse.POOL.counts["factorizations"] - before <= 1


def test_rodas4_lands_on_the_same_equilibrium_with_every_linear_solver(small):
    """The factorisation is a means, not the model: banded (in the program), host-banded (LAPACK), sparse (host
    PARDISO/SuperLU) and dense give the same steps and the same polished equilibrium; a new parameter value compiles nothing on the
    sparse path either; an unknown solver name is refused naming the parameter."""
    mesh, ref = small
    sols = {k: solve_rop(mesh, 1.2, solver="rodas4", linear_solver=k)
            for k in ("banded", "host-banded", "sparse", "dense")}
    for k, sol in sols.items():
        assert sol.converged and sol.polished and sol.max_growth < 0, k
        assert sol.n_steps == sols["banded"].n_steps, k
        assert float(jnp.max(jnp.abs(sol.Ra - sols["banded"].Ra))) <= 1e-10 * float(jnp.max(ref.Ra)), k
    with count_compiles() as n:
        s2 = solve_rop(mesh, 1.2, RopParams(k2=0.0151), solver="rodas4", linear_solver="sparse", seed=3)
    assert s2.converged and n == {e: 0 for e in _EVENTS}, n
    with pytest.raises(ParameterError, match="linear_solver"):
        solve_rop(mesh, 1.2, solver="rodas4", linear_solver="cholesky")


def test_rodas4_matches_rk4_and_compiles_once(small):
    mesh, ref = small
    sol = solve_rop(mesh, 1.2, solver="rodas4")
    assert sol.converged and sol.polished and sol.max_growth < 0 and sol.n_steps < ref.n_steps / 50
    assert float(jnp.max(jnp.abs(sol.Ra - ref.Ra))) <= 1e-8 * float(jnp.max(ref.Ra))
    with count_compiles() as n:
        s2 = solve_rop(mesh, 1.2, RopParams(k2=0.0151, D2=0.9), solver="rodas4", rtol=2e-4, t_max=9e4, seed=2)
    assert s2.converged and n == {e: 0 for e in _EVENTS}, n


def test_arnoldi_growth_is_the_slowest_rate_when_the_fast_rates_are_very_fast(small):
    """D2 = 100 puts the fast diffusion rates at ~1e3/s: with the Cayley shift at 1 they crowd μ = −1 more
    closely than the slow rates crowd μ = 1, and ARPACK's largest |μ| were fast modes (−1.6e3 returned for a
    slowest rate of −0.013 on a 120-compartment cell). The check must still return the dense value."""
    mesh, _ = small
    P = RopParams(D2=100.0)
    sol = solve_rop(mesh, 1.3, P, solver="rodas4")
    system = rop_system(mesh, 1.3, P)
    dense = max_growth(system, (sol.Ra, sol.Ri))
    arnoldi = max_growth(system, (sol.Ra, sol.Ri), method="arnoldi")
    assert dense < 0 and abs(arnoldi - dense) <= 1e-8 * abs(dense), (dense, arnoldi)
    assert sol.polished and abs(sol.max_growth - dense) <= 1e-8 * abs(dense)


def test_arnoldi_started_along_the_polish_correction_needs_fewer_products(small, monkeypatch):
    """`max_growth(..., start=)` starts ARPACK along a vector near the slowest modes (`solve_rop` passes the
    polish's correction): the same rate as the dense check to 1e-8, in fewer shifted solves than from all ones;
    a zero start falls back to all ones."""
    import scipy.sparse.linalg as spsl

    mesh, _ = small
    P = RopParams()
    rough = solve_rop(mesh, 1.2, P, solver="rodas4", polish=False, steady_tol=1e-5)
    sol = solve_rop(mesh, 1.2, P, solver="rodas4")
    system = rop_system(mesh, 1.2, P)
    y = (sol.Ra, sol.Ri)
    start = np.concatenate([np.asarray(sol.Ra - rough.Ra), np.asarray(sol.Ri - rough.Ri)])
    products = []
    eigs = spsl.eigs

    def counted(op, **kw):
        n = [0]
        inner = op.matvec
        wrapped = spsl.LinearOperator(op.shape, matvec=lambda v: (n.__setitem__(0, n[0] + 1), inner(v))[1],
                                      dtype=op.dtype)
        out = eigs(wrapped, **kw)
        products.append(n[0])
        return out

    monkeypatch.setattr(spsl, "eigs", counted)
    dense = max_growth(system, y)
    plain = max_growth(system, y, method="arnoldi")
    started = max_growth(system, y, method="arnoldi", start=start)
    zero = max_growth(system, y, method="arnoldi", start=np.zeros_like(start))
    for value in (plain, started, zero, sol.max_growth):
        assert dense < 0 and abs(value - dense) <= 1e-8 * abs(dense), (dense, value)
    assert products[1] < products[0] and products[2] == products[0], products


def test_the_stability_check_on_the_band_lu_equals_superlu_and_dense():
    """`max_growth(method="arnoldi", factor="banded")` (the shift-invert on LAPACK's band LU, what `solve_rop`
    uses with its host band LU) gives the dense slowest rate as the SuperLU one does; a wrong `factor` is refused."""
    mesh = cell_mesh(n_compartments=60)
    system = rop_system(mesh, 1.3, RopParams())
    sol = solve_rop(mesh, 1.3, RopParams(), solver="rodas4")
    y = (sol.Ra, sol.Ri)
    dense = max_growth(system, y)
    for factor in ("superlu", "banded"):
        assert abs(max_growth(system, y, method="arnoldi", factor=factor) - dense) <= 1e-8 * abs(dense), factor
    assert abs(sol.max_growth - dense) <= 1e-8 * abs(dense)
    for method in ("dense", "arnoldi"):  # refused before anything runs, on either method
        with pytest.raises(ParameterError, match="factor"):
            max_growth(system, y, method=method, factor="cholesky")
    # after band-LU steps `solve_rop`'s check runs on the band LU too (one band factorisation per shift; the steps
    # here factorise in the program, so every host band factorisation counted is the check's), after PARDISO or
    # SuperLU steps on SuperLU
    from rhjax.linalg.sparse import BandFactorization

    calls, refactor = [], BandFactorization.refactor
    try:
        BandFactorization.refactor = lambda self, data: calls.append(self.n) or refactor(self, data)
        banded = solve_rop(mesh, 1.3, RopParams(), solver="rodas4", linear_solver="banded")
        assert calls and set(calls) == {2 * mesh.n} and banded.polished
        calls.clear()
        sparse_steps = solve_rop(mesh, 1.3, RopParams(), solver="rodas4", linear_solver="sparse")
        assert not calls and sparse_steps.polished
    finally:
        BandFactorization.refactor = refactor
    assert abs(banded.max_growth - sparse_steps.max_growth) <= 1e-8 * abs(dense)


def test_the_first_rodas4_step_is_a_quarter_of_the_fastest_local_reaction_time():
    """`reaction_time_step` = `RODAS4_FIRST_STEP / ρ`, ρ the largest modulus of an eigenvalue of the local 2×2
    reaction Jacobians (numpy's `eigvals` here), and `solve_rop` without `dt` starts there: the same path as with
    that step given, another path from diffrax's old start of 0.01 s (more steps); its derivative is zero, not NaN
    (the square roots are outside any derivative)."""
    import equinox as eqx
    import jax

    from rhjax.rop import RODAS4_FIRST_STEP, SteadyState, reaction_time_step, rodas4_controller
    from rhjax.rop.model import reaction_jacobian_blocks
    from rhjax.rop.solve import _diffeqsolve, _stiff_solver

    mesh = cell_mesh(n_compartments=60)
    system = rop_system(mesh, 1.3, RopParams())
    y0 = initial_state(mesh, 1.3, RopParams())
    rho = np.abs(np.linalg.eigvals(np.asarray(reaction_jacobian_blocks(system, y0)))).max()
    first = float(reaction_time_step(system, y0))
    assert first == pytest.approx(RODAS4_FIRST_STEP / rho, rel=1e-12)
    default = solve_rop(mesh, 1.3, RopParams(), solver="rodas4", y0=y0)
    given = solve_rop(mesh, 1.3, RopParams(), solver="rodas4", y0=y0, dt=first)
    small = solve_rop(mesh, 1.3, RopParams(), solver="rodas4", y0=y0, dt=0.01)
    assert default.n_steps == given.n_steps < small.n_steps
    np.testing.assert_allclose(default.Ra, given.Ra, rtol=1e-12)
    # through the in-program band LU the whole integration is differentiable: the first step adds no NaN
    term, slv = _stiff_solver(system, "rodas4", rop_linear_solver(system.lap, "banded"))
    event = diffrax.Event(SteadyState(jnp.asarray(1e-5)))

    def total_ra(k2):
        s = eqx.tree_at(lambda q: q.params.k2, system, k2)
        y, *_ = _diffeqsolve(term, slv, rodas4_controller(1e-3, 1e-9), event, tuple(y0), s, None,
                             jnp.asarray(50.0), 64)
        return jnp.sum(y[0])

    assert np.isfinite(float(jax.grad(total_ra)(jnp.asarray(0.015))))


@pytest.mark.slow
@pytest.mark.parametrize("case", ["D2=0.01", "D2=100", "Table 1", "many peaks"])
def test_rodas4_defaults_land_on_the_tight_equilibrium_on_the_hard_cases(case):
    """The default controller and first step (`rodas4_controller`, `reaction_time_step`) against rtol 1e-6 from
    a first step of 0.01 s, on the ROP hard cases: the same equilibrium to 1e-10, linearly stable (measured
    ≤ 1.4e-12, benchmarks/rop_controller_check.py)."""
    mesh = cell_mesh(n_compartments=286, aspect=8.0) if case == "many peaks" else cell_mesh(n_compartments=120,
                                                                                           aspect=4.0)
    P = {"D2=0.01": RopParams(D2=0.01), "D2=100": RopParams(D2=100.0)}.get(case, RopParams())
    sol = solve_rop(mesh, 1.3, P, solver="rodas4")
    ref = solve_rop(mesh, 1.3, P, solver="rodas4", rtol=1e-6, dt=0.01)
    dist = float(jnp.linalg.norm(sol.Ra - ref.Ra) / jnp.linalg.norm(ref.Ra))
    assert sol.converged and sol.polished and sol.max_growth < 0 and dist <= 1e-10, (dist, sol.max_growth)
    # the gain-1 controller from diffrax's first step took 14 / 70 / 62 / 80 steps to the handover at residual 1e-5
    # (908e61d): no more now at that handover (the default hands over at 1e-6, `POLISH_TOL`)
    early = solve_rop(mesh, 1.3, P, solver="rodas4", polish_tol=1e-5)
    assert early.n_steps <= {"D2=0.01": 14, "D2=100": 70, "Table 1": 62, "many peaks": 80}[case]
    np.testing.assert_allclose(early.Ra, sol.Ra, rtol=1e-10, atol=1e-12)


def test_linear_solvers_backward_stable_at_unstable_and_stable_states(small):
    """`shift·I − J` at the Turing-unstable start and at the equilibrium, for the shifts the solvers meet: 0 (the
    Newton polish), just above the growth rate (where `σI − J` is nearly singular) and `1/(hγ)` of a short and a
    long Rodas4 step. The in-program block elimination (`BandedLU`: no pivoting across blocks), the native band
    LU and the host sparse solver all solve it backward stably (measured ≤ 2.6e-16 on 40 and 286 compartments,
    condition numbers to 2.8e6)."""
    mesh, ref = small
    system = rop_system(mesh, 1.2, RopParams())
    rows, cols = rop_jacobian_pattern(system.lap)
    n = 2 * mesh.n
    b = np.random.default_rng(0).standard_normal(n)
    for y in (tuple(jnp.asarray(u) for u in initial_state(mesh, 1.2, RopParams())), (ref.Ra, ref.Ri)):
        values = RopJacobianValues()(0.0, y, system)
        J = np.zeros((n, n))
        np.add.at(J, (rows, cols), np.asarray(values))
        growth = max_growth(system, y)
        for kind in ("banded", "host-banded", "sparse"):
            lin = rop_linear_solver(system.lap, kind)
            for shift in (0.0, growth + 0.01 * abs(growth), 1 / (0.25 * 0.1), 1 / (0.25 * 100.0)):
                x = np.asarray(lin.solve(lin.factor_shifted(values, shift), jnp.asarray(b)))
                A = shift * np.eye(n) - J
                backward = np.linalg.norm(A @ x - b) / (np.linalg.norm(A, 2) * np.linalg.norm(x))
                assert backward < 1e-14, (kind, shift, backward)
