"""Implicit gradients of the shell equilibrium (rhjax.wall) against central finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rhjax.errors import ConvergenceError, ParameterError
from rhjax.wall import PARAM_NAMES, WallParams, batched_sparse_solve, wall_model

H = 4.0  # coarse mesh (~830 dofs): one compile of value-and-gradient serves the whole file
FD_STEPS = {"E_ratio": 1e-4, "P_ratio": 1e-4, "E": 1e-2, "turgor": 1e-5, "nu": 1e-4, "thickness": 1e-5, "radius": 1e-4}


@pytest.fixture(scope="module")
def model():
    m = wall_model(h=H)
    m.share_compiled = True  # FD values come from the same compiled program
    return m


def _fd_errors(model, theta):
    a, g, u, info = model.alignment_and_grad(theta)
    assert bool(info.converged)
    errs = {}
    for name in PARAM_NAMES:
        h = FD_STEPS[name]
        x = float(getattr(theta, name))
        ap, _, _ = model.alignment_value(theta.replace(**{name: x + h}), u)
        am, _, _ = model.alignment_value(theta.replace(**{name: x - h}), u)
        fd = (ap - am) / (2 * h)
        ga = float(getattr(g, name))
        errs[name] = (ga, fd, abs(ga - fd) / max(abs(fd), 1e-12))
    return a, g, errs


@pytest.mark.slow  # compiles solve_shell's own programs (~30 s)
def test_forward_matches_solve_shell(model):
    from rhjax.analysis.alignment import radial_alignment
    from rhjax.shell import ShellMaterial, pressure_load, solve_shell

    theta = model.params(E_ratio=0.7, P_ratio=2.0)
    a, u, info = model.alignment_value(theta)
    mat = ShellMaterial.with_patch(model.mesh, 100.0, 70.0)
    sol = solve_shell(model.mesh, mat, pressure_load(model.mesh, 0.2, patch_ratio=2.0))
    assert float(jnp.max(jnp.abs(sol.u - u))) < 1e-8 * float(jnp.max(jnp.abs(u)))
    assert a == pytest.approx(radial_alignment(model.mesh, sol, mat), abs=1e-9)


@pytest.mark.parametrize("ratios", [(0.7, 2.0), (1.0, 1.0)], ids=["softened", "isotropic"])
def test_gradients_match_central_differences(model, ratios):
    theta = model.params(E_ratio=ratios[0], P_ratio=ratios[1])
    a, g, errs = _fd_errors(model, theta)
    for name, (ga, fd, rel) in errs.items():
        print(f"{ratios} {name:10s} implicit {ga: .10e}  fd {fd: .10e}  rel {rel:.2e}")
    assert all(np.isfinite(float(getattr(g, n))) for n in PARAM_NAMES)
    for name, (ga, fd, rel) in errs.items():
        assert rel <= 1e-5, (name, ga, fd, rel)


@pytest.mark.slow  # a second model compiles its own Newton (~30 s)
def test_info_flags_inside_jit_and_error_outside(model):
    from rhjax.wall import ImplicitOptions, WallModel

    strict = WallModel(model.mesh, options=ImplicitOptions(max_iterations=1))
    theta = strict.params(E_ratio=0.7, P_ratio=2.0)
    u, info = jax.jit(strict.equilibrium)(theta)
    assert not bool(info.converged) and np.isfinite(float(info.residual_norm))
    assert bool(jnp.all(jnp.isfinite(u)))
    with pytest.raises(ConvergenceError, match="failed after"):
        strict.solve(theta, fallback=False)


def test_bad_parameters(model):
    with pytest.raises(ParameterError, match="radius"):
        model.params(radius=10.0)
    with pytest.raises(ParameterError, match="loads must be > 0"):
        model.params(P_ratio=0.3)
    with pytest.raises(ParameterError, match="nu"):
        model.params(nu=0.7)


def test_batched_solve_factorises_each_matrix():
    from rhjax.linalg.sparse import build_pattern

    rows, cols = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    pat = build_pattern(rows, cols, 3)
    A = np.array([[4.0, 1, 0], [2, 5, 1], [0, 1, 3]])
    data = jnp.asarray(A[pat.rows, pat.indices])
    datas = jnp.stack([data, 2 * data])
    b = jnp.asarray([1.0, 2.0, 3.0])
    x = jax.vmap(lambda d: batched_sparse_solve(pat, d, b))(datas)
    np.testing.assert_allclose(x[0], np.linalg.solve(A, b), rtol=1e-12)
    np.testing.assert_allclose(x[1], np.linalg.solve(2 * A, b), rtol=1e-12)
    xt = jax.vmap(lambda v: batched_sparse_solve(pat, data, v, transpose=True))(jnp.eye(3))
    np.testing.assert_allclose(xt, np.linalg.inv(A.T).T, rtol=1e-12)
