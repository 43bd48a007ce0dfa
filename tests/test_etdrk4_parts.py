"""ETDRK4's building blocks against independent references: the φ functions against their closed forms in
90-digit decimal arithmetic, and the mesh's spectral diffusion against a dense matrix exponential."""

from decimal import Decimal, getcontext

import jax.numpy as jnp
import numpy as np
import scipy.linalg

from rhjax.mesh.cell import cell_mesh
from rhjax.rop.etdrk4 import phi_functions, spectral_diffusion
from rhjax.rop.transport import laplacian


def _reference(z: float):
    """(eᶻ, φ1, φ2, φ3) from the closed forms, where 90 digits leave the cancellation near 0 harmless."""
    getcontext().prec = 90
    Z = Decimal(repr(float(z)))
    if Z == 0:
        return 1.0, 1.0, 0.5, 1.0 / 6.0
    e = Z.exp()
    return tuple(float(v) for v in (e, (e - 1) / Z, (e - 1 - Z) / Z**2, (e - 1 - Z - Z * Z / 2) / Z**3))


def test_phi_functions_to_round_off():
    # every decade of the diffusion rates h·μ, both sides of the series/recurrence switch at |z| = 1, and z ≥ 0
    z = np.concatenate([-np.logspace(-12, 3, 61), np.linspace(-1.5, -0.5, 21), np.linspace(0.5, 1.5, 11),
                        np.logspace(-12, -1, 12), [0.0]])
    got = np.array(phi_functions(jnp.asarray(z)))
    want = np.array([_reference(v) for v in z]).T
    rel = np.where(want == 0, np.abs(got), np.abs(got - want) / np.where(want == 0, 1.0, np.abs(want)))  # e^−1000 = 0
    # φ1–φ3 to a few ulps (measured ≤ 1.4e-15); eᶻ inherits the rounding of z itself, |z|·ε (3.9e-14 at z = −562)
    assert rel[1:].max() < 1e-14, rel[1:].max(axis=1)
    assert np.all(rel[0] <= 4e-16 * np.abs(z) + 1e-15), rel[0].max()


def test_spectral_diffusion_is_the_exact_heat_flow():
    mesh = cell_mesh(n_compartments=60, aspect=2.0)
    lap = laplacian(mesh)
    sd = spectral_diffusion(lap)
    V, W, mu = (np.asarray(a) for a in (sd.basis, sd.dual, sd.eigenvalues))
    np.testing.assert_allclose(W @ V, np.eye(mesh.n), atol=1e-12)  # the dual basis
    assert abs(mu[0]) < 1e-12 and np.all(mu[1:] > 0)  # one conserved mode (the constants), the rest decay
    u = np.random.default_rng(3).standard_normal(mesh.n)
    for t, D in ((0.7, 1.0), (5.0, 0.01)):
        exact = scipy.linalg.expm(t * D * lap.to_scipy().toarray()) @ u
        np.testing.assert_allclose(V @ (np.exp(-t * D * mu) * (W @ u)), exact, rtol=1e-11, atol=1e-12)


def test_the_embedded_error_estimate_falls_as_a_third_order_methods_local_error():
    """The estimate the adaptive controller reads (ETDRK4's fourth-order step minus its embedded one) must fall
    as h³ in the non-stiff range. Found by a mutation audit: φ3 for φ2 in the embedded solution (an estimate of
    O(h)) passed every test, since the order test runs fixed steps and the adaptive solve is compared only at
    its polished equilibrium. Measured order 2.84 and e(0.05) = 2.2e-5 (mutated: 0.95 and 3.5e-3)."""
    import diffrax

    from rhjax.rop import RopParams, initial_state, rop_reaction, rop_system
    from rhjax.rop.etdrk4 import ETDRK4

    mesh = cell_mesh(n_compartments=40, aspect=2.0)
    params = RopParams()
    system = rop_system(mesh, 1.2, params)
    y0 = initial_state(mesh, 1.2, params, noise=0.25)
    solver = ETDRK4(spectral_diffusion(system.lap), (params.D1, params.D2))

    def estimate(h):
        _, err, *_ = solver.step(diffrax.ODETerm(rop_reaction), 0.0, h, y0, system, None, False)
        return max(float(jnp.max(jnp.abs(e))) for e in err)

    e1, e2 = estimate(0.05), estimate(0.025)
    assert np.log2(e1 / e2) > 2.5, (e1, e2)
    assert e1 < 1e-4, e1
