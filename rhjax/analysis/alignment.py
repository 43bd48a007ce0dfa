"""Radial-stress alignment around the patch (design.md §3): a smooth, eigenvector-free metric.

**Definition.** For every triangle whose *reference* centroid lies in the annulus
`a_in·R ≤ |X_c − X_0| ≤ a_out·R` (default 1 ≤ r/R ≤ 1.5: just outside the patch, where its influence has
not faded; `patch_mesh` resolves both circles by mesh edges, so the annulus is exact):

- σ: the Cauchy membrane stress of the triangle (`rhjax.shell.stress`), in its deformed tangent plane;
- e_r: the reference radial direction `(X_c − X_0, 0)` projected on the deformed tangent plane and
  normalised; e_θ = n × e_r;
- `a = (σ_rr − σ_θθ) / (σ_rr + σ_θθ)`, with σ_rr = e_r·σ·e_r, σ_θθ = e_θ·σ·e_θ; since
  σ_rr − σ_θθ = (σ1 − σ2) cos 2(θ1 − θ_r), a is +(σ1−σ2)/(σ1+σ2) for radial, −… for circumferential
  first principal stress, 0 for isotropic stress;
- `radial_alignment` = Σ A_ref a / Σ A_ref over the annulus triangles (A_ref: reference area).

The metric is smooth in the positions (no eigenvectors), so it can be differentiated through the
equilibrium. A clamped square is slightly anisotropic around its centre even when uniform, so every scene
should be compared with `radial_alignment_uniform`, the same metric on the same mesh with the background
material and load everywhere.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..errors import ParameterError, check_real
from ..shell.energy import ShellMaterial, build_geometry
from ..shell.stress import _components

__all__ = ["DEFAULT_ANNULUS", "alignment_function", "annulus_mask", "radial_alignment", "radial_alignment_uniform"]

#: Default annulus (inner, outer) as multiples of the patch radius.
DEFAULT_ANNULUS = (1.0, 1.5)


def annulus_mask(mesh, annulus=DEFAULT_ANNULUS) -> np.ndarray:
    """Bool `(T,)`: triangles whose reference centroid lies in the annulus (multiples of R)."""
    if mesh.patch_radius is None:
        raise ParameterError("radial alignment needs a mesh with a patch (mesh.patch_radius is None)")
    a_in = check_real("annulus[0]", annulus[0], 0.0)
    a_out = check_real("annulus[1]", annulus[1], a_in, lo_open=True)
    r = np.hypot(*(mesh.centroids - mesh.patch_center).T) / mesh.patch_radius
    mask = (r >= a_in) & (r <= a_out)
    if not mask.any():
        raise ParameterError("the alignment annulus contains no triangle; refine the mesh")
    return mask


def radial_hoop(c11, c12, c22, t1, t2, rad):
    """σ_rr and σ_θθ of tangent-plane stresses `(c11, c12, c22)` in the basis `(t1, t2)` (3, T), for the
    radial direction `rad` (3, T) projected on that plane (element axis last)."""
    a1 = jnp.sum(rad * t1, axis=0)
    a2 = jnp.sum(rad * t2, axis=0)
    r2 = a1 * a1 + a2 * a2
    nr = jnp.sqrt(jnp.where(r2 > 0, r2, 1.0))  # a point at the centre has no radial direction: keep it finite
    c, s = a1 / nr, a2 / nr
    srr = c * c * c11 + 2 * c * s * c12 + s * s * c22
    stt = s * s * c11 - 2 * c * s * c12 + c * c * c22
    return srr, stt


def alignment_function(mesh, annulus=DEFAULT_ANNULUS):
    """Pure jittable `f(x (N, 3), material) -> scalar` computing `radial_alignment` (for gradients)."""
    mask = annulus_mask(mesh, annulus)
    idx = np.flatnonzero(mask)
    tri = jnp.asarray(mesh.triangles[idx])
    dm_inv = build_geometry(mesh).dm_inv[:, :, idx]
    w = mesh.areas[idx]
    w = jnp.asarray(w / w.sum())
    rad = mesh.centroids[idx] - mesh.patch_center
    rad = jnp.asarray(np.concatenate([rad, np.zeros((idx.size, 1))], axis=1).T)  # (3, Ta)

    def f(x, material: ShellMaterial):
        mat = ShellMaterial(*(jnp.asarray(v)[idx] if jnp.ndim(v) == 1 else v for v in (material.E, material.nu, material.thickness)))
        _, (c11, c12, c22), t1, t2, n = _components(jnp.asarray(x), tri, dm_inv, mat)
        srr, stt = radial_hoop(c11, c12, c22, t1, t2, rad)
        return jnp.sum(w * (srr - stt) / (srr + stt))

    return f


def radial_alignment(mesh, sol, material: ShellMaterial, *, annulus=DEFAULT_ANNULUS) -> float:
    """Radial alignment (module docstring) of the solution `sol` (a `ShellSolution` or positions `(N, 3)`)."""
    x = getattr(sol, "x", sol)
    return float(alignment_function(mesh, annulus)(x, material))


def radial_alignment_uniform(mesh, material: ShellMaterial, load, *, annulus=DEFAULT_ANNULUS, options=None):
    """The same metric for the *uniform* wall on the same mesh: background E/ν/t and background pressure.

    The background is the value outside the patch (`mesh.region == 0`). Returns `(alignment, solution)`.
    """
    from ..shell.loads import PressureLoad  # noqa: PLC0415
    from ..shell.newton import NewtonOptions, solve_shell  # noqa: PLC0415

    out = mesh.region == 0

    def bg(v):
        v = np.asarray(v)
        return float(v) if v.ndim == 0 else float(np.median(v[out]))

    umat = ShellMaterial(bg(material.E), bg(material.nu), bg(material.thickness))
    info = tuple((k, v) for k, v in load.info if k in ("turgor_MPa", "atmospheric_offset_MPa", "load_MPa", "ratio_of"))
    uload = PressureLoad(p=jnp.asarray(bg(load.p)), follower=False, info=info + (("path", "conservative"),))
    sol = solve_shell(mesh, umat, uload, options=options or NewtonOptions())
    return radial_alignment(mesh, sol, umat, annulus=annulus), sol
