"""Implicit gradients of the shell equilibrium (rhjax.wall) against central finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import fd_check

from rhjax.errors import ConvergenceError, ParameterError
from rhjax.wall import PARAM_NAMES, wall_model

H = 4.0  # coarse mesh (~830 dofs): one compile of value-and-gradient serves the whole file
FD_STEPS = {"E_ratio": 1e-4, "P_ratio": 1e-4, "E": 1e-2, "turgor": 1e-5, "nu": 1e-4, "thickness": 1e-5, "radius": 1e-4}


@pytest.fixture(scope="module")
def model():
    return wall_model(h=H)


def _fd_errors(model, theta):
    a, g, u, info = model.alignment_and_grad(theta)
    assert bool(info.converged)
    # FD values from the same compiled program as the gradient (one compile for the file)
    f = lambda th: model.alignment_and_grad(th, u)[0]  # noqa: E731
    return a, g, fd_check(f, theta, eps=FD_STEPS, names=PARAM_NAMES, rtol=1e-5, derivative=g)


def test_value_of_the_paper_point(model):
    """The soft patch with doubled turgor on the coarse mesh (the value both former solvers gave, to 2e-16)."""
    a, _, _, info = model.alignment_and_grad(model.params(E_ratio=0.7, P_ratio=2.0))
    assert bool(info.converged) and a == pytest.approx(-0.003206958922, abs=1e-12)


@pytest.mark.parametrize("ratios", [(0.7, 2.0), (1.0, 1.0)], ids=["softened", "isotropic"])
def test_gradients_match_central_differences(model, ratios):
    theta = model.params(E_ratio=ratios[0], P_ratio=ratios[1])
    a, g, errs = _fd_errors(model, theta)
    for name, (ga, fd, rel) in errs.items():
        print(f"{ratios} {name:10s} implicit {ga: .10e}  fd {fd: .10e}  rel {rel:.2e}")


@pytest.mark.slow  # a second model compiles its own Newton (~30 s)
def test_info_flags_inside_jit_and_error_outside(model):
    from rhjax.shell import NewtonOptions
    from rhjax.wall import WallModel

    strict = WallModel(model.mesh, options=NewtonOptions(max_iterations=1))
    theta = strict.params(E_ratio=0.7, P_ratio=2.0)
    u, info = jax.jit(lambda th: strict.equilibrium(th))(theta)  # (a bound method of a Module is not hashable)
    assert not bool(info.converged) and np.isfinite(float(info.residual_norm))
    assert bool(jnp.all(jnp.isfinite(u)))
    with pytest.raises(ConvergenceError, match="failed after"):
        strict.solve(theta, fallback=False)


def test_bad_parameters(model):
    with pytest.raises(ParameterError, match="radius"):
        model.params(radius=10.0)
    with pytest.raises(ParameterError, match=r"parameter 'P_ratio' = 0.3: the patch load must be > 0 MPa"):
        model.params(P_ratio=0.3)
    with pytest.raises(ParameterError, match="nu"):
        model.params(nu=0.7)


def test_one_solve_batched_in_matrix_and_rhs_with_a_vjp():
    from rhjax.linalg.sparse import build_pattern, solve, sparse_solve

    rows, cols = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    pat = build_pattern(rows, cols, 3)
    A = np.array([[4.0, 1, 0], [2, 5, 1], [0, 1, 3]])
    data = jnp.asarray(A[pat.rows, pat.indices])
    datas = jnp.stack([data, 2 * data])
    b = jnp.asarray([1.0, 2.0, 3.0])
    x = jax.vmap(lambda d: solve(pat, d, b))(datas)
    np.testing.assert_allclose(x[0], np.linalg.solve(A, b), rtol=1e-12)
    np.testing.assert_allclose(x[1], np.linalg.solve(2 * A, b), rtol=1e-12)
    xt = jax.vmap(lambda v: solve(pat, data, v, transpose=True))(jnp.eye(3))
    np.testing.assert_allclose(xt, np.linalg.inv(A.T).T, rtol=1e-12)
    # `where` skips a system (its solution is 0)
    xw = jax.vmap(lambda d, w: solve(pat, d, b, where=w))(datas, jnp.asarray([True, False]))
    np.testing.assert_allclose(xw[1], 0.0)
    np.testing.assert_allclose(xw[0], x[0], rtol=1e-15)
    # reverse mode: d/dA and d/db of c·x against the dense formulas, both orientations
    c = jnp.asarray([0.3, -1.0, 2.0])
    for transpose in (False, True):
        M = A.T if transpose else A
        gd, gb = jax.grad(lambda d, v: c @ sparse_solve(pat, d, v, transpose=transpose), argnums=(0, 1))(data, b)
        lam = np.linalg.solve(M.T, c)
        xs = np.linalg.solve(M, b)
        dM = -np.outer(lam, xs)
        dA = dM.T if transpose else dM
        np.testing.assert_allclose(gb, lam, rtol=1e-12)
        np.testing.assert_allclose(gd, dA[pat.rows, pat.indices], rtol=1e-12)
