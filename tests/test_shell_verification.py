"""Verification of the shell against classical solutions (each source cited in its test)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

import scipy.sparse.linalg as spla

from rhjax.shell.stress import radial_alignment
import equinox as eqx

from rhjax.shell import ShellMaterial, pressure_load, residual_and_tangent, shell_params, shell_system, solve_shell
from rhjax.linalg.sparse import to_scipy
from rhjax.mesh.wall import disc_mesh, patch_mesh, square_plate_mesh


def _radial_profile(mesh, sol):
    x = np.asarray(sol.x)
    return np.hypot(*mesh.nodes.T), x[:, 2]


def _center_w(mesh, sol):
    r, w = _radial_profile(mesh, sol)
    return float(w[np.argmin(r)])


def _linear_plate(mesh, E=100.0, nu=0.3, t=0.5, q=1e-4):
    """Small-deflection (linear) plate: one solve K u = f with the shell tangent at the flat reference, where
    it is exactly the discrete Kirchhoff plate (bending) plus the in-plane membrane block. Returns the
    centre deflection divided by q a⁴/D, a = the disc radius / the square's side (10 µm here)."""
    system = shell_system(mesh)
    params = shell_params(ShellMaterial(E, nu, t), pressure_load(mesh, q, atmospheric_offset=False))
    r, data = eqx.filter_jit(residual_and_tangent)(system, jnp.zeros(system.n_free), params)
    du = spla.spsolve(to_scipy(data, system.pattern).tocsc(), -np.asarray(r))
    w = np.zeros(mesh.n_nodes)
    w[~mesh.fixed] = du[2::3]
    D = E * t**3 / (12 * (1 - nu**2))
    return float(w[np.argmin(np.hypot(*mesh.nodes.T))]) / (q * 10.0**4 / D)


#: Clamped circular plate, uniform q: w0 = q a⁴/(64 D) (Timoshenko & Woinowsky-Krieger, Theory of Plates and
#: Shells, 2nd ed. 1959, §15 eq. (62)).
CIRCLE = 1 / 64
#: Clamped square plate, side a, ν = 0.3: w_c = 0.00126 q a⁴/D (Timoshenko & Woinowsky-Krieger, Table 35);
#: 0.00126532 to six digits (Taylor & Govindjee 2004, Commun. Numer. Meth. Engng 20:757).
SQUARE = 0.00126532

# Bending element history (rhjax.shell.energy). The former 6-point quadratic-fit curvature (Phaal & Calladine)
# failed the force patch test and did not converge: disc +5.8/+6.1/+5.5 % (graded h = 1/0.7/0.5), +6.8/+6.6 %
# uniform; square plate +15.2/+8.6 % (unstructured h = 1/0.5), +95/+79 % criss-cross n = 8/16, +68 % union jack
# n = 16; only the translation-invariant right-triangle grid converged (+17.2/+4.4/+1.1 %, n = 8/16/32), which
# showed the mirror-ghost clamp itself was right. The divergence-form element converges as h² on every mesh
# (numbers in the tests below).


def test_clamped_circular_plate_small_deflection():
    """Graded unstructured disc, h = 0.7 (1417 nodes): measured +1.53 % (h = 1: +2.98 %, h = 0.5: +0.80 %).

    The bound is centred on the measured error, not on 0: found by a mutation audit, `|c/CIRCLE − 1| < 0.02`
    accepted a bending modulus × 1.03 (a plate 3 % too stiff: −1.43 %). The error is positive (too soft) and
    shrinks as h² under refinement (test_clamped_circular_plate_converges: +2.98/+1.53/+0.80 %, order ≈ 1.9), the
    divergence-form element's leading term approaching from the soft side (as on the square plate, every mesh
    pattern); the window (+1.0 … +2.0 %) rejects a D 0.5 % softer (+2.04 %) or 0.6 % stiffer (+0.93 %)."""
    c = _linear_plate(disc_mesh(10.0, 0.7, grading=2.0))
    err = c / CIRCLE - 1  # measured +0.0152882 (x64, CPU)
    assert 0.010 < err < 0.020, err


@pytest.mark.slow
def test_clamped_circular_plate_converges():
    """Graded disc h = 1/0.7/0.5: measured +2.98/+1.53/+0.80 % (order ≈ 1.9); uniform h = 0.5: +0.71 %."""
    err = np.array([_linear_plate(disc_mesh(10.0, h, grading=2.0)) / CIRCLE - 1 for h in (1.0, 0.7, 0.5)])
    assert np.all(np.abs(err[1:]) < np.abs(err[:-1]))
    assert abs(err[-1]) < 0.01
    order = np.log(err[0] / err[-1]) / np.log(2.0)
    assert order > 1.5


@pytest.mark.slow
@pytest.mark.parametrize(
    "pattern, ns, bound",
    [
        # measured +40.8/+10.4/+2.73 % (n = 8/16/32; order 2)
        ("right", (8, 16, 32), 0.03),
        # measured +16.9/+4.23 % (n = 8/16)
        ("crisscross", (8, 16), 0.05),
        # measured +8.61/+2.20 % (n = 16/32)
        ("unionjack", (16, 32), 0.025),
        # Triangle, uniform h = 1/0.5/0.345: measured +13.3/+3.47/+1.83 %
        ("unstructured", (10, 20, 29), 0.02),
    ],
)
def test_clamped_square_plate_table35(pattern, ns, bound):
    """Structured and unstructured meshes of the clamped square all converge (h², from the soft side)."""
    err = np.array([_linear_plate(square_plate_mesh(n, 10.0, pattern)) / SQUARE - 1 for n in ns])
    assert np.all(err > 0) and np.all(np.diff(err) < 0)
    assert err[-1] < bound
    assert err[-2] / err[-1] > 0.7 * (ns[-1] / ns[-2]) ** 2


def hencky_coefficient(nu):
    """Föppl-Hencky membrane (clamped disc, uniform q): w0 = C(ν) a (q a/(E t))^{1/3}.

    Hencky (1915, Z. Math. Phys. 63:311) solved it by power series; his constants contained an arithmetic
    error corrected later (Chien 1948; Fichter 1997, NASA TP-3658; Sun et al./Alekseev, Mathematics 8(4):631,
    2020): C(0.3) = 0.6534, σ_r(0)/(E q²a²/t²)^{1/3} = 0.4310. Here solved independently by shooting on the
    centre stress N0 (units E t = q = a = 1): from the centre, N_r = N_t = N0 and u = (1-ν) N0 ρ; u(1) = 0.
    """

    def rhs(rho, y):
        u, nr, w = y
        wp = -rho / (2 * nr)
        et = u / rho
        er = (1 - nu * nu) * nr - nu * et
        nt = (et + nu * er) / (1 - nu * nu)
        return [er - 0.5 * wp * wp, (nt - nr) / rho, wp]

    def shoot(n0, full=False):
        r0 = 1e-8
        s = solve_ivp(rhs, (r0, 1.0), [(1 - nu) * n0 * r0, n0, 0.0], rtol=1e-12, atol=1e-14, method="DOP853")
        return s if full else s.y[0, -1]

    n0 = brentq(shoot, 0.2, 1.0, xtol=1e-14)
    return -float(shoot(n0, True).y[2, -1]), n0


def test_hencky_constant_matches_literature():
    c, n0 = hencky_coefficient(0.3)
    assert c == pytest.approx(0.6534, abs=2e-4) and n0 == pytest.approx(0.4310, abs=2e-4)


def test_hencky_membrane_large_deflection():
    """Thin (t/a = 1e-3) clamped disc, w0/a ≈ 0.05: membrane dominated, moderate rotations; within 2 %."""
    from rhjax.shell import shell_system
    from rhjax.shell.stress import membrane_stresses

    a, t, E, nu = 10.0, 0.01, 100.0, 0.3
    c, n0 = hencky_coefficient(nu)
    q = (0.05 / c) ** 3 * E * t / a
    mesh = disc_mesh(10.0, 0.7, grading=2.0)  # the plate test's mesh: its compiled system is reused
    mat = ShellMaterial(E, nu, t)
    sol = solve_shell(mesh, mat, pressure_load(mesh, q, atmospheric_offset=False))
    ref = c * a * (q * a / (E * t)) ** (1 / 3)
    assert abs(_center_w(mesh, sol) / ref - 1) < 0.02
    # and the stress itself, not only the shape: equibiaxial at the centre, σ0 = n0 (E q² a² / t²)^(1/3)
    # (measured within 0.3–0.6 % on the elements with centroid r < 1, principal ratio 1.003)
    sigma = np.asarray(membrane_stresses(shell_system(mesh), sol.x, mat).sigma_principal)
    centre = np.hypot(*mesh.nodes[mesh.triangles].mean(axis=1).T) < 1.0
    assert centre.sum() >= 10
    np.testing.assert_allclose(sigma[centre].mean(axis=0), n0 * (E * q * q * a * a / t**2) ** (1 / 3), rtol=0.02)
    assert np.all(np.abs(sigma[centre, 0] / sigma[centre, 1] - 1) < 0.02)


def axisymmetric_svk(a, t, E, nu, p, n=200):
    """Independent reference: the same SVK shell energy (membrane GL strains, Koiter bending of the change of
    second fundamental form, −pV), restricted to surfaces of revolution and discretised by 1-D central
    differences on n intervals (O(ΔR²)), minimised by dense Newton. Clamp: mirror ghost (z' = 0) at R = a."""
    lam, mu = E * nu / (1 - nu * nu), E / (2 * (1 + nu))
    R = np.linspace(0, a, n + 1)
    dR = a / n
    Rm = 0.5 * (R[1:] + R[:-1])
    wts = 2 * np.pi * R * dR
    wts[-1] *= 0.5

    def unpack(v):
        return (jnp.concatenate([jnp.zeros(1), v[: n - 1], jnp.array([a])]), jnp.concatenate([v[n - 1 :], jnp.zeros(1)]))

    def W(m1, m2):
        return 0.5 * lam * (m1 + m2) ** 2 + mu * (m1 * m1 + m2 * m2)

    def energy(v):
        r, z = unpack(v)
        dr, dz = jnp.diff(r) / dR, jnp.diff(z) / dR
        rm = 0.5 * (r[1:] + r[:-1])
        um = jnp.sum(2 * np.pi * Rm * dR * t * W(0.5 * (dr * dr + dz * dz - 1), 0.5 * ((rm / Rm) ** 2 - 1)))
        rg = jnp.concatenate([-r[1:2], r, 2 * a - r[-2:-1]])
        zg = jnp.concatenate([z[1:2], z, z[-2:-1]])
        r1, z1 = (rg[2:] - rg[:-2]) / (2 * dR), (zg[2:] - zg[:-2]) / (2 * dR)
        r2 = (rg[2:] - 2 * rg[1:-1] + rg[:-2]) / dR**2
        z2 = (zg[2:] - 2 * zg[1:-1] + zg[:-2]) / dR**2
        s = jnp.sqrt(r1 * r1 + z1 * z1)
        brr = (-r2 * z1 + z2 * r1) / s
        mtt = jnp.where(R > 0, r * z1 / (s * jnp.asarray(np.where(R > 0, R, 1.0)) ** 2), 0.0)
        ub = jnp.sum(wts * (t**3 / 12) * W(brr, mtt))
        return um + ub + p * jnp.sum(np.pi * rm * rm * jnp.diff(z))

    g, H = jax.jit(jax.grad(energy)), jax.jit(jax.hessian(energy))
    v = np.concatenate([R[1:-1], 0.65 * a * np.cbrt(p * a / (E * t)) * (1 - (R[:-1] / a) ** 2)])
    for _ in range(50):
        gr = np.asarray(g(v))
        if np.linalg.norm(gr) < 1e-10:
            break
        dv = -np.linalg.solve(np.asarray(H(v)), gr)
        st, e0 = 1.0, float(energy(v))
        while float(energy(v + st * dv)) > e0 + 1e-4 * st * gr @ dv and st > 1e-3:
            st *= 0.5
        v = v + st * dv
    assert np.linalg.norm(gr) < 1e-7
    r, z = unpack(v)
    return R, np.asarray(r), np.asarray(z)


@pytest.fixture(scope="module")
def paper_disc():
    """Paper's regime (E = 100 MPa, ν = 0.2, t = 0.5 µm, load 0.2 − 0.101325 MPa) on a clamped disc a = 10."""
    mesh = disc_mesh(10.0, 1.0, grading=4.0)
    sol = solve_shell(mesh, ShellMaterial(100.0, 0.2, 0.5), pressure_load(mesh, 0.2))
    R, r, z = axisymmetric_svk(10.0, 0.5, 100.0, 0.2, 0.2 - 0.101325)
    return mesh, sol, (R, r, z)


def test_paper_regime_against_axisymmetric_svk(paper_disc):
    mesh, sol, (R, r, z) = paper_disc
    assert abs(_center_w(mesh, sol) / z[0] - 1) < 0.01
    # whole profile, compared at the deformed radius (max deviation in the clamp boundary layer); bound 2 %.
    x = np.asarray(sol.x)
    assert np.max(np.abs(x[:, 2] - np.interp(np.hypot(x[:, 0], x[:, 1]), r, z))) < 0.02 * z[0]


def test_clamp_gives_zero_slope(paper_disc):
    """At a clamp w ≈ c d² near the edge (d = a − r); a hinge would give w ≈ s d with s ≈ max slope."""
    mesh, sol, (R, r, z) = paper_disc
    rr, w = _radial_profile(mesh, sol)
    d = 10.0 - rr
    sel = (d > 1e-6) & (d < 0.6)
    A = np.stack([d[sel], d[sel] ** 2], 1)
    slope, _ = np.linalg.lstsq(A, w[sel], rcond=None)[0]
    max_slope = np.max(np.abs(np.diff(z) / np.diff(R)))
    assert abs(slope) < 0.05 * max_slope


@pytest.mark.slow
def test_mesh_convergence_patch():
    """Centre deflection and radial alignment (stiff patch) on successively refined patch meshes."""
    rows = []
    for h in (1.4, 1.0, 0.7, 0.5):
        mesh = patch_mesh(h=h)
        mat = ShellMaterial.with_patch(mesh, 100.0, 130.0, 0.2, 0.5)
        sol = solve_shell(mesh, mat, pressure_load(mesh, 0.2))
        rows.append((h, _center_w(mesh, sol), radial_alignment(mesh, sol, mat)))
    w = np.array([r[1] for r in rows])
    a = np.array([r[2] for r in rows])
    assert abs(w[-2] / w[-1] - 1) < 2e-3
    assert abs(a[1] / a[-1] - 1) < 0.01  # the default h = 1 is within 1 % of h = 0.5
    assert np.all(np.abs(np.diff(a))[1:] <= np.abs(np.diff(a))[:-1] + 1e-4)
