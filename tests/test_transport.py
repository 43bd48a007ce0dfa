import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rhjax.mesh.cell import cell_mesh
from rhjax.rop.transport import laplacian


@pytest.fixture(scope="module")
def mesh():
    return cell_mesh()


def test_annihilates_constants(mesh):
    lap = laplacian(mesh)
    assert float(jnp.max(jnp.abs(lap.apply(jnp.full(mesh.n, 3.7))))) < 1e-12


def test_symmetric_area_weighted(mesh):
    lap = laplacian(mesh)
    rng = np.random.default_rng(0)
    u, v = (jnp.asarray(rng.standard_normal(mesh.n)) for _ in range(2))
    a = jnp.asarray(mesh.area)
    lhs, rhs = jnp.sum(a * u * lap.apply(v)), jnp.sum(a * v * lap.apply(u))
    assert float(abs(lhs - rhs)) < 1e-12 * float(abs(lhs))
    assert float(jnp.sum(a * u * lap.apply(u))) < 0  # negative definite off the constants
    # conservation: area-weighted sum of the Laplacian is zero
    assert abs(float(jnp.sum(a * lap.apply(u)))) < 1e-12


def test_scipy_matches_apply_and_transforms(mesh):
    lap = laplacian(mesh)
    u = jnp.asarray(np.random.default_rng(1).standard_normal(mesh.n))
    np.testing.assert_allclose(lap.to_scipy() @ np.asarray(u), lap.apply(u), atol=1e-12)
    jit_apply = jax.jit(lambda L, x: L.apply(x))
    np.testing.assert_allclose(jit_apply(lap, u), lap.apply(u), atol=1e-13)
    batch = jnp.stack([u, 2 * u])
    np.testing.assert_allclose(jax.vmap(lap.apply)(batch)[1], 2 * lap.apply(u), atol=1e-12)
    # the gradient of ½⟨u, Ku⟩ is Ku
    K = lap.stiffness_scipy()
    g = jax.grad(lambda x: -0.5 * jnp.sum(lap.area * x * lap.apply(x)))(u)
    np.testing.assert_allclose(g, K @ np.asarray(u), atol=1e-11)


def test_lambda_max(mesh):
    lap = laplacian(mesh)
    ev = np.linalg.eigvals(-lap.to_scipy().toarray())
    assert lap.lambda_max() == pytest.approx(np.abs(ev).max(), rel=1e-10)
    # order of magnitude 8/h² for a 2D 5-point-like stencil
    h = np.sqrt(mesh.area.mean())
    assert 3 / h**2 < lap.lambda_max() < 20 / h**2


def _errors(n):
    m = cell_mesh(n_compartments=n, aspect=2.0, width=1.0, lloyd_iterations=150)
    lap = laplacian(m)
    x, y = m.centroids[:, 0] / m.length, m.centroids[:, 1] / m.width
    k2 = (np.pi / m.length) ** 2 + (np.pi / m.width) ** 2
    u = np.cos(np.pi * x) * np.cos(np.pi * y)  # Neumann-compatible manufactured solution
    # operator consistency: Δu against -k² u, area-weighted L2
    e_op = np.sqrt(np.sum(m.area * (np.asarray(lap.apply(jnp.asarray(u))) + k2 * u) ** 2) / np.sum(m.area))
    # solution: -Δu + u = (1 + k²) u_exact
    Ldense = lap.to_scipy().toarray()
    uh = np.linalg.solve(np.eye(m.n) - Ldense, (1 + k2) * u)
    e_sol = np.sqrt(np.sum(m.area * (uh - u) ** 2) / np.sum(m.area))
    return np.sqrt(m.area.mean()), e_op, e_sol


def test_converges_to_continuum_laplacian():
    h, e_op, e_sol = np.array([_errors(n) for n in (100, 400, 1600)]).T
    order_sol = np.polyfit(np.log(h), np.log(e_sol), 1)[0]
    order_op = np.polyfit(np.log(h), np.log(e_op), 1)[0]
    print(f"h={h}, operator error {e_op} (order {order_op:.2f}), solution error {e_sol} (order {order_sol:.2f})")
    # Second order for the solution (measured 1.96). The pointwise operator error does not shrink
    # (0.15–0.22 absolute at every h: the two-point flux is inconsistent on irregular polygons), the classic
    # supraconvergence of cell-centred finite volumes; assert it stays small and bounded.
    assert order_sol > 1.7
    # relative to the RMS of Δu itself (k²·½ for this u): 2.5–3.5 % measured, bounded at 6 %, no growth with h
    rms_lap = 0.5 * ((np.pi / 2) ** 2 + np.pi**2)
    assert e_op.max() < 0.06 * rms_lap and e_op[-1] <= 1.2 * e_op[0], e_op / rms_lap
    assert e_sol[-1] < 1e-3
