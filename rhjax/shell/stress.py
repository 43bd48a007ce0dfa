"""Membrane stresses per element: 2nd Piola-Kirchhoff and Cauchy, principal values and directions.

All stresses are *membrane* stresses (the mid-surface, constant per triangle), in MPa:

- `S`: 2nd Piola-Kirchhoff, `S = λ' tr(E_m) I + 2μ E_m`, components in the reference (x, y) frame;
- `sigma`: Cauchy, `σ = F S Fᵀ / J` with F the 3×2 surface deformation gradient and J the surface
  area ratio (the thickness change of the plane-stress shell is not tracked: σ is force per deformed
  mid-surface length divided by the reference thickness). It is a 3×3 tensor lying in the deformed
  tangent plane; `sigma_t` gives its 2×2 components in the orthonormal tangent basis `tangent (T, 2, 3)`
  (t1 along r_,x, t2 = n × t1).

Principal values are sorted descending (`[:, 0]` is the first / maximal principal stress); the
directions are 3D unit vectors (for S in the reference plane, z = 0; for σ in the deformed tangent plane).
Eigenvectors are ill-defined at isotropic points; use `rhjax.analysis.alignment` for smooth, differentiable metrics.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..analysis.alignment import DEFAULT_ANNULUS, Annulus, alignment, annulus_mask, compressed_fraction
from .assembly import ShellSystem, shell_system
from .energy import (ShellMaterial, deformation_gradient, lame_plane_stress, membrane_strain, unit_normal, vec_cross,
                     vec_dot)


__all__ = ["MembraneStress", "TangentStress", "annulus_compression", "membrane_stresses", "principal_2x2", "radial_alignment",
           "tangent_stress"]


class TangentStress(eqx.Module):
    """Membrane stress components per element (element axis last), from `tangent_stress`.

    `S = (s11, s12, s22)`: 2nd Piola-Kirchhoff in the reference frame; `sigma = (c11, c12, c22)`: Cauchy in
    the orthonormal deformed tangent basis `t1` (along r_,x), `t2 = n × t1`; `t1, t2, n`: `(3, T)`.
    """

    S: tuple
    sigma: tuple
    t1: jax.Array
    t2: jax.Array
    n: jax.Array


class MembraneStress(eqx.Module):
    """Per-element membrane stresses (see module docstring); arrays have the element axis first."""

    S: jnp.ndarray  # (T, 2, 2)
    sigma: jnp.ndarray  # (T, 3, 3)
    sigma_t: jnp.ndarray  # (T, 2, 2)
    tangent: jnp.ndarray  # (T, 2, 3)
    normal: jnp.ndarray  # (T, 3)
    S_principal: jnp.ndarray  # (T, 2)
    S_directions: jnp.ndarray  # (T, 2, 3)
    sigma_principal: jnp.ndarray  # (T, 2)
    sigma_directions: jnp.ndarray  # (T, 2, 3)


def principal_2x2(a11, a12, a22):
    """Eigenvalues (descending) and the angle φ of the first eigenvector of symmetric 2×2 matrices."""
    m = 0.5 * (a11 + a22)
    d = jnp.sqrt((0.5 * (a11 - a22)) ** 2 + a12 * a12)
    phi = 0.5 * jnp.arctan2(2.0 * a12, a11 - a22)
    return m + d, m - d, phi


def tangent_stress(system: ShellSystem, x, material: ShellMaterial) -> TangentStress:
    """Membrane stresses of every element of `system` at deformed positions `x (N, 3)` (pure, jittable,
    differentiable in `x`, the material and the system's reference geometry `geom.dm_inv`).

    `material` fields are scalars or per-element `(T,)`.
    """
    tri = system.triangles
    q0, q1, q2 = (x[tri[:, k]].T for k in range(3))  # (3, T)
    fx, fy = deformation_gradient(q0, q1, q2, system.geom)
    e11, e12, e22 = membrane_strain(q0, q1, q2, system.geom)
    lam, mu = lame_plane_stress(material.E, material.nu)
    tr = e11 + e22
    s11, s12, s22 = lam * tr + 2 * mu * e11, 2 * mu * e12, lam * tr + 2 * mu * e22
    n = unit_normal(q0, q1, q2)
    t1 = fx / jnp.sqrt(vec_dot(fx, fx))[None]
    t2 = vec_cross(n, t1)
    # F in the tangent basis: [[t1·fx, t1·fy], [0, t2·fy]] (t2·fx = 0 by construction); σ_t = F2 S F2ᵀ / J.
    f11, f12, f22 = vec_dot(t1, fx), vec_dot(t1, fy), vec_dot(t2, fy)
    J = f11 * f22
    g11 = f11 * s11 + f12 * s12
    g12 = f11 * s12 + f12 * s22
    g22 = f22 * s22
    c11 = (g11 * f11 + g12 * f12) / J
    c12 = (g12 * f22) / J
    c22 = (g22 * f22) / J
    return TangentStress((s11, s12, s22), (c11, c12, c22), t1, t2, n)


def membrane_stresses(system: ShellSystem, x, material: ShellMaterial) -> MembraneStress:
    """`tangent_stress` as tensors, principal values and directions, element axis first (jitted: one program per
    mesh, a uniform or patch material alike; differentiable in x and the material)."""
    return _membrane_stresses(system, jnp.asarray(x), material.as_fields(system.n_triangles))


@eqx.filter_jit  # op by op, the ~600 small operations cost 0.1-0.3 s a call
def _membrane_stresses(system: ShellSystem, x, material: ShellMaterial) -> MembraneStress:
    ts = tangent_stress(system, x, material)
    (s11, s12, s22), (c11, c12, c22), t1, t2, n = ts.S, ts.sigma, ts.t1, ts.t2, ts.n
    T = s11.shape[0]
    S = jnp.stack([jnp.stack([s11, s12], -1), jnp.stack([s12, s22], -1)], -2)
    st = jnp.stack([jnp.stack([c11, c12], -1), jnp.stack([c12, c22], -1)], -2)
    tb = jnp.stack([t1.T, t2.T], axis=1)  # (T, 2, 3)
    sigma = jnp.einsum("tai,tab,tbj->tij", tb, st, tb)
    sp1, sp2, sphi = principal_2x2(s11, s12, s22)
    cp1, cp2, cphi = principal_2x2(c11, c12, c22)
    z = jnp.zeros(T)
    d1 = jnp.stack([jnp.cos(sphi), jnp.sin(sphi), z], -1)
    d2 = jnp.stack([-jnp.sin(sphi), jnp.cos(sphi), z], -1)
    e1 = jnp.cos(cphi)[:, None] * t1.T + jnp.sin(cphi)[:, None] * t2.T
    e2 = -jnp.sin(cphi)[:, None] * t1.T + jnp.cos(cphi)[:, None] * t2.T
    return MembraneStress(
        S=S, sigma=sigma, sigma_t=st, tangent=tb, normal=n.T,
        S_principal=jnp.stack([sp1, sp2], -1), S_directions=jnp.stack([d1, d2], 1),
        sigma_principal=jnp.stack([cp1, cp2], -1), sigma_directions=jnp.stack([e1, e2], 1),
    )


def radial_alignment(mesh, sol, material: ShellMaterial, *, annulus=DEFAULT_ANNULUS) -> float:
    """Host (the convenience of `rhjax.analysis.alignment.alignment` for a solved patch wall): the hard-annulus alignment about the mesh's patch of `sol` (a `ShellSolution` or positions
    `(N, 3)`) with `material`; the geometry is the mesh's (cached) `ShellSystem`. A measure of direction only
    where the annulus is in tension: `annulus_compression` says how much of it is not."""
    return _alignment_and_compression(mesh, sol, material, annulus)[0]


def annulus_compression(mesh, sol, material: ShellMaterial, *, annulus=DEFAULT_ANNULUS) -> float:
    """Host: the share of the annulus (by area) where σ_rr or σ_θθ is compressive
    (`rhjax.analysis.alignment.compressed_fraction`; arguments as in `radial_alignment`): 0 for a wall in
    tension, where `radial_alignment` lies in [−1, 1]; above 0 it is not an alignment (e.g. a strongly auxetic ν)."""
    return _alignment_and_compression(mesh, sol, material, annulus)[1]


def _alignment_and_compression(mesh, sol, material, annulus):
    annulus_mask(mesh, annulus)  # validates the mesh and the annulus
    x = jnp.asarray(getattr(sol, "x", sol))
    system = shell_system(mesh)
    a, frac = _alignment_at(system, x, material.as_fields(system.n_triangles),
                            jnp.asarray(mesh.patch_center, float), jnp.asarray(float(mesh.patch_radius)),
                            Annulus(*annulus))
    return float(a), float(frac)


@eqx.filter_jit  # one program per mesh (and annulus, whose multiples are static), every material and radius traced
def _alignment_at(system, x, material, center, radius, window):
    stress, centroids, areas = tangent_stress(system, x, material), system.centroids(), system.geom.area
    return (alignment(stress, centroids, center, radius, window, areas),
            compressed_fraction(stress, centroids, center, radius, window, areas))
