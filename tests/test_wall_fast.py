"""The wall equilibrium compiles once per mesh (issue 12): all wall scenes on one mesh share one forward
program, and the per-element field gradients come from the same adjoint as the parameter gradient."""

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import count_compiles, primitive_counts

from rhjax.scenes.registry import SCENES
from rhjax.scenes.run import run_scene
from rhjax.wall import alignment_field_gradients, wall_model

H = 4.0  # the coarse mesh of tests/test_implicit_shell.py (shares its compiled model in one session)


def test_wall_scenes_on_one_mesh_share_one_forward_program():
    """Every patch-geometry wall scene (uniform and patch material, conservative and follower load, the sweep,
    the profiles) on one mesh: the shell Newton is compiled once, whatever the values and the load path."""
    names = [n for n, s in SCENES.items() if s.kind == "shell" and s.values.get("geometry", "patch") == "patch"]
    assert len(names) == 9
    metrics = {}
    with count_compiles() as compiles:
        for name in names:
            metrics[name] = run_scene(name, {"h": H, "grading": 2.0, **({"sweep_points": 3} if name == "fig4d" else {})}).metrics
    newton = [c for c in compiles if "newton" in c]
    assert newton == ["jit(_newton_program)"], compiles
    # so are the stress and alignment read-outs, uniform and patch material alike
    readouts = sorted(c for c in compiles if "membrane_stresses" in c or "alignment_at" in c)
    assert readouts == ["jit(_alignment_at)", "jit(_membrane_stresses)"], compiles
    # the load paths really differ (uniform: conservative; fig4a: follower) and both converged
    assert metrics["uniform"]["load_steps"] == 1 and metrics["fig4a"]["load_steps"] == 1
    assert metrics["fig3b"]["radial_alignment"] < metrics["uniform"]["radial_alignment"] < metrics["fig3c"]["radial_alignment"]


@pytest.fixture(scope="module")
def model():
    return wall_model(h=H)


def test_field_gradients_match_central_differences(model):
    """∂a/∂E_e and ∂a/∂p_e (one adjoint) against central differences of the same compiled program, on
    elements inside the patch, in the alignment annulus and far out."""
    theta = model.params(E_ratio=0.7, P_ratio=2.0)
    a, fg, u, info = alignment_field_gradients(model, theta)
    assert bool(info.converged) and fg.E.shape == fg.p.shape == (model.system.n_triangles,)
    # the same value and parameter gradient as alignment_and_grad (one program, zero increments)
    a2, g, _, _ = model.alignment_and_grad(theta)
    assert a == pytest.approx(a2, abs=1e-14)  # round-off: PARDISO's scaling comes from its first matrix
    # chain rule: ∂a/∂E (uniform background modulus) = Σ_e ∂a/∂E_e ∂E_e/∂E
    chi = np.asarray(model.chi)
    dE_dE = 1.0 + (float(theta.E_ratio) - 1.0) * chi
    assert float(jnp.sum(fg.E * dE_dE)) == pytest.approx(float(g.E), rel=1e-9)
    c = np.asarray(model.system.centroids()) - np.asarray(model.center)
    r = np.hypot(c[:, 0], c[:, 1]) / model.R0
    picks = [int(np.argmin(np.abs(r - x))) for x in (0.3, 1.2, 3.0)]
    T = model.system.n_triangles
    for name, grad, eps in (("E", fg.E, 1e-3), ("p", fg.p, 1e-6)):
        for e in picks:
            d = np.zeros(T)
            d[e] = eps
            fields = lambda s: (s * d, np.zeros(T)) if name == "E" else (np.zeros(T), s * d)  # noqa: E731
            fp = alignment_field_gradients(model, theta, u, fields(1.0))[0]
            fm = alignment_field_gradients(model, theta, u, fields(-1.0))[0]
            fd = (fp - fm) / (2 * eps)
            print(f"{name}_{e} (r/R {r[e]:.2f}): adjoint {float(grad[e]): .10e} fd {fd: .10e}")
            assert float(grad[e]) == pytest.approx(fd, rel=1e-6, abs=1e-6 * float(jnp.max(jnp.abs(grad))))


def test_new_radius_and_parameter_values_compile_nothing(model):
    """The radius morph's geometry is traced in the program: another radius (and other moduli/pressures) on
    the same mesh reuses the value and gradient programs."""
    model.alignment_and_grad(model.params(E_ratio=0.7, P_ratio=2.0))
    model.alignment_value(model.params(E_ratio=0.7, P_ratio=2.0))
    with count_compiles() as compiles:
        model.alignment_and_grad(model.params(E_ratio=0.8, P_ratio=1.5, radius=1.1 * model.R0))
        model.alignment_value(model.params(radius=0.9 * model.R0))
    assert compiles == [], compiles


def test_value_gradient_and_scenes_share_one_newton_program():
    """`solve_shell` (every wall scene), the wall's `solve`, `alignment_value` and `alignment_and_grad` on one
    mesh run one compiled Newton; the gradient program differentiates the root it found and holds no Newton
    loop, and the tangent the Newton assembled at the root is K(u*) exactly."""
    import equinox as eqx

    from rhjax.shell import ShellMaterial, pressure_load, solve_shell
    from rhjax.shell.assembly import residual_and_tangent
    from rhjax.shell.newton import NewtonOptions, find_equilibrium
    from rhjax.wall import _gradient_program, _no_fields, _setup_program

    model = wall_model(h=4.5, grading=2.0)  # a mesh no other test builds: every program here is new
    theta = model.params(E_ratio=0.7, P_ratio=2.0)
    with count_compiles() as compiles:
        solve_shell(model.mesh, ShellMaterial.with_patch(model.mesh, 100.0, 70.0), pressure_load(model.mesh, 0.2))
        # other tolerances and limits are arguments, not keys (found by probing: a scene's newton_rtol 1e-9
        # against the model's 1e-11 compiled a second Newton, and every new newton_rtol a third)
        solve_shell(model.mesh, ShellMaterial.with_patch(model.mesh, 100.0, 80.0), pressure_load(model.mesh, 0.2),
                    options=NewtonOptions(rtol=1e-9, atol=1e-12, xtol=1e-10, max_iterations=30, min_step=1 / 32,
                                          reuse_tangent=0.0))
        run_scene("fig3c", {"h": 4.5, "grading": 2.0, "newton_rtol": 1e-8})
        model.solve(theta)
        a, _, _ = model.alignment_value(theta)
        a2, g, u, info = model.alignment_and_grad(theta)
    assert [c for c in compiles if "newton" in c] == ["jit(_newton_program)"], compiles
    assert [c for c in compiles if "gradient" in c] == ["jit(_gradient_program)"], compiles
    assert a2 == pytest.approx(a, rel=1e-12)
    system, params, guess = _setup_program(model, theta, _no_fields(model))
    # the shared program honours each caller's numbers (a mutation reading the static defaults passed the counts)
    with count_compiles() as again:
        loose = find_equilibrium(system, params, guess, NewtonOptions(rtol=1e-6, atol=1e-9))[1]
        capped = find_equilibrium(system, params, guess, NewtonOptions(max_iterations=1))[1]
        auto = find_equilibrium(system, params, guess, NewtonOptions(solver=model.options.solver))[1]
    assert again == [], again
    from rhjax.shell.assembly import external_force_norm

    f_ext = float(eqx.filter_jit(external_force_norm)(system, params))
    assert float(loose.tolerance) == pytest.approx(1e-6 * f_ext + 1e-9, rel=1e-12)
    assert float(auto.tolerance) == pytest.approx(1e-11 * f_ext + 1e-13, rel=1e-12)
    assert int(loose.iterations) < int(auto.iterations) and bool(loose.converged) and bool(auto.converged)
    assert int(capped.iterations) == 1 and not bool(capped.converged)
    u_star, info, tangent, root = find_equilibrium(system, params, guess, model.options, tangent_at_root=True)
    exact = eqx.filter_jit(residual_and_tangent)(system, u_star, params)[1]
    assert np.array_equal(np.asarray(root), np.asarray(exact))
    assert not np.any(find_equilibrium(system, params, guess, model.options)[3])  # not asked: zeros
    # no Newton loop (`while`) and no tangent assembly (its element jvps run as a `lax.map`: `scan`) in the
    # gradient program; the Newton program has both
    held = primitive_counts(_gradient_program, model, theta, _no_fields(model), u_star, tangent, root)
    assert "while" not in held and "scan" not in held and held.get("ffi_call") == 1, held
    newton = primitive_counts(find_equilibrium, system, params, guess, model.options)
    assert newton.get("while", 0) >= 1 and newton.get("scan", 0) >= 1, newton


def _shell_tangents(seed):
    """A follower-path shell tangent at a random state on the h = 4 patch wall, a second one 1e-7 away, the
    first as scipy CSR, and three right-hand sides."""
    import equinox as eqx

    from rhjax.linalg.sparse import to_scipy
    from rhjax.mesh.wall import patch_mesh
    from rhjax.shell import ShellMaterial, pressure_load, shell_params, shell_system
    from rhjax.shell.assembly import residual_and_tangent

    mesh = patch_mesh(h=4.0)
    system = shell_system(mesh)
    params = shell_params(ShellMaterial.with_patch(mesh, 100.0, 70.0), pressure_load(mesh, 0.2, patch_ratio=2.0))
    rng = np.random.default_rng(seed)
    u = 0.05 * rng.standard_normal(system.n_free)
    tangent = eqx.filter_jit(residual_and_tangent)
    data, data2 = (tangent(system, jnp.asarray(v), params)[1] for v in (u, u * (1 + 1e-7)))
    return system, data, data2, to_scipy(data, system.pattern), rng.standard_normal((3, system.n_free))


@pytest.mark.parametrize("solver", ["superlu", "pardiso"])
def test_solvers_transpose_batch_and_refinement(solver):
    """Both direct solvers solve A x = b and Aᵀ x = b on a shell tangent; a batch factorises each distinct
    matrix once (in threads); a solve `near` a kept factorisation refines on it and factorises nothing."""
    import jax

    from rhjax.linalg.sparse import POOL, pardiso_available, solve

    if solver == "pardiso" and not pardiso_available():
        pytest.skip("pypardiso not installed")
    system, data, data2, K, b = _shell_tangents(seed=0)
    POOL.clear()
    f0 = POOL.counts["factorizations"]
    x = jax.jit(lambda d, b: solve(system.pattern, d, b, solver=solver))(data, b)  # 3 rhs, one matrix
    xt = jax.jit(lambda d, b: solve(system.pattern, d, b, transpose=True, solver=solver))(data, b[0])
    jax.block_until_ready((x, xt))  # dispatch is asynchronous: count the host's factorisations once they ran
    assert POOL.counts["factorizations"] - f0 == 1  # the transposed solve reused the factors
    np.testing.assert_allclose(K @ np.asarray(x).T, b.T, atol=1e-9 * np.abs(b).max())
    np.testing.assert_allclose(K.T @ np.asarray(xt), b[0], atol=1e-9 * np.abs(b).max())
    # a batch of two distinct matrices: two factorisations, solved in threads
    batch = jax.vmap(lambda d: solve(system.pattern, d, b[0], solver=solver))
    xb = jax.block_until_ready(batch(jnp.stack([data, data2])))
    assert POOL.counts["factorizations"] - f0 == 2  # data was kept, data2 is new
    np.testing.assert_allclose(K @ np.asarray(xb[0]), b[0], atol=1e-9 * np.abs(b).max())
    # near: data2's factors are kept; a solve with data refines on them
    POOL.clear()
    solve_near = jax.jit(lambda d, n, b: solve(system.pattern, d, b, transpose=True, solver=solver, near=n))
    jax.block_until_ready(jax.jit(lambda d, b: solve(system.pattern, d, b, solver=solver))(data2, b[0]))
    f1, r1 = POOL.counts["factorizations"], POOL.counts["refined_solves"]
    xn = jax.block_until_ready(solve_near(data, data2, b[1]))
    assert POOL.counts["factorizations"] == f1 and POOL.counts["refined_solves"] == r1 + 1
    np.testing.assert_allclose(K.T @ np.asarray(xn), b[1], atol=1e-11 * np.abs(b).max())


@pytest.mark.parametrize("solver", ["superlu", "banded", "pardiso"])
def test_a_matrix_that_differs_only_inside_is_factorised_anew(solver):
    """The factor pool finds a kept factorisation by comparing the values: two matrices with the same first and
    last value but one entry changed inside must not share factors. Found by a mutation audit: a pool that
    compared the ends only passed every test (each pair the tests built differed in the last diagonal, which
    carries the Rosenbrock shift). Checked against scipy's sparse solve of each matrix."""
    import jax
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from rhjax.linalg.sparse import POOL, build_pattern, pardiso_available, solve, to_scipy

    if solver == "pardiso" and not pardiso_available():
        pytest.skip("pypardiso not installed")
    A = (sp.random(30, 30, density=0.15, random_state=1) + 10.0 * sp.eye(30)).tocsr()
    rows, cols = A.nonzero()
    pattern = build_pattern(rows, cols, 30)
    d1 = np.zeros(pattern.nnz)
    np.add.at(d1, pattern.entry_map, np.asarray(A[rows, cols]).ravel())
    d2 = d1.copy()
    d2[pattern.nnz // 2] += 3.0  # inside: the first and last values are the same
    b = np.random.default_rng(2).standard_normal(30)
    POOL.clear()
    run = jax.jit(lambda d, b: solve(pattern, d, b, solver=solver))
    for d in (d1, d2, d1):
        x = np.asarray(jax.block_until_ready(run(jnp.asarray(d), jnp.asarray(b))))
        want = spla.spsolve(to_scipy(d, pattern).tocsc(), b)
        np.testing.assert_allclose(x, want, rtol=1e-12, atol=1e-12)


def test_symmetric_pardiso_reads_the_upper_triangle_and_solves_like_the_unsymmetric_one():
    """`symmetric=True` (the conservative path's tangent) takes PARDISO's symmetric indefinite factorisation of
    the upper triangle: on an indefinite symmetric shell-tangent-like matrix it solves like the unsymmetric
    factorisation and like scipy, and it never reads the lower triangle (scrambling it changes nothing)."""
    import jax

    from rhjax.linalg.sparse import POOL, PardisoFactorization, pardiso_available, solve, to_scipy

    if not pardiso_available():
        pytest.skip("pypardiso not installed")
    import scipy.sparse as sps
    import scipy.sparse.linalg as spsl

    system, data, _, K, b = _shell_tangents(seed=1)
    S = 0.5 * (K + K.T)  # symmetric, on the same (symmetric) pattern
    ev = np.linalg.eigvalsh(S.toarray())
    k = ev.size // 2
    S = (S - 0.5 * (ev[k] + ev[k + 1]) * sps.eye(S.shape[0])).tocsr()  # indefinite: half its spectrum < 0
    sym = np.asarray(S[system.pattern.rows, system.pattern.indices]).ravel()  # in CSR order
    assert np.allclose(to_scipy(sym, system.pattern).toarray(), S.toarray())
    lower = np.asarray(system.pattern.indices) < np.asarray(system.pattern.rows)
    scrambled = np.where(lower, 1e3 * np.random.default_rng(0).standard_normal(sym.size), sym)
    POOL.clear()
    run = jax.jit(lambda d, r, s: solve(system.pattern, d, r, symmetric=s, solver="pardiso"))
    x_sym = np.asarray(run(sym, b[0], True))
    x_unsym = np.asarray(run(sym * (1 + 1e-15), b[0], False))  # other values: not the kept factorisation
    exact = spsl.spsolve(S.tocsc(), b[0])
    np.testing.assert_allclose(x_sym, exact, rtol=1e-9, atol=1e-9 * np.abs(exact).max())
    np.testing.assert_allclose(x_unsym, exact, rtol=1e-9, atol=1e-9 * np.abs(exact).max())
    f = PardisoFactorization(system.pattern, symmetric=True).refactor(scrambled)
    np.testing.assert_allclose(f.solve(b[0]), x_sym, rtol=1e-12, atol=1e-12 * np.abs(x_sym).max())
    np.testing.assert_allclose(f.solve(b[0], transpose=True), x_sym, rtol=1e-12, atol=1e-12 * np.abs(x_sym).max())


@pytest.mark.parametrize("solver", ["superlu", "pardiso", "banded"])
def test_indefinite_and_singular_matrices(solver):
    """Every host solver on the matrices the Newton can meet away from a stable equilibrium: an indefinite
    symmetric shell-tangent-like matrix (SuperLU's symmetric mode pivots on the diagonal only) solves like scipy,
    and an exactly singular matrix without a zero row (two equal rows) gives NaN — PARDISO, which perturbs a
    pivot it cannot use and carries on, returned |x| ~ 1e20 with ‖Ax − b‖ ~ 3e4 ‖b‖ before its residual check."""
    import jax
    import scipy.sparse as sps
    import scipy.sparse.linalg as spsl

    from rhjax.linalg.sparse import POOL, build_pattern, pardiso_available, solve

    if solver == "pardiso" and not pardiso_available():
        pytest.skip("pypardiso not installed")
    system, _, _, K, b = _shell_tangents(seed=1)
    S = 0.5 * (K + K.T)
    ev = np.linalg.eigvalsh(S.toarray())
    k = ev.size // 2
    S = (S - 0.5 * (ev[k] + ev[k + 1]) * sps.eye(S.shape[0])).tocsr()  # half the spectrum below zero
    sym = np.asarray(S[system.pattern.rows, system.pattern.indices]).ravel()
    exact = spsl.spsolve(S.tocsc(), b[0])
    for symmetric in (True, False):
        POOL.clear()
        x = np.asarray(jax.jit(lambda d, r: solve(system.pattern, d, r, symmetric=symmetric, solver=solver))(sym, b[0]))
        np.testing.assert_allclose(x, exact, rtol=1e-9, atol=1e-9 * np.abs(exact).max())
    n = 30
    A = sps.diags([np.ones(n - 1), np.tile([1e-8, -1e-8], n // 2), np.ones(n - 1)], [-1, 0, 1]).tolil()
    A[5, :] = A[4, :]  # rank n − 1, every row nonzero
    A = A.tocsr()
    rows, cols = A.nonzero()
    pattern = build_pattern(rows, cols, n)
    data = np.asarray(A[pattern.rows, pattern.indices]).ravel()
    rhs = np.random.default_rng(0).standard_normal((2, n))
    POOL.clear()
    x = np.asarray(jax.jit(lambda d, r: solve(pattern, d, r, solver=solver))(data, rhs))
    assert np.all(np.isnan(x)), (solver, np.abs(x).max())
    for transpose in (False, True):  # and the transposed solve of the same factors
        POOL.clear()
        x = np.asarray(jax.jit(lambda d, r: solve(pattern, d, r, solver=solver, transpose=transpose))(data, rhs[0]))
        assert np.all(np.isnan(x)), (solver, transpose)
    if solver == "pardiso":  # the residual check keeps its own copy of the values: the caller's buffer (an XLA
        # buffer view, reused after the call) may change while the factors stay in the pool
        from rhjax.linalg.sparse import PardisoFactorization

        buffer = data.copy()
        f = PardisoFactorization(pattern).refactor(buffer)
        checked = f._perturbed.toarray()  # the matrix its solves are checked against (perturbed pivots: kept)
        buffer[:] = np.random.default_rng(1).standard_normal(buffer.size)
        np.testing.assert_array_equal(f._perturbed.toarray(), checked)
        assert np.all(np.isnan(f.solve(rhs[0])))


def test_pardiso_handles_after_the_first_do_not_search_for_mkl_again(monkeypatch, tmp_path):
    """pypardiso searches the Python environment for MKL's library (a recursive glob, 0.16 s) for every solver
    it makes; after the first handle rhjax points it at the loaded library (`PYPARDISO_MKL_RT`), so a new pool
    slot, pattern or load path makes no search — and a value the user set is kept."""
    import os

    from rhjax.linalg.sparse import PardisoFactorization, build_pattern, pardiso_available

    if not pardiso_available():
        pytest.skip("pypardiso not installed")
    import pypardiso.pardiso_wrapper as wrapper

    pattern = build_pattern(np.arange(4), np.arange(4), 4)
    monkeypatch.delenv("PYPARDISO_MKL_RT", raising=False)
    first = PardisoFactorization(pattern)
    assert os.environ["PYPARDISO_MKL_RT"] == first._s.libmkl._name

    def no_search(*args, **kwargs):
        raise AssertionError("pypardiso searched for MKL again")

    monkeypatch.setattr(wrapper, "glob", type("G", (), {"glob": staticmethod(no_search)}))
    monkeypatch.setattr(wrapper, "find_library", no_search)
    x = PardisoFactorization(pattern, symmetric=True).refactor(np.array([2.0, 4.0, 5.0, 8.0])).solve(np.ones(4))
    np.testing.assert_allclose(x, [0.5, 0.25, 0.2, 0.125])
    mine = tmp_path / "libmkl_rt.so"  # the user's own choice (here the same library by another name) stays
    mine.symlink_to(first._s.libmkl._name)
    monkeypatch.setenv("PYPARDISO_MKL_RT", str(mine))
    assert PardisoFactorization(pattern)._s.libmkl._name == str(mine)
    assert os.environ["PYPARDISO_MKL_RT"] == str(mine)


def test_pardiso_threads_limits_mkl_while_it_runs_nests_and_restores():
    """`pardiso_threads(n)`: PARDISO's factorisations see at most n MKL threads inside the block (the smallest of
    nested or overlapping blocks), MKL's own setting again after the last one, also when the block raises; a
    factorisation inside still solves."""
    import threading

    from rhjax.linalg import sparse

    if not sparse.pardiso_available():
        pytest.skip("pypardiso not installed")
    lib = sparse._mkl_runtime()
    before = int(lib.MKL_Get_Max_Threads())
    seen = []
    orig = sparse.PardisoFactorization.refactor

    def refactor(self, data):
        seen.append(int(lib.MKL_Get_Max_Threads()))
        return orig(self, data)

    pattern = sparse.build_pattern(np.arange(4), np.arange(4), 4)
    f = sparse.PardisoFactorization(pattern)
    try:
        sparse.PardisoFactorization.refactor = refactor
        # (MKL's setting at the start need not be the number of cores, seen at 1 in a pytest-xdist worker, and
        # MKL caps a request at the cores: the outer block asks for the setting itself)
        with sparse.pardiso_threads(before):
            assert int(lib.MKL_Get_Max_Threads()) == before
            with sparse.pardiso_threads(1):
                x = f.refactor(np.array([2.0, 4.0, 5.0, 8.0])).solve(np.ones(4))
            assert int(lib.MKL_Get_Max_Threads()) == before
            inside, leave = threading.Event(), threading.Event()

            def other():  # another thread's block, overlapping this one
                with sparse.pardiso_threads(1):
                    inside.set()
                    leave.wait(30)

            t = threading.Thread(target=other)
            t.start()
            inside.wait(30)
            assert int(lib.MKL_Get_Max_Threads()) == 1
            leave.set()
            t.join()
            assert int(lib.MKL_Get_Max_Threads()) == before
        with pytest.raises(RuntimeError), sparse.pardiso_threads(1):
            raise RuntimeError("inside")
    finally:
        sparse.PardisoFactorization.refactor = orig
    assert seen == [1]
    np.testing.assert_allclose(x, [0.5, 0.25, 0.2, 0.125])
    assert int(lib.MKL_Get_Max_Threads()) == before and not sparse._MKL_LIMITS


def test_a_pardiso_handle_refactored_under_a_lower_thread_limit_is_analysed_again():
    """PARDISO sizes its work arrays for the MKL thread count of its analysis: a numeric factorisation with fewer
    threads than that crashed MKL (segmentation fault, a 2-D Laplacian of 22,500 unknowns analysed with 2 threads
    and factorised with 1). A handle analysed outside `pardiso_threads(1)` and refactored inside it is analysed
    again with one thread, and every phase runs with its analysis's count; the solves stay right throughout."""
    import scipy.sparse as sps

    from rhjax.linalg import sparse

    if not sparse.pardiso_available():
        pytest.skip("pypardiso not installed")
    m = 120
    T = sps.diags([-1.0, 2.5, -1.0], [-1, 0, 1], shape=(m, m))
    A = (sps.kron(T, sps.eye(m)) + sps.kron(sps.eye(m), T)).tocsr()
    A.sort_indices()
    pattern = sparse.build_pattern(*A.nonzero(), m * m)
    data = np.asarray(A[pattern.rows, pattern.indices]).ravel()
    b = np.linspace(1.0, 2.0, m * m)
    before = int(sparse._mkl_runtime().MKL_Get_Max_Threads())
    f = sparse.PardisoFactorization(pattern).refactor(data)
    assert f._threads == before
    for limit in (1, None, 1):
        with sparse.pardiso_threads(limit) if limit else contextlib.nullcontext():
            x = f.refactor(data).solve(b)
        assert f._threads == (limit or before)
        np.testing.assert_allclose(A @ x, b, rtol=0, atol=1e-10)


def test_band_lu_solves_an_unsymmetric_matrix_and_its_transpose_like_dense():
    """`solver="banded"` (LAPACK's band LU after an RCM ordering) on a scrambled banded matrix with an
    unsymmetric pattern and unsymmetric values, which needs partial pivoting (a zero diagonal entry), equals a
    dense solve, transposed too; the ordering really narrows the band."""
    import jax

    from rhjax.linalg.sparse import BandFactorization, build_pattern, solve, to_scipy

    rng = np.random.default_rng(5)
    n = 40
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    keep = ((j - i >= -2) & (j - i <= 3) & (rng.random((n, n)) < 0.8)) | (i == j)
    scramble = rng.permutation(n)
    rows, cols = scramble[i[keep]], scramble[j[keep]]
    vals = rng.standard_normal(rows.size)
    vals[(rows == cols) & (rows == scramble[7])] = 0.0  # a zero pivot without row exchanges
    pattern = build_pattern(rows, cols, n)
    data = np.bincount(pattern.entry_map, weights=vals, minlength=pattern.nnz)
    A = to_scipy(data, pattern).toarray()
    assert BandFactorization(pattern).ku <= 5 < n // 2
    b = rng.standard_normal(n)
    for transpose in (False, True):
        x = np.asarray(jax.jit(lambda d, r: solve(pattern, d, r, solver="banded", transpose=transpose))(data, b))
        np.testing.assert_allclose(x, np.linalg.solve(A.T if transpose else A, b), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("solver", ["superlu", "pardiso", "banded"])
def test_host_solves_in_a_loop_and_in_a_block_equal_dense(solver):
    """Every right-hand side that shares a matrix is solved in one block call (`(n, k)`), and inside a compiled
    loop the custom call's buffer views are kept by address (`_buffer_views`): each iteration's solve, a block of
    k right-hand sides (both orientations) and a later program with other shapes all equal dense solves."""
    import jax
    import jax.numpy as jnp

    from rhjax.linalg import sparse
    from rhjax.linalg.sparse import build_pattern, solve, to_scipy

    if solver == "pardiso" and not sparse.pardiso_available():
        pytest.skip("pypardiso not installed")
    rng = np.random.default_rng(11)
    n = 30
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    keep = (np.abs(i - j) <= 2) & (rng.random((n, n)) < 0.9) | (i == j)
    pattern = build_pattern(i[keep], j[keep], n)
    vals = rng.standard_normal(int(keep.sum())) + 6.0 * (i[keep] == j[keep])
    data = np.bincount(pattern.entry_map, weights=vals, minlength=pattern.nnz)
    A = to_scipy(data, pattern).toarray()
    b = rng.standard_normal(n)

    @jax.jit
    def iterate(d, r):  # x_{k+1} = A⁻¹ (x_k + r) / 2, ten solves with one matrix on buffers that XLA reuses
        return jax.lax.fori_loop(0, 10, lambda _, x: 0.5 * solve(pattern, d, x + r, solver=solver), r)

    iterate(data, b).block_until_ready()  # compiled and run once: its views are kept
    on_cpu_custom_call = sparse._CUSTOM_CALL is not None and jax.default_backend() == "cpu"
    sparse._VIEWS.clear()
    x, want = np.asarray(iterate(data, b)), b
    if on_cpu_custom_call:  # ten solves in the loop, a handful of distinct buffers: views made once, not per solve
        assert 0 < len(sparse._VIEWS) < 10
    for _ in range(10):
        want = 0.5 * np.linalg.solve(A, want + b)
    np.testing.assert_allclose(x, want, rtol=1e-10, atol=1e-12)
    B = rng.standard_normal((5, n))
    for transpose in (False, True):
        X = jax.jit(jax.vmap(lambda r: solve(pattern, data, r, solver=solver, transpose=transpose)))(B)
        np.testing.assert_allclose(np.asarray(X), np.linalg.solve(A.T if transpose else A, B.T).T, rtol=1e-10,
                                   atol=1e-12)
    np.testing.assert_allclose(np.asarray(jax.jit(lambda d, r: solve(pattern, d, r, solver=solver))(2 * data, b)),
                               np.linalg.solve(2 * A, b), rtol=1e-10, atol=1e-12)
    assert len(sparse._VIEWS) <= sparse._VIEWS_MAX


@pytest.mark.parametrize("solver", ["superlu", "pardiso", "banded"])
def test_a_singular_matrix_gives_nan_and_its_factors_are_not_kept(solver):
    """A singular matrix solves to NaN (the Newton's failure flag) and is not kept in the factor pool: solving
    with it again refactorises (and gives NaN again); a regular matrix on the same pattern then solves."""
    import jax

    from rhjax.linalg.sparse import POOL, build_pattern, pardiso_available, solve

    if solver == "pardiso" and not pardiso_available():
        pytest.skip("pypardiso not installed")
    pattern = build_pattern(np.array([0, 1, 1, 2]), np.array([0, 1, 2, 2]), 3)
    values = lambda v: np.bincount(pattern.entry_map, weights=v, minlength=pattern.nnz)  # noqa: E731
    run = jax.jit(lambda d, b: solve(pattern, d, b, solver=solver))
    POOL.clear()
    f0 = POOL.counts["factorizations"]
    singular = values(np.array([1.0, 0.0, 1.0, 0.0]))  # the last row is zero
    assert np.all(np.isnan(np.asarray(run(singular, np.ones(3)))))
    assert np.all(np.isnan(np.asarray(run(singular, np.ones(3)))))
    assert POOL.counts["factorizations"] - f0 == 2  # not served from a kept (singular) factorisation
    regular = values(np.array([1.0, 2.0, 1.0, 3.0]))
    np.testing.assert_allclose(np.asarray(run(regular, np.ones(3))), [1.0, 1 / 3, 1 / 3], rtol=1e-14)


@pytest.mark.parametrize("native", [True, False])
def test_tangent_scatter_equals_a_dense_assembly(native, monkeypatch):
    """`scatter_tangent` (the native kernel, and the XLA scatter that serves where it is unavailable) against a dense
    numpy assembly of the same element blocks on a random stencil: own columns at (row, own col), their far rows
    also transposed, far-far blocks `M[lo, hi] n nᵀ` — also where a node is repeated in a stencil (the entries add)
    — and nothing from a clamped node; under `vmap` member by member."""
    from rhjax.linalg.sparse import to_scipy
    from rhjax.shell import assembly as A

    rng = np.random.default_rng(3)
    S, T, n_nodes = 12, 6, 9
    slot_node = rng.integers(-1, n_nodes, (S, T))
    slot_node[0, 1], slot_node[5, 2] = slot_node[1, 1], slot_node[3, 2]  # repeated nodes (own and far)
    pattern, offsets = A._tangent_pattern(slot_node, n_nodes)
    k_own, M, nrm = rng.standard_normal((9, 3 * S, T)), rng.standard_normal((S - 3, S - 3, T)), rng.standard_normal((3, T))
    dense = np.zeros((3 * n_nodes, 3 * n_nodes))
    for e in range(T):
        K = np.zeros((3 * S, 3 * S))  # K[row, col] of the element
        K[:, :9] = k_own[:, :, e].T
        K[:9, 9:] = k_own[:, 9:, e]
        Mu = np.triu(M[:, :, e]) + np.triu(M[:, :, e], 1).T  # the far blocks read M on and above its diagonal
        K[9:, 9:] = np.kron(Mu, np.outer(nrm[:, e], nrm[:, e]))
        dof = np.repeat(3 * slot_node[:, e], 3) + np.tile(np.arange(3), S)
        dof[np.repeat(slot_node[:, e] < 0, 3)] = -1
        ok = dof >= 0
        np.add.at(dense, (dof[ok][:, None], dof[ok][None, :]), K[np.ix_(ok, ok)])
    system = type("Stencil", (), dict(pattern=pattern, csr_offsets=jnp.asarray(offsets, jnp.int32)))()
    if not native:
        monkeypatch.setattr(A._TARGETS, "available", lambda: False)
    data = jax.jit(lambda *b: A.scatter_tangent(system, *b))(k_own, M, nrm)
    np.testing.assert_allclose(to_scipy(np.asarray(data), pattern).toarray(), dense, rtol=0, atol=1e-13)
    assert pattern.nnz == np.count_nonzero(np.abs(dense) > 0)  # no entry outside the elements' node pairs
    batch = jax.jit(jax.vmap(lambda k: A.scatter_tangent(system, k, M, nrm)))(np.stack([k_own, 2 * k_own]))
    np.testing.assert_allclose(np.asarray(batch[1]) - np.asarray(batch[0]),
                               np.asarray(jax.jit(lambda k: A.scatter_tangent(system, k, 0 * M, nrm))(k_own)),
                               rtol=0, atol=1e-13)
    if native:
        assert A._TARGETS.available()


@pytest.mark.parametrize("patch_ratio", [None, 2.0])
def test_chord_steps_reach_the_same_equilibrium_with_fewer_tangents(patch_ratio):
    """`NewtonOptions.reuse_tangent` (chord steps on the kept factorisation) against plain Newton
    (`reuse_tangent=0`) on both load paths: the same tolerance, the same solution to round-off, fewer
    tangents, and one factorisation per tangent (none for a chord step)."""
    from rhjax.linalg.sparse import POOL
    from rhjax.mesh.wall import patch_mesh
    from rhjax.shell import NewtonOptions, ShellMaterial, pressure_load, solve_shell

    mesh = patch_mesh(h=4.0)
    mat = ShellMaterial.with_patch(mesh, 100.0, 70.0)
    sols = {}
    for reuse in (0.0, 0.2):
        ld = pressure_load(mesh, 0.2 * (1 + 1e-9 * reuse), patch_ratio=patch_ratio)  # new values: nothing kept
        f0 = POOL.counts["factorizations"]
        sols[reuse] = solve_shell(mesh, mat, ld, options=NewtonOptions(reuse_tangent=reuse))
        assert POOL.counts["factorizations"] - f0 == sols[reuse].tangents
    plain, chord = sols[0.0], sols[0.2]
    print(f"plain: {plain.iterations} steps, {plain.tangents} tangents; chord: {chord.iterations} steps, "
          f"{chord.tangents} tangents; |r| {plain.residual_norm:.2e} / {chord.residual_norm:.2e}")
    assert plain.tangents == plain.iterations
    assert chord.tangents < plain.tangents and chord.iterations > chord.tangents
    # both met the same residual test (solve_shell returns converged solutions only)
    scale = float(np.abs(np.asarray(plain.x)[:, 2]).max())
    assert float(np.abs(np.asarray(chord.x) - np.asarray(plain.x)).max()) <= 1e-9 * scale


def test_a_tangent0_of_the_wrong_size_is_refused_naming_it(model):
    from rhjax.errors import ParameterError
    from rhjax.shell.newton import newton

    params = model.shell_params(model.params())
    with pytest.raises(ParameterError, match="tangent0"):
        newton(model.system, params, model.initial_guess(model.params()), tangent0=np.zeros(3))


def test_a_nearby_solve_started_with_the_previous_tangent_assembles_less_and_agrees(model):
    """The host helpers return the last factorised tangent in `info.tangent`; passed back as `tangent0` with
    `u0` (what the threshold search does between its solves), the next solve starts with a chord step on it:
    the same alignment and gradient as a cold solve, fewer tangents assembled."""
    from rhjax.errors import ParameterError

    a1, g1, u1, info1 = model.alignment_and_grad(model.params(E_ratio=0.7, P_ratio=1.8))
    assert info1.tangent.shape == (model.system.pattern.nnz,)
    theta = model.params(E_ratio=0.7, P_ratio=1.85)
    a_cold, g_cold, _, cold = model.alignment_and_grad(theta)
    a_warm, g_warm, _, warm = model.alignment_and_grad(theta, u1, tangent0=info1.tangent)
    assert a_warm == pytest.approx(a_cold, abs=1e-10)
    assert float(g_warm.P_ratio) == pytest.approx(float(g_cold.P_ratio), rel=1e-8)
    assert int(warm.tangents) < int(cold.tangents)
    with pytest.raises(ParameterError, match="tangent0"):
        model.solve(theta, u1, tangent0=info1.tangent[:-1])


def test_reuse_tangent_out_of_range_is_refused():
    from rhjax.errors import ParameterError
    from rhjax.shell import NewtonOptions

    with pytest.raises(ParameterError, match="reuse_tangent"):
        NewtonOptions(reuse_tangent=1.0)


def test_dense_solver_solves_in_the_program_without_a_callback():
    """`solver="dense"` (the in-program LU: accelerators, the persistent cache) solves A x = b and Aᵀ x = b on
    a shell tangent, factorises a shared matrix once for a block of right-hand sides, batches under vmap,
    zeroes the systems `where` switches off, and its program holds no host callback."""
    import jax

    from rhjax.linalg.sparse import solve

    system, data, _, K, b = _shell_tangents(seed=1)
    tol = 1e-9 * np.abs(b).max()
    dense = jax.jit(lambda d, b, t: solve(system.pattern, d, b, solver="dense", transpose=t), static_argnums=2)
    np.testing.assert_allclose(K @ np.asarray(dense(data, b, False)).T, b.T, atol=tol)
    np.testing.assert_allclose(K.T @ np.asarray(dense(data, b[0], True)), b[0], atol=tol)
    assert "callback" not in dense.lower(data, b, False).as_text()
    batched = jax.vmap(lambda d, r, w: solve(system.pattern, d, r, solver="dense", where=w))
    xb = np.asarray(batched(jnp.stack([data, 2.0 * data]), jnp.asarray(b[:2]), jnp.array([True, False])))
    np.testing.assert_allclose(K @ xb[0], b[0], atol=tol)
    assert not xb[1].any()


_SPARSE_CACHE_PROBE = """
import io, logging, re, sys
import jax, jax.numpy as jnp, numpy as np
log = io.StringIO()
logging.getLogger("jax._src.compiler").addHandler(logging.StreamHandler(log))
jax.config.update("jax_log_compiles", True)  # persistent-cache hits are then logged as warnings
import rhjax
from rhjax.linalg.sparse import build_pattern, solve
n = 40  # a 1-D Laplacian: a fresh process builds the same pattern, which the cached program names by digest
i = np.arange(n)
rows, cols = np.r_[i, i[1:], i[:-1]], np.r_[i, i[:-1], i[1:]]
pattern = build_pattern(rows, cols, n)
data = np.where(pattern.rows == pattern.indices, 2.0 + 0.1 * pattern.rows, -1.0)
x = jax.jit(lambda d, b: 3.0 * solve(pattern, d, b, solver="superlu"))(jnp.asarray(data), jnp.ones(n))
print("RESULT", repr(float(x.sum())), sorted(set(re.findall(r"cache hit for '([^']+)'", log.getvalue()))))
"""


def test_sparse_solve_is_a_custom_call_that_batches_and_the_persistent_cache_keeps(tmp_path, caplog):
    """On a CPU the host sparse solve is an XLA custom call, not a `pure_callback`: its program holds no host
    callback, so JAX's persistent cache writes it and a second process loads it (and finds the pattern by its
    digest); under nested `vmap` it solves every (matrix, right-hand side, where) of the batch; a program whose
    pattern is gone returns NaN and logs why instead of crashing."""
    import logging
    import os
    import subprocess
    import sys

    import jax

    from rhjax.linalg import sparse
    from rhjax.linalg.sparse import solve

    system, data, data2, K, b = _shell_tangents(seed=2)
    K2 = sparse.to_scipy(data2, system.pattern).toarray()
    f = jax.jit(lambda d, b: solve(system.pattern, d, b, solver="superlu"))
    text = f.lower(data, b[0]).as_text()
    assert "rhjax_sparse_solve" in text and "callback" not in text
    # nested vmap: matrices (2,) × right-hand sides (3,), the second matrix switched off for the last one
    nested = jax.vmap(jax.vmap(lambda d, r, w: solve(system.pattern, d, r, solver="superlu", where=w),
                               in_axes=(None, 0, 0)), in_axes=(0, None, 0))
    where = jnp.array([[True, True, True], [True, True, False]])
    x = np.asarray(nested(jnp.stack([data, data2]), jnp.asarray(b), where))
    assert x.shape == (2, 3, system.n_free)
    tol = 1e-9 * np.abs(b).max()
    np.testing.assert_allclose(K @ x[0].T, b.T, atol=tol)
    np.testing.assert_allclose(K2 @ x[1, :2].T, b[:2].T, atol=tol)
    assert not x[1, 2].any()
    # a pickled copy of the pattern (as a Dask worker gets it; unpickling registers nothing) in a new program
    import pickle

    copy = pickle.loads(pickle.dumps(system.pattern))
    held = sparse._PATTERNS.pop(system.pattern.digest.hex())
    try:
        xc = jax.jit(lambda d, b: solve(copy, d, b, solver="superlu"))(data, b[0])
    finally:
        sparse._PATTERNS[system.pattern.digest.hex()] = held + sparse._PATTERNS.get(system.pattern.digest.hex(), [])
    np.testing.assert_allclose(np.asarray(xc), x[0, 0], rtol=1e-12, atol=1e-12 * np.abs(x[0, 0]).max())
    # the pattern gone from this process: NaN and a logged error, not a crash
    compiled = f.lower(data, b[0]).compile()
    key = system.pattern.digest.hex()
    held = sparse._PATTERNS.pop(key)
    try:
        with caplog.at_level(logging.ERROR, logger="rhjax.linalg.sparse"):
            assert np.isnan(np.asarray(compiled(data, b[0]))).all()
        assert "is not alive in this process" in caplog.text
    finally:
        sparse._PATTERNS[key] = held
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env.pop("RHJAX_NO_CACHE", None)
    runs = []
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", _SPARSE_CACHE_PROBE], env=env, capture_output=True, text=True,
                             timeout=300)
        line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
        assert line, out.stderr[-3000:]
        runs.append(line[0].split(" ", 2)[1:])
    (first, hits_first), (second, hits_second) = runs
    assert float(first) == float(second) and np.isfinite(float(first))
    assert "jit__lambda" not in hits_first and "jit__lambda" in hits_second, (hits_first, hits_second)


def test_sparse_solve_falls_back_to_the_pure_callback_with_the_same_numbers(monkeypatch):
    """Where the custom call cannot be registered (and on platforms other than the CPU) the same host routine
    runs through `jax.pure_callback`: the same solutions, batched the same way."""
    import jax

    from rhjax.linalg import sparse

    system, data, data2, K, b = _shell_tangents(seed=3)
    batch = lambda d, r, w: sparse.solve(system.pattern, d, r, solver="superlu", where=w)  # noqa: E731
    args = (jnp.stack([data, data2]), jnp.asarray(b[:2]), jnp.array([True, False]))
    custom = np.asarray(jax.jit(jax.vmap(batch))(*args))
    monkeypatch.setattr(sparse, "_CUSTOM_CALL", None)
    fallback = jax.jit(jax.vmap(lambda d, r, w: batch(d, r, w)))  # a new function: traced again
    assert "callback" in fallback.lower(*args).as_text()
    np.testing.assert_array_equal(np.asarray(fallback(*args)), custom)
    np.testing.assert_allclose(K @ custom[0], b[0], atol=1e-9 * np.abs(b).max())
    assert not custom[1].any()


_CACHE_PROBE = """
import io, logging, re, sys
import jax
log = io.StringIO()
logging.getLogger("jax._src.compiler").addHandler(logging.StreamHandler(log))
jax.config.update("jax_log_compiles", True)  # persistent-cache hits are then logged as warnings
import rhjax
from rhjax.mesh.wall import patch_mesh
from rhjax.shell.newton import NewtonOptions
from rhjax.wall import WallModel
m = WallModel(patch_mesh(h=4.0), options=NewtonOptions(solver=sys.argv[1]))
a, u, info = m.alignment_value(m.params(E_ratio=0.7, P_ratio=2.0))
print("RESULT", repr(a), sorted(set(re.findall(r"cache hit for '([^']+)'", log.getvalue()))))
"""


@pytest.mark.slow
def test_a_dense_solver_wall_equals_the_sparse_one_and_loads_from_the_persistent_cache(model, tmp_path):
    """The wall with the in-program dense LU: the same alignment and gradient as the host sparse solver, and —
    holding no host callback — its Newton program is written to JAX's persistent cache, so a second process
    loads it instead of compiling it; so is the sparse solver's (a custom call, not a callback, since
    2026-12-18: before, every process compiled it again)."""
    import dataclasses
    import os
    import subprocess
    import sys

    import jax

    from rhjax.wall import WallModel

    dense = WallModel(model.mesh, options=dataclasses.replace(model.options, solver="dense"))
    theta = model.params(E_ratio=0.7, P_ratio=2.0)
    a_s, g_s, u_s, _ = model.alignment_and_grad(theta)
    a_d, g_d, u_d, info = dense.alignment_and_grad(theta)
    assert info.solver == "dense" and bool(info.converged)
    assert a_d == pytest.approx(a_s, abs=1e-12)
    np.testing.assert_allclose(np.asarray(u_d), np.asarray(u_s), atol=1e-10 * float(np.abs(u_s).max()))
    for x, y in zip(jax.tree_util.tree_leaves(g_d), jax.tree_util.tree_leaves(g_s)):
        assert float(x) == pytest.approx(float(y), rel=1e-8, abs=1e-12)
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env.pop("RHJAX_NO_CACHE", None)
    # rhjax's own floor (0 s: every program), not the test session's 0.5 s: on a fast box the alignment
    # program compiles in less than that and was not written, so the second process could not find it
    env.pop("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", None)

    def probe(solver):
        out = subprocess.run([sys.executable, "-c", _CACHE_PROBE, solver], env=env, capture_output=True, text=True,
                             timeout=900)
        line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
        assert line, out.stderr[-3000:]
        value, hits = line[0].split(" ", 2)[1:]
        return float(value), hits

    for solver, cached in (("dense", True), ("auto", True)):
        first, _ = probe(solver)
        second, hits = probe(solver)
        assert first == second == pytest.approx(a_s, abs=1e-12)
        assert ("jit__alignment_program" in hits) == cached, (solver, hits)


def test_dense_solver_size_is_checked_before_tracing_and_costed():
    from rhjax.errors import ParameterError
    from rhjax.linalg.sparse import DENSE_MAX_N
    from rhjax.resources import shell_cost
    from rhjax.shell.newton import NewtonOptions, check_solver_size

    check_solver_size(NewtonOptions(solver="dense"), DENSE_MAX_N)
    check_solver_size(NewtonOptions(), 10 * DENSE_MAX_N)  # the sparse solvers take any size
    with pytest.raises(ParameterError, match=r"parameter 'solver' = 'dense' takes walls of at most 12000 free dofs"):
        check_solver_size(NewtonOptions(solver="dense"), DENSE_MAX_N + 1)
    with pytest.raises(ParameterError, match="cholmod"):
        NewtonOptions(solver="cholmod")
    sparse, dense = shell_cost(7281), shell_cost(7281, solver="dense")
    assert dense.memory > sparse.memory + 1e9 and dense.seconds > 10 * sparse.seconds and "dense LU" in dense.basis
