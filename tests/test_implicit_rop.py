"""The ROP equilibrium is differentiable through the implicit function theorem: check it against FD.

`auxin_equilibrium` (dense linear solve, plain autodiff) → `rop_steady_state_newton` (`lax.custom_root`,
one adjoint solve) → a smooth patch position (Ra⁴-weighted axial centroid, `rhjax.fits` quantity).
"""

import jax
import jax.numpy as jnp
import pytest
from helpers import fd_check

from rhjax.rop import AuxinParams, auxin_equilibrium
from rhjax.mesh.cell import cell_mesh
from rhjax.rop import RopParams, rop_steady_state_newton, solve_rop

NAMES = ("s_in", "s_out", "D_a", "k2", "k1", "D2", "c", "b")
STEPS = {"s_in": 1e-5, "s_out": 1e-5, "D_a": 1e-4, "k2": 1e-7, "k1": 1e-7, "D2": 1e-5, "c": 1e-6, "b": 1e-7}


@pytest.fixture(scope="module")
def setup():
    mesh = cell_mesh()
    A = auxin_equilibrium(mesh, AuxinParams())
    sol = solve_rop(mesh, A)
    assert sol.converged
    return mesh, (sol.Ra, sol.Ri)


def patch_position(mesh, y0, theta):
    aux = AuxinParams(D_a=theta["D_a"], s_in=theta["s_in"], s_out=theta["s_out"])
    rop = RopParams(k2=theta["k2"], k1=theta["k1"], D2=theta["D2"], c=theta["c"], b=theta["b"])
    A = auxin_equilibrium(mesh, aux)
    Ra, _ = rop_steady_state_newton(mesh, A, rop, y0)
    w = Ra**4 * jnp.asarray(mesh.area)
    return jnp.sum(w * jnp.asarray(mesh.centroids[:, 0])) / jnp.sum(w)


def test_rop_gradients_match_central_differences(setup):
    mesh, y0 = setup
    theta = {"s_in": 0.25, "s_out": 0.31, "D_a": 5.0, "k2": 0.015, "k1": 0.01, "D2": 1.0, "c": 0.1, "b": 0.01}
    theta = {k: jnp.asarray(v) for k, v in theta.items()}
    # eager, not jit: `auxin_equilibrium` with D_a > 0 builds its Laplacian with numpy (not traceable under jit)
    f = lambda th: patch_position(mesh, y0, th)  # noqa: E731
    x0, g = jax.value_and_grad(f)(theta)
    assert float(x0) == pytest.approx(float(f(theta)), rel=1e-12)
    for k, (ga, fd, rel) in fd_check(f, theta, eps=STEPS, names=NAMES, rtol=1e-5, derivative=g).items():
        print(f"{k:6s} implicit {ga: .10e}  fd {fd: .10e}  rel {rel:.2e}")
