"""Total-Lagrangian St Venant-Kirchhoff thin shell energy, written once at element level.

**Discretisation.** One element per triangle, with a 12-node (36-dof) stencil: the triangle's own
vertices (slots 0-2), the three apexes across its edges (slot 3+k is across edge k, the edge opposite
vertex k) and, for each edge k, the two further apexes of that neighbour (slots 6+2k, 7+2k).
Positions only: no rotations, no edge directors.

- *Membrane* (slots 0-2): constant-strain triangle. With `F = [q1-q0, q2-q0] Dm⁻¹` (3×2, reference
  coordinates x, y of the flat wall), the Green-Lagrange strain of the mid-surface is
  `E_m = ½(FᵀF − I)` and the energy is `A · t · W(E_m)`.
- *Bending*: constant curvature per triangle in *divergence form* (the BST idea of Oñate & Zárate 2000,
  IJNME 47:557, with a better edge gradient): by the divergence theorem in reference coordinates,
  `∫_A r_,αβ dA = ∮ r_,α ν_β ds`, so `B_αβ = (1/A) Σ_k ℓ_k ν_kβ r_,α(m_k) · n`, with ℓ_k, ν_k the
  reference length and outward normal of edge k, m_k its midpoint and n the unit normal of the deformed
  triangle; `b = sym(B)` is the second fundamental form (= ΔII, the reference being flat) and the
  energy is `A · (t³/12) · W(b)`. The edge gradient `r_,α(m_k)` is the gradient at the midpoint of the
  least-squares quadratic through the edge's patch (both triangles and all their apexes, ≤ 8 nodes), one
  value per edge shared by both triangles. Hence
  * *consistency*: b is exact for quadratic surfaces (the fit is, and the midpoint rule integrates the
    linear gradient exactly along straight edges) on any mesh;
  * *force patch test*: `Σ_e A_e ∂b_e/∂q_i = 0` at every free node (interior edges cancel in pairs),
    so a constant moment field is in equilibrium.
  The former 6-point quadratic fit per triangle (Phaal & Calladine 1992) had the first property but not
  the second: it converged to a ~6 % too soft plate on unstructured meshes (and +80-95 % on criss-cross
  grids). This element converges as h² on all of them (tests/test_shell_verification.py).
- `W(M) = λ'/2 (tr M)² + μ M:M` with the plane-stress Lamé constants λ' = Eν/(1−ν²), μ = E/(2(1+ν)),
  so the bending part is exactly Kirchhoff's `D/2 [(tr κ)² − 2(1−ν) det κ]`, D = Et³/(12(1−ν²)).

**Clamp.** On an outline edge the edge gradient is prescribed as the reference frame, `r_,α = e_α`
(the edge nodes are fixed and the slope normal to the edge is zero): a clamp, not a hinge. Its term
`(ℓ_k ν_kβ / A) n_α` has no dof dependence (`ShellGeometry.clamp`).

**Layout.** Structure-of-arrays, element axis last (jax-notes §2): the stencil positions are `X (36, T)`
(row = 3·slot + component). Everything below is elementwise over T, so the per-element gradient is the
gradient of the *sum* and the 36 Hessian columns are 36 `jvp`s of it.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..errors import MeshError, check_array

__all__ = [
    "ShellGeometry",
    "ShellMaterial",
    "bending_energy",
    "build_geometry",
    "element_energy",
    "lame_plane_stress",
    "membrane_energy",
    "membrane_strain",
    "unit_normal",
]


class ShellMaterial(eqx.Module):
    """Isotropic SVK wall material: each field a scalar (uniform wall) or a per-triangle `(T,)` array.

    **Fields:** `E` Young's modulus (MPa), `nu` Poisson ratio, `thickness` (µm).

    A uniform wall keeps scalars, so no per-element patch fields exist (checkable: `is_uniform`).
    """

    E: jnp.ndarray
    nu: jnp.ndarray
    thickness: jnp.ndarray

    def __init__(self, E=100.0, nu=0.2, thickness=0.5):
        self.E = jnp.asarray(E, dtype=float)
        self.nu = jnp.asarray(nu, dtype=float)
        self.thickness = jnp.asarray(thickness, dtype=float)

    @property
    def is_uniform(self) -> bool:
        return all(jnp.ndim(v) == 0 for v in (self.E, self.nu, self.thickness))

    @staticmethod
    def with_patch(mesh, E=100.0, E_patch=None, nu=0.2, thickness=0.5) -> "ShellMaterial":
        """Wall with modulus `E` and `E_patch` inside the patch (mesh.region == 1); scalar if no patch."""
        validate_material(E, nu, thickness)
        if E_patch is None or mesh.patch_radius is None or float(E_patch) == float(E):
            return ShellMaterial(E, nu, thickness)
        validate_material(E_patch, nu, thickness)
        return ShellMaterial(np.where(mesh.region == 1, float(E_patch), float(E)), nu, thickness)


def validate_material(E, nu, thickness) -> None:
    """Host-side checks (before tracing): E > 0 (MPa), -1 < ν < 0.5, t > 0 (µm), all finite reals.

    Each field is a scalar or a per-triangle `(T,)` array; the message names the parameter, the first
    offending value and the allowed range (`ParameterError`).
    """
    check_array("E", E, (None,), 0.0, lo_open=True, allow_scalar=True)
    check_array("nu", nu, (None,), -1.0, 0.5, lo_open=True, hi_open=True, allow_scalar=True)
    check_array("thickness", thickness, (None,), 0.0, lo_open=True, allow_scalar=True)


def lame_plane_stress(E, nu):
    """Plane-stress Lamé constants (λ', μ) = (Eν/(1−ν²), E/(2(1+ν)))."""
    return E * nu / (1.0 - nu * nu), E / (2.0 * (1.0 + nu))


class ShellGeometry(eqx.Module):
    """Static per-element reference data (SoA, element axis last); built once by `build_geometry`.

    - `slots (T, 12)`: node index gathered into each stencil slot (module docstring; an absent slot
      gathers the element's vertex 0 with zero weight).
    - `area (T,)`, `dm_inv (2, 2, T)`: reference area and inverse edge matrix of the triangle.
    - `curv (2, 2, 12, T)`: `curv[α, β, s]` weight of slot position s in `B_αβ = (Σ_s curv[α,β,s] q_s)·n`,
      the divergence-form integral `(1/A) Σ_k ℓ_k ν_kβ r_,α(m_k)` over the interior edges k.
    - `clamp (2, T)`: `(1/A) Σ_k ℓ_k ν_kβ` over the element's clamped (outline) edges, where the edge
      gradient is the reference frame: they add `clamp[β] n_α` to `B_αβ`.
    """

    slots: jnp.ndarray
    area: jnp.ndarray
    dm_inv: jnp.ndarray
    curv: jnp.ndarray
    clamp: jnp.ndarray


#: Number of stencil slots of a bending element: own 3 vertices, 3 apexes across its edges, and the 2
#: further apexes of each neighbour.
N_SLOTS = 12


def _edge_gradient_weights(X, pts, valid, mid, ell, ridge, check=True):
    """Least-squares quadratic fit through the points `pts (E, P)` (mask `valid`) of every edge patch:
    weights `(E, 2, P)` giving the fitted gradient (∂/∂x, ∂/∂y) at the edge midpoint `mid (E, 2)`.

    Coordinates are scaled by the edge length; a tiny ridge `ridge` on the three quadratic coefficients
    keeps the fit defined where a patch does not determine a quadratic (fewer than 6 points, or points on
    a conic: corners and criss-cross grids); it never affects linear fields, so the gradient stays exact
    for linear and (up to O(ridge)) for quadratic surfaces wherever the patch determines them.
    """
    xi = (X[np.maximum(pts, 0)] - mid[:, None]) / ell[:, None, None]
    one = np.ones(pts.shape)
    V = np.stack([one, xi[..., 0], xi[..., 1], xi[..., 0] ** 2, xi[..., 0] * xi[..., 1], xi[..., 1] ** 2], axis=2)
    V = V * valid[..., None]
    N = np.einsum("epa,epb->eab", V, V) + ridge * np.diag([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])
    if check and np.any(np.linalg.cond(N[:, :3, :3]) > 1e8):
        raise MeshError("a bending edge patch is degenerate (its points are collinear)")
    # rows 1-2 of N⁻¹Vᵀ (the gradient coefficients) as (N⁻¹ e₁,₂)ᵀ Vᵀ: N is symmetric, 2 right-hand sides not P
    rows = np.linalg.solve(N, np.broadcast_to(np.eye(6)[:, 1:3], N.shape[:1] + (6, 2)))  # (E, 6, 2)
    return np.einsum("eka,epk->eap", rows, V) / ell[:, None, None]


def build_geometry(mesh, *, ridge: float = 1e-9, host: bool = False, check: bool = True) -> ShellGeometry:
    """Reference data of every element of `mesh` (numpy, host side). `check=False` skips the degenerate
    edge-patch test (a condition number per patch; for the nearby meshes of a finite difference of a
    checked one)."""
    X = mesh.nodes
    tri = mesh.triangles
    opp = mesh.opposite
    T = tri.shape[0]
    P = X[tri]  # (T, 3, 2)
    dm = np.stack([P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]], axis=2)  # (T, 2, 2) columns = edges
    det = dm[:, 0, 0] * dm[:, 1, 1] - dm[:, 0, 1] * dm[:, 1, 0]
    if np.any(det <= 0):
        raise MeshError("inverted or degenerate triangle in shell geometry")
    dm_inv = np.stack(
        [np.stack([dm[:, 1, 1], -dm[:, 0, 1]], -1), np.stack([-dm[:, 1, 0], dm[:, 0, 0]], -1)], axis=1
    ) / det[:, None, None]
    area = 0.5 * det
    # Edges: edge k of triangle e joins vertices k+1, k+2; find the neighbour f and its local edge j.
    ea, eb = tri[:, [1, 2, 0]], tri[:, [2, 0, 1]]
    key = np.minimum(ea, eb) * (X.shape[0] + 1) + np.maximum(ea, eb)  # (T, 3)
    flat = key.ravel()
    order = np.argsort(flat, kind="stable")
    nb = -np.ones(3 * T, np.int64)  # flat (e, k) index of the same edge in the neighbour
    same = flat[order[1:]] == flat[order[:-1]]
    i0, i1 = order[:-1][same], order[1:][same]
    nb[i0], nb[i1] = i1, i0
    nb = nb.reshape(T, 3)
    interior = nb >= 0
    if not np.array_equal(interior, opp >= 0):
        raise MeshError("mesh adjacency (opposite) is inconsistent with its triangles")
    f, j = np.where(interior, nb // 3, 0), np.where(interior, nb % 3, 0)
    # Stencil slots: own vertices, apexes across the edges, the neighbour's two other apexes per edge.
    own = np.broadcast_to(tri[:, :1], (T, 3))
    apex = np.where(interior, opp, -1)
    second = np.stack([opp[f, (j + 1) % 3], opp[f, (j + 2) % 3]], axis=2)  # (T, 3, 2)
    second = np.where(interior[..., None], second, -1).reshape(T, 6)
    raw = np.concatenate([tri, apex, second], axis=1)  # (T, 12), -1 = absent
    # A node may appear in two slots (small or irregular meshes): only its first slot carries weight.
    first = raw >= 0
    for s in range(1, N_SLOTS):
        first[:, s] &= ~np.any(raw[:, :s] == raw[:, s : s + 1], axis=1)
    slots = np.where(raw >= 0, raw, np.concatenate([tri, own, np.repeat(own, 2, axis=1)], axis=1))
    # Edge patches (the same point set seen from either side): both triangles and all their apexes.
    a, b = P[:, [1, 2, 0]], P[:, [2, 0, 1]]  # (T, 3, 2) edge end points
    t_edge = b - a
    ell_k = np.linalg.norm(t_edge, axis=2)  # (T, 3)
    t_edge = t_edge / ell_k[..., None]
    nu_k = np.stack([t_edge[..., 1], -t_edge[..., 0]], axis=2)  # outward unit normal (CCW triangles)
    ee, kk = np.nonzero(interior)
    # patch points of edge (e, k): e's 3 vertices, e's apexes, f's apexes (includes e's vertex k) -> 9 with one repeat
    pe = np.concatenate([tri[ee], apex[ee], opp[f[ee, kk]]], axis=1)  # (Ei, 9)
    valid = pe >= 0
    for s in range(1, pe.shape[1]):
        valid[:, s] &= ~np.any(pe[:, :s] == pe[:, s : s + 1], axis=1)
    mid = 0.5 * (a[ee, kk] + b[ee, kk])
    gw = _edge_gradient_weights(X, pe, valid, mid, ell_k[ee, kk], ridge, check)  # (Ei, 2, 9)
    # Map the patch weights onto the element's slots.
    match = (pe[:, :, None] == raw[ee][:, None, :]) & first[ee][:, None, :] & valid[:, :, None]  # (Ei, 9, 12)
    if not np.all(match.sum(axis=2) == valid):
        raise MeshError("internal error: an edge-patch node is missing from its element stencil")
    w_slot = np.einsum("eap,eps->eas", gw, match.astype(float))  # (Ei, 2, 12)
    fac = (ell_k[ee, kk] / area[ee])[:, None] * nu_k[ee, kk]  # (Ei, 2) = ℓ ν_β / A
    curv = np.zeros((T, 2, 2, N_SLOTS))
    np.add.at(curv, ee, w_slot[:, :, None, :] * fac[:, None, :, None])
    bnd = ~interior
    clamp = np.sum(np.where(bnd[..., None], (ell_k / area[:, None])[..., None] * nu_k, 0.0), axis=1)  # (T, 2)
    # `host=True` keeps numpy arrays: callers inside a `pure_callback` must not dispatch to JAX
    # (a JAX call from a host callback deadlocks the CPU runtime).
    asarray = np.asarray if host else jnp.asarray
    return ShellGeometry(
        slots=asarray(slots),
        area=asarray(area),
        dm_inv=asarray(np.transpose(dm_inv, (1, 2, 0))),
        curv=asarray(np.transpose(curv, (1, 2, 3, 0))),
        clamp=asarray(clamp.T),
    )


# ---------------------------------------------------------------- element kernels (SoA, elementwise over T)


def vec_cross(a, b):
    """Cross product of 3-vectors stored component-first (`(3, ...)` structure-of-arrays layout)."""
    return jnp.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def vec_dot(a, b):
    """Dot product of 3-vectors stored component-first (`(3, ...)`)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _W(m11, m12, m22, lam, mu):
    tr = m11 + m22
    return 0.5 * lam * tr * tr + mu * (m11 * m11 + 2.0 * m12 * m12 + m22 * m22)


def slot_positions(X, geom: ShellGeometry):
    """Split the stencil positions `X (3·S, T)` into S slot positions `(3, T)`."""
    return [X[3 * s : 3 * s + 3] for s in range(X.shape[0] // 3)]


def deformation_gradient(q0, q1, q2, geom: ShellGeometry):
    """Columns r_,x and r_,y `(3, T)` of the membrane deformation gradient."""
    e1, e2 = q1 - q0, q2 - q0
    di = geom.dm_inv
    return e1 * di[0, 0][None] + e2 * di[1, 0][None], e1 * di[0, 1][None] + e2 * di[1, 1][None]


def membrane_strain(q0, q1, q2, geom: ShellGeometry):
    """Green-Lagrange membrane strain components (E11, E12, E22), each `(T,)`."""
    fx, fy = deformation_gradient(q0, q1, q2, geom)
    return 0.5 * (vec_dot(fx, fx) - 1.0), 0.5 * vec_dot(fx, fy), 0.5 * (vec_dot(fy, fy) - 1.0)


def membrane_energy(q, geom: ShellGeometry, material: ShellMaterial):
    lam, mu = lame_plane_stress(material.E, material.nu)
    e11, e12, e22 = membrane_strain(q[0], q[1], q[2], geom)
    return geom.area * material.thickness * _W(e11, e12, e22, lam, mu)


def unit_normal(q0, q1, q2):
    """Unit normal `(3, T)` of the deformed triangles `(q0, q1, q2)` (counter-clockwise: +z at the reference)."""
    n = vec_cross(q1 - q0, q2 - q0)
    return n / jnp.sqrt(vec_dot(n, n))[None]


def second_fundamental_form(q, geom: ShellGeometry):
    """(b11, b12, b22) `(T,)` of the deformed surface in reference coordinates (divergence form)."""
    n = unit_normal(q[0], q[1], q[2])
    # B_ab = (Σ_s c_abs q_s)·n + clamp_b n_a, summed over the slots as 12 (2, 2, T) multiply-adds per component,
    # not 48 (3, T) ones: the element programs' compile time grows with their op count (benchmarks/README.md)
    c = jnp.moveaxis(geom.curv, 2, 0)  # (S, 2, 2, T)
    g = [c[0] * qc[None, None] for qc in q[0]]  # 3 components, each (2, 2, T)
    for s in range(1, len(q)):
        g = [gc + c[s] * qc[None, None] for gc, qc in zip(g, q[s])]
    B = g[0] * n[0][None, None] + g[1] * n[1][None, None] + g[2] * n[2][None, None] + geom.clamp[None] * n[:2, None]
    return B[0, 0], 0.5 * (B[0, 1] + B[1, 0]), B[1, 1]


def bending_energy(q, geom: ShellGeometry, material: ShellMaterial):
    lam, mu = lame_plane_stress(material.E, material.nu)
    b11, b12, b22 = second_fundamental_form(q, geom)
    t = material.thickness
    return geom.area * (t * t * t / 12.0) * _W(b11, b12, b22, lam, mu)


def element_energy(X, geom: ShellGeometry, material: ShellMaterial):
    """Strain energy `(T,)` of every element from its stencil positions `X (3·N_SLOTS, T)`."""
    q = slot_positions(X, geom)
    return membrane_energy(q, geom, material) + bending_energy(q, geom, material)
