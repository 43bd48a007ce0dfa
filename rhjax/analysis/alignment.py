"""Radial-stress alignment around the patch (design.md §3): a smooth, eigenvector-free metric.

**Definition.** For every triangle in the window about the patch centre X_0 (default the *hard* annulus
`a_in·R ≤ |X_c − X_0| ≤ a_out·R` of reference centroids X_c, 1 ≤ r/R ≤ 1.5: just outside the patch, where its
influence has not faded; `patch_mesh` resolves both circles by mesh edges, so the annulus is exact):

- σ: the Cauchy membrane stress of the triangle (`rhjax.shell.stress.tangent_stress`), in its deformed
  tangent plane;
- e_r: the reference radial direction `(X_c − X_0, 0)` projected on the deformed tangent plane and
  normalised; e_θ = n × e_r;
- `a = (σ_rr − σ_θθ) / (σ_rr + σ_θθ)`, with σ_rr = e_r·σ·e_r, σ_θθ = e_θ·σ·e_θ; since
  σ_rr − σ_θθ = (σ1 − σ2) cos 2(θ1 − θ_r), a is +(σ1−σ2)/(σ1+σ2) for radial, −… for circumferential
  first principal stress, 0 for isotropic stress;
- `alignment` = Σ w a / Σ w with `w = A_ref × window` (A_ref: reference area).

A *smooth* window (`Annulus(softness=δ)`, `w_e = A_e σ((r_e − a_in R)/δ) σ((a_out R − r_e)/δ)`) makes the metric
differentiable in the centre and the radius (the coupled chain, where the patch moves with the parameters).
The metric is smooth in the positions (no eigenvectors), so it can be differentiated through the
equilibrium. A clamped square is slightly anisotropic around its centre even when uniform, so every scene
should be compared with the same metric for the uniform wall (`rhjax.scenes.shell.radial_alignment_uniform`).

This module computes metrics of given stresses; it runs no solver and knows no model.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ParameterError, check_real

__all__ = ["DEFAULT_ANNULUS", "Annulus", "alignment", "annulus_mask", "compressed_fraction", "warn_if_compressed"]

#: Default annulus (inner, outer) as multiples of the patch radius.
DEFAULT_ANNULUS = (1.0, 1.5)


class Annulus(eqx.Module):
    """The alignment window `inner·R ≤ r ≤ outer·R` (static multiples of the radius R).

    `softness`: `None` for the hard window (indicator of the reference centroid), or the width δ (µm; scalar
    or per element `(T,)`) of the sigmoid edges of the smooth window (module docstring).
    """

    inner: float = eqx.field(static=True, default=DEFAULT_ANNULUS[0])
    outer: float = eqx.field(static=True, default=DEFAULT_ANNULUS[1])
    softness: jax.Array | None = None

    def __call__(self, r, radius):
        """Window value `(T,)` at the distances `r` from the centre."""
        if self.softness is None:
            return ((r >= self.inner * radius) & (r <= self.outer * radius)).astype(r.dtype)
        d = self.softness
        return jax.nn.sigmoid((r - self.inner * radius) / d) * jax.nn.sigmoid((self.outer * radius - r) / d)


def annulus_mask(mesh, annulus=DEFAULT_ANNULUS) -> np.ndarray:
    """Bool `(T,)` (host): triangles whose reference centroid lies in the hard annulus (multiples of R);
    raises `ParameterError` for a mesh without a patch, a bad annulus or an empty one."""
    if mesh.patch_radius is None:
        raise ParameterError("radial alignment needs a mesh with a patch (mesh.patch_radius is None)")
    a_in = check_real("annulus[0]", annulus[0], 0.0)
    a_out = check_real("annulus[1]", annulus[1], a_in, lo_open=True)
    r = np.hypot(*(mesh.centroids - mesh.patch_center).T) / mesh.patch_radius
    mask = (r >= a_in) & (r <= a_out)
    if not mask.any():
        raise ParameterError("the alignment annulus contains no triangle; refine the mesh")
    return mask


def _radial_hoop(c11, c12, c22, t1, t2, rad):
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


def alignment(stress, centroids, center, radius, window: Annulus, areas):
    """Radial alignment (module docstring) of the stresses `stress` (pure, jittable, differentiable).

    **Main arguments:**

    - `stress`: a `rhjax.shell.stress.TangentStress` (`sigma = (c11, c12, c22)` in the tangent frame `t1`, `t2`),
      e.g. `tangent_stress(system, x, material)`.
    - `centroids (T, 2)`: reference centroids; `center (2,)`, `radius`: the patch.
    - `window`: an `Annulus` (hard or smooth).
    - `areas (T,)`: reference areas (weights; a zero area excludes a triangle, e.g. one without free node).

    Triangles with zero weight or exactly zero mean stress (σ_rr + σ_θθ = 0: unstressed) are left out. The
    ratio measures direction only where both σ_rr and σ_θθ are tensile: with one of them compressive it leaves
    [−1, 1] (e.g. a hoop compression under a strongly negative ν), with both its sign flips;
    `compressed_fraction` says how much of the window is so.
    """
    srr, stt, w = _window_stresses(stress, centroids, center, radius, window, areas)
    den = srr + stt
    ok = (w > 0) & (den != 0)
    a = jnp.where(ok, (srr - stt) / jnp.where(ok, den, 1.0), 0.0)
    w = jnp.where(ok, w, 0.0)
    return jnp.sum(w * a) / jnp.sum(w)


def compressed_fraction(stress, centroids, center, radius, window: Annulus, areas):
    """The share of the window's weight (arguments as in `alignment`) on triangles where σ_rr or σ_θθ is
    compressive (< 0), where the alignment's ratio is no measure of direction: 0 for a wall in tension."""
    srr, stt, w = _window_stresses(stress, centroids, center, radius, window, areas)
    return jnp.sum(jnp.where(jnp.minimum(srr, stt) < 0, w, 0.0)) / jnp.sum(w)


def warn_if_compressed(compressed, nu, *, stacklevel: int = 3) -> bool:
    """Host: a `RuntimeWarning` when the share `compressed` (`compressed_fraction`) is above 0, naming it and
    the Poisson ratio `nu` (the usual cause: a strongly negative ν): the alignment is then a number but no
    measure of direction. Returns whether it warned."""
    import warnings  # noqa: PLC0415

    share = float(compressed)
    if share > 0:
        warnings.warn(f"{100 * share:.3g} % of the alignment annulus is in compression (σ_rr or σ_θθ < 0; "
                      f"ν = {float(nu):g}): the radial alignment is no measure of direction there",
                      RuntimeWarning, stacklevel=stacklevel)
    return share > 0


def _window_stresses(stress, centroids, center, radius, window, areas):
    """`(σ_rr, σ_θθ, window weight)` per triangle `(T,)` about `center`."""
    rel = centroids - center[None, :]
    r = jnp.sqrt(jnp.sum(rel * rel, axis=1))
    rad = jnp.concatenate([rel, jnp.zeros((rel.shape[0], 1), rel.dtype)], axis=1).T
    srr, stt = _radial_hoop(*stress.sigma, stress.t1, stress.t2, rad)
    return srr, stt, areas * window(r, radius)
