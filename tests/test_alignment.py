"""The radial-alignment metric (rhjax.analysis.alignment, design.md §3) on synthetic deformed states (no solves)."""

import dataclasses

import numpy as np
import pytest

import jax.numpy as jnp

from rhjax.analysis.alignment import Annulus, alignment, annulus_mask
from rhjax.shell.stress import radial_alignment
from rhjax.shell import ShellMaterial, membrane_stresses, shell_system, tangent_stress
from rhjax.mesh.wall import patch_mesh


@pytest.fixture(scope="module")
def mesh():
    return patch_mesh(h=2.0)


def _lift(X, z):
    return np.concatenate([X, z[:, None]], axis=1)


def _generic_state(X):
    """Dilated, sheared and bumped wall, with no symmetry about the patch centre (tension everywhere)."""
    x, y = X[:, 0] - 0.7, X[:, 1] + 0.4
    inplane = X * 1.02 + 0.01 * np.stack([y, 0.3 * x], 1) + 0.004 * np.stack([x * y, x * x], 1) / 10
    z = 1.5 * np.exp(-(x * x + 2 * y * y) / 40.0) * (1 + 0.2 * np.cos(np.arctan2(y, x)))
    return _lift(inplane, z)


def test_isotropic_stress_gives_zero(mesh):
    # uniform dilation: E = e I, so σ is isotropic for any ν
    for nu in (0.0, 0.2, 0.45):
        a = radial_alignment(mesh, _lift(1.01 * mesh.nodes, np.zeros(mesh.n_nodes)), ShellMaterial(100.0, nu, 0.5))
        assert abs(a) < 1e-12


def test_radial_stress_gives_plus_one(mesh):
    """A cone z = k r stretches only along the generators (E_rr = k²/2, E_θθ = 0): with ν = 0 the stress
    is uniaxial radial, a = +1 in the continuum; the P1 chords in the annulus deviate by O((h/r)²)."""
    r = np.hypot(*mesh.nodes.T)
    a = radial_alignment(mesh, _lift(mesh.nodes, 0.2 * r), ShellMaterial(100.0, 0.0, 0.5))
    assert a == pytest.approx(1.0, abs=0.03)


def test_circumferential_stress_gives_minus_one(mesh):
    """A constant radial displacement u_r = c has E_rr = 0 and E_θθ = c/r + (c/r)²/2: with ν = 0 the stress
    is uniaxial hoop, a = −1 in the continuum (P1 interpolation error O((h/r)²) in the annulus)."""
    X = mesh.nodes
    r = np.hypot(*X.T)
    x = X + 0.05 * X / np.maximum(r, 1e-12)[:, None]
    a = radial_alignment(mesh, _lift(x, np.zeros(mesh.n_nodes)), ShellMaterial(100.0, 0.0, 0.5))
    assert a == pytest.approx(-1.0, abs=0.03)


@pytest.mark.parametrize("angle", [0.3, np.pi / 2, 2.0])
def test_invariant_under_rotation_about_patch_centre(mesh, angle):
    mat = ShellMaterial(100.0, 0.2, 0.5)
    x = _generic_state(mesh.nodes)
    a0 = radial_alignment(mesh, x, mat)
    c, s = np.cos(angle), np.sin(angle)
    Rm = np.array([[c, -s], [s, c]])
    rot = dataclasses.replace(mesh, nodes=mesh.nodes @ Rm.T)
    xr = np.concatenate([x[:, :2] @ Rm.T, x[:, 2:]], axis=1)
    assert np.array_equal(annulus_mask(rot), annulus_mask(mesh))
    assert abs(a0) > 1e-3
    assert radial_alignment(rot, xr, mat) == pytest.approx(a0, rel=1e-10, abs=1e-13)


def test_matches_eigenvector_form(mesh):
    """a = (σ1 − σ2)/(σ1 + σ2) · cos 2θ, θ the angle between the first principal direction and e_r."""
    mat = ShellMaterial(100.0, 0.2, 0.5)
    x = _generic_state(mesh.nodes)
    st = membrane_stresses(shell_system(mesh), x, mat)
    m = annulus_mask(mesh)
    s1, s2 = np.asarray(st.sigma_principal)[m].T
    e1 = np.asarray(st.sigma_directions)[m, 0]
    n = np.asarray(st.normal)[m]
    rad = np.concatenate([mesh.centroids[m] - mesh.patch_center, np.zeros((m.sum(), 1))], axis=1)
    er = rad - np.sum(rad * n, 1, keepdims=True) * n
    er /= np.linalg.norm(er, axis=1, keepdims=True)
    cos2 = 2 * np.sum(e1 * er, 1) ** 2 - 1
    w = mesh.areas[m]
    ref = np.sum(w * (s1 - s2) / (s1 + s2) * cos2) / w.sum()
    assert np.all(s2 > 0)
    assert abs(ref) > 1e-3
    assert radial_alignment(mesh, x, mat) == pytest.approx(ref, rel=1e-9, abs=1e-12)


def test_smooth_window_tends_to_the_hard_one(mesh):
    """The smooth annulus (sigmoid edges of width δ) gives the hard-annulus value as δ → 0 (the circles are
    mesh edges, so no centroid sits on them)."""
    mat = ShellMaterial(100.0, 0.2, 0.5)
    x = jnp.asarray(_generic_state(mesh.nodes))
    system = shell_system(mesh)
    st = tangent_stress(system, x, mat)
    args = (st, system.centroids(), jnp.asarray(mesh.patch_center), mesh.patch_radius)
    hard = float(alignment(*args, Annulus(), system.geom.area))
    assert hard == pytest.approx(radial_alignment(mesh, x, mat), rel=1e-12)
    soft = [float(alignment(*args, Annulus(softness=d), system.geom.area)) for d in (0.3, 1e-4)]
    assert abs(soft[1] - hard) < 1e-9 < abs(soft[0] - hard)
