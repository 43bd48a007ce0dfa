"""Closed-form kinematics of the membrane stresses (rhjax.shell.stress): prescribed homogeneous deformations of
a small flat mesh, no Newton solve.

For an affine map x = F X (F constant) every P1 triangle has the same surface deformation gradient F, so each
element's stresses follow by hand: Green-Lagrange E = (FᵀF − I)/2, SVK plane stress S = λ' tr(E) I + 2μ E with
λ' = Eν/(1−ν²), μ = E/(2(1+ν)), and the Cauchy push-forward σ = F S Fᵀ / J with J the in-plane area ratio
(module docstring: membrane stresses in MPa, force per deformed mid-surface length over the *reference*
thickness, so σ does not depend on the thickness). Every expected value below is computed on the host from
those formulas, never from rhjax.

Found by a mutation audit: `J = 1` in `tangent_stress` (no division by the area ratio) passed the whole default
tier, since the alignment ratio (σrr − σθθ)/(σrr + σθθ) is scale-invariant per element.
"""

import numpy as np
import pytest

from rhjax.mesh.wall import square_plate_mesh
from rhjax.shell import ShellMaterial, membrane_stresses, shell_system, tangent_stress

E_MOD = 100.0  # MPa


@pytest.fixture(scope="module")
def plate():
    """A coarse criss-cross square (4 triangle orientations; 64 triangles): the geometry only, no solve."""
    mesh = square_plate_mesh(4, 10.0, "crisscross")
    return mesh, shell_system(mesh)


def _deform(mesh, F3, shift=(0.0, 0.0, 0.0)):
    """Positions x = F3 [X, Y] + shift for a 3×2 map F3."""
    return mesh.nodes @ np.asarray(F3).T + np.asarray(shift)


def _svk(F2, E, nu):
    """Host closed form: (S, σ, J) of a 2×2 in-plane deformation gradient."""
    lam, mu = E * nu / (1 - nu * nu), E / (2 * (1 + nu))
    G = 0.5 * (F2.T @ F2 - np.eye(2))
    S = lam * np.trace(G) * np.eye(2) + 2 * mu * G
    J = np.linalg.det(F2)
    return S, F2 @ S @ F2.T / J, J


def _embed(a2):
    out = np.zeros((3, 3))
    out[:2, :2] = a2
    return out


def _check(st, S, sigma3, T, rel=1e-12):
    """Every triangle carries the closed-form S (reference frame) and σ (3×3, deformed frame), and the principal
    values (descending) are the eigenvalues of those tensors."""
    scale = max(np.abs(S).max(), np.abs(sigma3).max())
    atol = rel * scale
    np.testing.assert_allclose(np.asarray(st.S), np.broadcast_to(S, (T, 2, 2)), rtol=rel, atol=atol)
    np.testing.assert_allclose(np.asarray(st.sigma), np.broadcast_to(sigma3, (T, 3, 3)), rtol=rel, atol=atol)
    sp = np.linalg.eigvalsh(S)[::-1]
    # σ is rank-2 in 3D (zero along the normal): its in-plane principal values are the eigenvalues of the
    # 2×2 tangent block, obtained on the host from the 3×3 tensor restricted to its range
    w = np.linalg.eigvalsh(sigma3)
    cp = np.delete(w, np.argmin(np.abs(w)))[::-1]
    np.testing.assert_allclose(np.asarray(st.S_principal), np.broadcast_to(sp, (T, 2)), rtol=rel, atol=atol)
    np.testing.assert_allclose(np.asarray(st.sigma_principal), np.broadcast_to(cp, (T, 2)), rtol=rel, atol=atol)


def test_uniaxial_stretch_nu0_closed_form(plate):
    """x = (λX, Y, 0), λ = 1.1, ν = 0: E11 = (λ²−1)/2 = 0.105, S11 = E·E11 = 10.5 MPa, S22 = S12 = 0; J = λ, so
    the Cauchy σ11 = λ² S11 / J = λ S11 = 11.55 MPa (not λ² S11 = 12.705: the `J = 1` mutation), σ22 = 0.
    Written out by hand, independent of the module's formulas."""
    mesh, system = plate
    lam = 1.1
    st = membrane_stresses(system, _deform(mesh, [[lam, 0], [0, 1], [0, 0]]), ShellMaterial(E_MOD, 0.0, 0.5))
    T = mesh.n_triangles
    S11 = E_MOD * (lam * lam - 1) / 2
    assert S11 == pytest.approx(10.5, rel=1e-14)
    _check(st, np.diag([S11, 0.0]), np.diag([lam * S11, 0.0, 0.0]), T)
    np.testing.assert_allclose(np.asarray(st.sigma_principal), np.broadcast_to([11.55, 0.0], (T, 2)),
                               rtol=1e-12, atol=1e-12)


def test_equibiaxial_stretch_cauchy_equals_pk2(plate):
    """x = λ(X, Y, 0), ν = 0.3: E = e I with e = (λ²−1)/2, S = E/(1−ν) e I, and J = λ², so σ = λ² S / λ² = S
    exactly (a missing 1/J would give λ² S)."""
    mesh, system = plate
    lam, nu = 1.05, 0.3
    st = membrane_stresses(system, _deform(mesh, [[lam, 0], [0, lam], [0, 0]]), ShellMaterial(E_MOD, nu, 0.5))
    s = E_MOD / (1 - nu) * (lam * lam - 1) / 2
    _check(st, s * np.eye(2), _embed(s * np.eye(2)), mesh.n_triangles)


@pytest.mark.parametrize("nu", [0.3, -0.5])
def test_simple_shear_and_general_stretch_push_forward(plate, nu):
    """Simple shear x = (X + γY, Y, 0) (J = 1, so σ = F S Fᵀ) and a general in-plane F with J ≠ 1, with ν ≠ 0:
    S = λ' tr(E) I + 2μ E (plane stress λ' = Eν/(1−ν²), μ = E/(2(1+ν))) and σ = F S Fᵀ / det F, on the host.
    The thickness does not enter (membrane stress per reference thickness, module docstring)."""
    mesh, system = plate
    g = 0.2
    lam, mu = E_MOD * nu / (1 - nu * nu), E_MOD / (2 * (1 + nu))
    # simple shear by hand: E = [[0, γ/2], [γ/2, γ²/2]]
    S_shear = np.array([[lam * g * g / 2, mu * g], [mu * g, (lam + 2 * mu) * g * g / 2]])
    F_shear = np.array([[1.0, g], [0.0, 1.0]])
    cases = [(F_shear, S_shear), (np.array([[1.12, 0.07], [-0.03, 0.94]]), None)]
    for F2, S_hand in cases:
        S, sigma, J = _svk(F2, E_MOD, nu)
        if S_hand is not None:
            np.testing.assert_allclose(S, S_hand, rtol=1e-14)
            assert J == pytest.approx(1.0, rel=1e-15)
        else:
            assert abs(J - 1) > 0.03
        for t in (0.5, 2.0):
            st = membrane_stresses(system, _deform(mesh, np.vstack([F2, [0, 0]])), ShellMaterial(E_MOD, nu, t))
            _check(st, S, _embed(sigma), mesh.n_triangles)
        # the tangent-basis components (`tangent_stress`): σ_t = B σ Bᵀ with the orthonormal basis t1 ∥ F e1
        ts = tangent_stress(system, _deform(mesh, np.vstack([F2, [0, 0]])), ShellMaterial(E_MOD, nu, 0.5))
        t1, t2 = np.asarray(ts.t1).T, np.asarray(ts.t2).T
        f1 = np.append(F2[:, 0], 0.0) / np.linalg.norm(F2[:, 0])
        np.testing.assert_allclose(t1, np.broadcast_to(f1, t1.shape), atol=1e-14)
        np.testing.assert_allclose(np.abs(np.sum(t1 * t2, 1)), 0.0, atol=1e-14)
        s3 = _embed(sigma)
        for (a, b), comp in zip(((t1, t1), (t1, t2), (t2, t2)), ts.sigma):
            np.testing.assert_allclose(np.asarray(comp), np.einsum("ti,ij,tj->t", a, s3, b),
                                       rtol=1e-12, atol=1e-12 * np.abs(sigma).max())


def test_rigid_rotation_rotates_cauchy_and_keeps_principal_values(plate):
    """A rigid 3D rotation Q (out of the plane too) and translation of a stretched state: S (reference frame) and
    the principal values are unchanged, σ → Q σ Qᵀ, the normal → Q e_z, and the principal directions rotate
    with Q (up to sign); the unrotated σ is the closed form F S Fᵀ / J."""
    mesh, system = plate
    nu = 0.25
    F2 = np.array([[1.08, 0.04], [0.02, 0.97]])
    S, sigma, _ = _svk(F2, E_MOD, nu)
    mat = ShellMaterial(E_MOD, nu, 0.5)
    F3 = np.vstack([F2, [0, 0]])
    rng = np.random.default_rng(7)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    Q *= np.sign(np.linalg.det(Q))  # proper rotation
    base = membrane_stresses(system, _deform(mesh, F3), mat)
    rot = membrane_stresses(system, _deform(mesh, Q @ F3, shift=(1.0, -2.0, 3.0)), mat)
    T = mesh.n_triangles
    _check(base, S, _embed(sigma), T)
    _check(rot, S, Q @ _embed(sigma) @ Q.T, T)
    np.testing.assert_allclose(np.asarray(rot.sigma_principal), np.asarray(base.sigma_principal), rtol=1e-12)
    assert np.asarray(base.sigma_principal)[0, 0] - np.asarray(base.sigma_principal)[0, 1] > 1.0  # distinct
    np.testing.assert_allclose(np.asarray(rot.normal), np.broadcast_to(Q[:, 2], (T, 3)), atol=1e-13)
    d0, d1 = np.asarray(base.sigma_directions), np.asarray(rot.sigma_directions)
    cosines = np.einsum("tki,tki->tk", d1, np.einsum("ij,tkj->tki", Q, d0))
    np.testing.assert_allclose(np.abs(cosines), 1.0, atol=1e-12)
