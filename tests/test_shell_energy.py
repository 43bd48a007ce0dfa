"""Element-level checks of the shell energy, its autodiff tangent and the two pressure paths."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rhjax.shell import ShellMaterial, potential, pressure_load, residual, residual_and_tangent, shell_params, shell_system
from rhjax.shell.energy import build_geometry, element_energy, second_fundamental_form, slot_positions
from rhjax.linalg.sparse import to_scipy
from rhjax.mesh.wall import disc_mesh

MAT = ShellMaterial(100.0, 0.2, 0.5)
_residual = eqx.filter_jit(residual)


@pytest.fixture(scope="module")
def small():
    mesh = disc_mesh(10.0, 2.5)
    return mesh, build_geometry(mesh)


def _stencil(mesh, geom, x):
    return jnp.asarray(x[np.asarray(geom.slots)].reshape(geom.slots.shape[0], -1).T)


def test_energy_zero_at_reference(small):
    mesh, geom = small
    x = np.concatenate([mesh.nodes, np.zeros((mesh.n_nodes, 1))], 1)
    e = element_energy(_stencil(mesh, geom, x), geom, MAT)
    assert float(jnp.max(jnp.abs(e))) < 1e-20


def test_rigid_motion_invariance(small):
    mesh, geom = small
    # Interior elements only: a clamped edge prescribes the reference frame, so it is not rigid-invariant.
    interior = np.all(mesh.opposite >= 0, axis=1)
    rng = np.random.default_rng(1)
    x = np.concatenate([mesh.nodes, 0.3 * rng.standard_normal((mesh.n_nodes, 1))], 1)
    x[:, :2] += 0.05 * rng.standard_normal((mesh.n_nodes, 2))
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    y = x @ q.T + np.array([1.0, -2.0, 3.0])
    e1 = np.asarray(element_energy(_stencil(mesh, geom, x), geom, MAT))[interior]
    e2 = np.asarray(element_energy(_stencil(mesh, geom, y), geom, MAT))[interior]
    assert np.abs(e1).max() > 1e-3
    np.testing.assert_allclose(e2, e1, rtol=1e-10, atol=1e-14)


def test_quadratic_patch_test(small):
    """b = ∇²w exactly for a small quadratic w on every element without a clamped edge: the edge gradients
    come from least-squares quadratic fits, and the divergence form integrates a linear gradient exactly."""
    mesh, geom = small
    B = np.array([[0.3, -0.1], [-0.1, 0.2]]) * 1e-4
    X = mesh.nodes
    # Interior elements: any quadratic (an element with a clamped edge sees the prescribed zero slope there).
    w = 0.5 * np.einsum("ni,ij,nj->n", X, B, X)
    x = np.concatenate([X, w[:, None]], 1)
    b11, b12, b22 = second_fundamental_form(slot_positions(_stencil(mesh, geom, x), geom), geom)
    interior = np.all(mesh.opposite >= 0, axis=1)
    np.testing.assert_allclose(np.asarray(b11)[interior], B[0, 0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(b12)[interior], B[0, 1], rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(np.asarray(b22)[interior], B[1, 1], rtol=1e-6)


def test_force_patch_test(small):
    """Σ_e A_e ∂b_e/∂w_i = 0 at every free node: a constant moment field is in equilibrium (the condition
    the former 6-point quadratic-fit curvature failed on unstructured meshes: sum 2.96 vs a term 0.39).
    It holds because b is a divergence-form edge sum with one gradient per edge."""
    mesh, geom = small
    x = np.concatenate([mesh.nodes, np.zeros((mesh.n_nodes, 1))], 1)
    X = _stencil(mesh, geom, x)
    slots = np.asarray(geom.slots)
    for comp in range(3):
        g = jax.grad(lambda Y: jnp.sum(geom.area * second_fundamental_form(slot_positions(Y, geom), geom)[comp]))(X)
        gz = np.asarray(g)[2::3].T  # (T, S): d/dz of each slot
        tot = np.zeros(mesh.n_nodes)
        np.add.at(tot, slots.ravel(), gz.ravel())
        typical = np.abs(gz).max()
        assert typical > 0.1
        assert np.abs(tot[~mesh.fixed]).max() < 1e-10 * typical


@pytest.mark.parametrize("follower", [False, True])
def test_tangent_matches_finite_differences(small, follower):
    mesh, _ = small
    system = shell_system(mesh)
    load = pressure_load(mesh, 0.2, force_follower=follower)
    params = shell_params(MAT, load)
    rng = np.random.default_rng(0)
    if follower:  # a non-uniform follower pressure: its load stiffness is unsymmetric
        params = eqx.tree_at(lambda p: p.p, params, jnp.asarray(0.1 + 0.05 * rng.random(mesh.n_triangles)))
    u = 0.3 * rng.standard_normal(system.n_free)
    r, data = eqx.filter_jit(residual_and_tangent)(system, jnp.asarray(u), params)
    K = to_scipy(data, system.pattern)
    d = rng.standard_normal(system.n_free)
    eps = 1e-6
    rr = lambda v: np.asarray(_residual(system, jnp.asarray(v), params))
    fd = (rr(u + eps * d) - rr(u - eps * d)) / (2 * eps)
    assert np.linalg.norm(K @ d - fd) / np.linalg.norm(fd) < 1e-7
    np.testing.assert_allclose(np.asarray(r), rr(u), rtol=1e-12, atol=1e-12)
    asym = abs(K - K.T).max()
    if follower:
        assert asym > 1e-4
    else:
        assert asym < 1e-10 * abs(K).max()
        # and the residual is the gradient of the potential U - pV
        g = jax.grad(lambda v: potential(system, v, params))(jnp.asarray(u))
        np.testing.assert_allclose(np.asarray(r), np.asarray(g), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("follower", [False, True])
def test_structured_tangent_equals_dense_autodiff(small, follower):
    """The assembled tangent (9 jvps + transposes + the closed-form far bending block, scattered as 3×3
    node blocks) is the Jacobian of the residual to round-off (against forward-mode jvps), with E and p fields on
    both paths."""
    mesh, _ = small
    system = shell_system(mesh)
    rng = np.random.default_rng(5)
    params = shell_params(MAT, pressure_load(mesh, 0.2, force_follower=follower)).as_fields(mesh.n_triangles)
    params = eqx.tree_at(lambda p: p.E, params, jnp.asarray(60.0 + 80.0 * rng.random(mesh.n_triangles)))
    if follower:
        params = eqx.tree_at(lambda p: p.p, params, jnp.asarray(0.1 + 0.05 * rng.random(mesh.n_triangles)))
    u = jnp.asarray(0.3 * rng.standard_normal(system.n_free))
    _, data = eqx.filter_jit(residual_and_tangent)(system, u, params)
    K = to_scipy(data, system.pattern)
    # 24 random directions (jvps of the residual) test every entry a dense jacfwd would, at a fraction of it
    V = rng.standard_normal((24, system.n_free))
    jv = eqx.filter_jit(jax.vmap(lambda v: jax.jvp(lambda w: residual(system, w, params), (u,), (v,))[1]))
    ref = np.asarray(jv(jnp.asarray(V)))
    assert np.abs((K @ V.T).T - ref).max() < 1e-12 * np.abs(ref).max()


def test_element_hessian_matches_finite_differences(small):
    """The 18x18 element tangents themselves (SoA jvps) against central differences of the gradient."""
    mesh, geom = small
    rng = np.random.default_rng(3)
    x = np.concatenate([mesh.nodes, 0.5 * rng.standard_normal((mesh.n_nodes, 1))], 1)
    X = _stencil(mesh, geom, x)
    g = jax.grad(lambda Y: jnp.sum(element_energy(Y, geom, MAT)))
    _, lin = jax.linearize(g, X)
    V = jnp.asarray(rng.standard_normal(X.shape))
    fd = (g(X + 1e-6 * V) - g(X - 1e-6 * V)) / 2e-6
    np.testing.assert_allclose(np.asarray(lin(V)), np.asarray(fd), rtol=1e-6, atol=1e-6 * float(jnp.abs(fd).max()))


def test_conservative_and_follower_residuals_agree(small):
    mesh, _ = small
    rng = np.random.default_rng(2)
    out = []
    for follower in (False, True):
        system = shell_system(mesh)
        params = shell_params(MAT, pressure_load(mesh, 0.2, force_follower=follower))
        u = 0.4 * rng.standard_normal(system.n_free) if not out else out[0][0]
        out.append((u, np.asarray(_residual(system, jnp.asarray(u), params))))
    np.testing.assert_allclose(out[1][1], out[0][1], rtol=1e-11, atol=1e-11)


def test_reference_geometry_is_build_geometry_and_differentiable_in_the_nodes(small):
    """`reference_geometry` (jax, traced) gives the numbers of `build_geometry` (numpy, host-checked), and its
    derivative in the node positions equals a central difference of the host build (the wall's radius morph
    differentiates through it)."""
    import dataclasses

    from rhjax.shell.energy import geometry_stencil, reference_geometry

    mesh, geom = small
    stencil = geometry_stencil(mesh)
    leaves = lambda g: [np.asarray(v) for v in (g.area, g.dm_inv, g.curv, g.clamp)]  # noqa: E731
    for a, b in zip(leaves(reference_geometry(stencil, mesh.nodes)), leaves(geom)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13 * np.abs(b).max())
    # a smooth, non-affine node motion (an affine one would only scale the data)
    direction = np.stack([np.sin(0.4 * mesh.nodes[:, 1]), np.cos(0.3 * mesh.nodes[:, 0])], 1) * 0.1
    _, tangent = jax.jvp(lambda s: reference_geometry(stencil, jnp.asarray(mesh.nodes) + s * direction),
                         (jnp.asarray(0.0),), (jnp.asarray(1.0),))
    eps = 1e-5
    host = lambda s: leaves(build_geometry(dataclasses.replace(mesh, nodes=mesh.nodes + s * direction)))  # noqa: E731
    for t, p, m in zip(leaves(tangent), host(eps), host(-eps)):
        fd = (p - m) / (2 * eps)
        assert np.abs(fd).max() > 0
        np.testing.assert_allclose(t, fd, rtol=0, atol=1e-7 * np.abs(fd).max())


def test_pressure_load_subtracts_one_standard_atmosphere():
    """The load is turgor − 1 atm (paper §2.3; loads.py docstring), with 1 atm = 0.101325 MPa written here, not
    read from `rhjax.shell.loads.ATM`. Found by a mutation audit: `ATM = 0.1` was caught only by a hard-coded
    regression value. `atmospheric_offset=False` applies the turgor itself."""
    mesh = disc_mesh(10.0, 2.5)
    assert float(pressure_load(mesh, 0.2).p) == 0.2 - 0.101325
    assert float(pressure_load(mesh, 0.35).p) == 0.35 - 0.101325
    assert float(pressure_load(mesh, 0.2, atmospheric_offset=False).p) == 0.2
    np.testing.assert_array_equal(np.asarray(pressure_load(mesh, 0.2, force_follower=True).p),
                                  np.full(mesh.n_triangles, 0.2 - 0.101325))
    info = dict(pressure_load(mesh, 0.2).info)
    assert info["atmospheric_offset_MPa"] == 0.101325 and info["load_MPa"] == 0.2 - 0.101325


@pytest.mark.parametrize("ratio", [2.0, 1.7])
def test_patch_pressure_ratio_semantics(ratio):
    """`ratio_of="turgor"` (default): patch turgor = r · turgor, both offset by 1 atm, so the load ratio is
    (r·0.2 − 0.101325)/(0.2 − 0.101325) (≈ 3.0269 for the paper's r = 2, not 2); `ratio_of="load"`: patch load
    = r · (0.2 − 0.101325); `patch_turgor` is the turgor itself. Numbers written here (loads.py docstring), on
    the patch triangles (`region == 1`) and the background ones."""
    mesh = disc_mesh(10.0, 2.5, patch_radius=3.0)
    inside = mesh.region == 1
    assert 0 < inside.sum() < mesh.n_triangles
    bg = 0.2 - 0.101325
    for load, patch in [(pressure_load(mesh, 0.2, patch_ratio=ratio), ratio * 0.2 - 0.101325),
                        (pressure_load(mesh, 0.2, patch_ratio=ratio, ratio_of="load"), ratio * bg),
                        (pressure_load(mesh, 0.2, patch_turgor=ratio * 0.2), ratio * 0.2 - 0.101325)]:
        p = np.asarray(load.p)
        assert load.follower and p.shape == (mesh.n_triangles,)
        np.testing.assert_allclose(p[inside], patch, rtol=1e-15)
        np.testing.assert_allclose(p[~inside], bg, rtol=1e-15)
        assert dict(load.info)["load_ratio"] == pytest.approx(patch / bg, rel=1e-14)
    if ratio == 2.0:
        assert dict(pressure_load(mesh, 0.2, patch_ratio=2.0).info)["load_ratio"] == pytest.approx(3.02685584, rel=1e-8)
