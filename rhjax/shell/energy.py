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

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import MeshError, ParameterError, check_array

__all__ = [
    "GeometryStencil",
    "ShellGeometry",
    "ShellMaterial",
    "bending_energy",
    "build_geometry",
    "element_energy",
    "geometry_stencil",
    "lame_plane_stress",
    "membrane_energy",
    "membrane_strain",
    "reference_geometry",
    "unit_normal",
]


def _real_array(name: str, value):
    """`value` as a float array (traced values pass through); a string, a bool or other non-number is refused by
    name (found by probing: ShellMaterial(E=True) solved a wall of 1 MPa)."""
    try:
        if not isinstance(value, jax.core.Tracer) and np.asarray(value).dtype == bool:
            raise TypeError("a bool")  # jnp.asarray reads True as 1
        return jnp.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"parameter '{name}' = {value!r}: must be a real number or an array of them (MPa for "
                             f"E, µm for thickness)") from None


class ShellMaterial(eqx.Module):
    """Isotropic SVK wall material: each field a scalar (uniform wall) or a per-triangle `(T,)` array.

    **Fields:** `E` Young's modulus (MPa), `nu` Poisson ratio, `thickness` (µm).

    A uniform wall keeps scalars, so no per-element patch fields exist (checkable: `is_uniform`).
    """

    E: jnp.ndarray
    nu: jnp.ndarray
    thickness: jnp.ndarray

    def __init__(self, E=100.0, nu=0.2, thickness=0.5):
        self.E, self.nu, self.thickness = (_real_array(k, v) for k, v in
                                           (("E", E), ("nu", nu), ("thickness", thickness)))

    def as_fields(self, n_triangles: int) -> "ShellMaterial":
        """The same material with `E` per element `(T,)` (a scalar broadcast): the canonical shape of the
        compiled wall programs, so a uniform and a patch wall run one program (`ShellParams.as_fields`)."""
        return eqx.tree_at(lambda m: m.E, self, jnp.broadcast_to(self.E, (n_triangles,)))

    @property
    def is_uniform(self) -> bool:
        return all(jnp.ndim(v) == 0 for v in (self.E, self.nu, self.thickness))

    @staticmethod
    def with_patch(mesh, E=100.0, E_patch=None, nu=0.2, thickness=0.5) -> "ShellMaterial":
        """Wall with modulus `E` and `E_patch` inside the patch (mesh.region == 1); scalar when `E_patch` is None
        or equal to `E`. A patch modulus on a mesh without a patch is refused (it was silently dropped)."""
        validate_material(E, nu, thickness)
        if E_patch is not None and mesh.patch_radius is None and float(E_patch) != float(E):
            raise ParameterError("a patch modulus needs a mesh with a patch (mesh.patch_radius is None): "
                                 "use rhjax.mesh.wall.patch_mesh, or E_patch = None for a uniform wall")
        if E_patch is None or float(E_patch) == float(E):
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


class GeometryStencil(eqx.Module):
    """The connectivity half of the reference geometry (integer leaves, built once per mesh by
    `geometry_stencil`): with it the float half is a pure, differentiable function of the node positions
    (`reference_geometry`), so a moved reference mesh (the wall's patch-radius morph, a shape derivative)
    needs no host code.

    - `triangles (T, 3)`; `slots (T, 12)` (as in `ShellGeometry`);
    - `patch (T, 3, 9)`: the nodes of the least-squares patch of edge k of element e — e's 3 vertices, e's 3
      apexes, the neighbour's 3 apexes (0 where absent);
    - `point_slot (T, 3, 9)`: the stencil slot that carries each patch point's weight, −1 for a point that is
      absent, repeated, or on a clamped (outline) edge's patch;
    - `interior (T, 3)`: 1.0 for an interior edge, 0.0 for a clamped one;
    - `ridge` (static): the tiny ridge on the quadratic coefficients of the edge fits (`_geometry_values`).
    """

    triangles: jnp.ndarray
    slots: jnp.ndarray
    patch: jnp.ndarray
    point_slot: jnp.ndarray
    interior: jnp.ndarray
    ridge: float = eqx.field(static=True, default=1e-9)


def geometry_stencil(mesh, *, ridge: float = 1e-9) -> GeometryStencil:
    """`GeometryStencil` of `mesh` (host numpy, once per mesh)."""
    X, tri, opp = mesh.nodes, mesh.triangles, mesh.opposite
    T = tri.shape[0]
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
    # Edge patches (the same point set seen from either side): both triangles and all their apexes:
    # e's 3 vertices, e's apexes, f's apexes (includes e's vertex k) -> 9 with one repeat.
    pe = np.concatenate([np.broadcast_to(tri[:, None], (T, 3, 3)), np.broadcast_to(apex[:, None], (T, 3, 3)),
                         np.where(interior[..., None], opp[f], -1)], axis=2)  # (T, 3, 9)
    valid = (pe >= 0) & interior[..., None]
    for s in range(1, pe.shape[2]):
        valid[..., s] &= ~np.any(pe[..., :s] == pe[..., s : s + 1], axis=2)
    # The slot of each patch point: its node's first slot in the element's stencil.
    match = (pe[..., :, None] == raw[:, None, None, :]) & first[:, None, None, :] & valid[..., None]  # (T,3,9,12)
    if not np.all(match.sum(axis=3) == valid):
        raise MeshError("internal error: an edge-patch node is missing from its element stencil")
    point_slot = np.where(valid, np.argmax(match, axis=3), -1)
    i32 = lambda a: jnp.asarray(a, jnp.int32)  # noqa: E731
    return GeometryStencil(triangles=i32(tri), slots=i32(slots), patch=i32(np.maximum(pe, 0)),
                           point_slot=i32(point_slot), interior=jnp.asarray(interior, float), ridge=ridge)


def _edge_matrices(xp, P):
    """Edge matrices `(T, 2, 2)` (columns = the edges from vertex 0) and their determinants (2 × area) of the
    triangles with vertex positions `P (T, 3, 2)`."""
    dm = xp.stack([P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]], axis=2)
    return dm, dm[:, 0, 0] * dm[:, 1, 1] - dm[:, 0, 1] * dm[:, 1, 0]


def _spd_inverse_columns(xp, A, cols):
    """Columns `cols` of `A⁻¹` for a stack of small symmetric positive definite matrices `A (..., n, n)`, as
    `(..., n, len(cols))`: an unrolled Cholesky factorisation and two triangular sweeps in elementwise array
    operations (numpy on the host, jax.numpy when traced; the same numbers either way). Its jax derivative is
    `d(A⁻¹e) = −A⁻¹ dA A⁻¹e` with the primal's factor (two sweeps per column: fewer operations than
    differentiating the factorisation; measured, no clear compile-time gain).

    Not `linalg.solve`: jaxlib (0.10) runs a large batch of LAPACK solves as tasks on XLA's intra-op thread
    pool and waits for them on a pool thread, so two such programs running at once on a 2-core CPU (a scan's
    slices on two CPU devices, a thread per slice) each held a pool thread waiting for the other's tasks: the
    scan hung (`rhjax.linalg.dense`; tests/test_concurrent_programs.py).
    """
    if xp is np:
        return _spd_columns(np, A, cols)[0]
    return _spd_inverse_columns_jax(A, tuple(cols))


def _cholesky(xp, A):
    n = A.shape[-1]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        L[j][j] = xp.sqrt(A[..., j, j] - sum(L[j][k] * L[j][k] for k in range(j)))
        for i in range(j + 1, n):
            L[i][j] = (A[..., i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    return L


def _cholesky_solve(L, b):
    """`x` with `L Lᵀ x = b` (lists of n components; a component of `b` may be a Python number)."""
    n = len(L)
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))) / L[i][i]
    return x


def _spd_columns(xp, A, cols):
    n = A.shape[-1]
    L = _cholesky(xp, A)
    X = [_cholesky_solve(L, [1.0 if i == c else 0.0 for i in range(n)]) for c in cols]
    return xp.stack([xp.stack(x, axis=-1) for x in X], axis=-1), (L, X)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _spd_inverse_columns_jax(A, cols):
    return _spd_columns(jnp, A, cols)[0]


@_spd_inverse_columns_jax.defjvp
def _spd_inverse_columns_jvp(cols, primals, tangents):
    (A,), (dA,) = primals, tangents
    out, (L, X) = _spd_columns(jnp, A, cols)
    n = A.shape[-1]
    dX = [_cholesky_solve(L, [-sum(dA[..., i, j] * x[j] for j in range(n)) for i in range(n)]) for x in X]
    return out, jnp.stack([jnp.stack(d, axis=-1) for d in dX], axis=-1)


def _geometry_values(xp, stencil, X):
    """The float data of `ShellGeometry` from node positions `X (N, 2)`, in the array namespace `xp`
    (numpy on the host, jax.numpy when traced), plus the linear-part normal matrices of the edge fits (for
    the host check). Element axis first here; transposed by the caller."""
    tri, patch, point_slot = (xp.asarray(a) for a in (stencil.triangles, stencil.patch, stencil.point_slot))
    interior = xp.asarray(stencil.interior)
    P = X[tri]  # (T, 3, 2)
    dm, det = _edge_matrices(xp, P)
    dm_inv = xp.stack(
        [xp.stack([dm[:, 1, 1], -dm[:, 0, 1]], -1), xp.stack([-dm[:, 1, 0], dm[:, 0, 0]], -1)], axis=1
    ) / det[:, None, None]
    area = 0.5 * det
    a, b = P[:, [1, 2, 0]], P[:, [2, 0, 1]]  # (T, 3, 2) edge end points
    t_edge = b - a
    ell = xp.sqrt(t_edge[..., 0] * t_edge[..., 0] + t_edge[..., 1] * t_edge[..., 1])  # (T, 3)
    t_edge = t_edge / ell[..., None]
    nu_k = xp.stack([t_edge[..., 1], -t_edge[..., 0]], axis=2)  # outward unit normal (CCW triangles)
    # Edge gradient at each edge midpoint: least-squares quadratic through the edge's patch. Coordinates are
    # scaled by the edge length; a tiny ridge on the three quadratic coefficients keeps the fit defined where a
    # patch does not determine a quadratic (fewer than 6 points, or points on a conic: corners and criss-cross
    # grids); it never affects linear fields, so the gradient stays exact for linear and (up to O(ridge)) for
    # quadratic surfaces wherever the patch determines them. A clamped edge's patch holds only e's vertices
    # (well posed, weight zero). e's own vertices keep every fit well posed.
    valid = xp.where((point_slot >= 0) | (xp.arange(9)[None, None] < 3), 1.0, 0.0)  # (T, 3, 9)
    xi = (X[patch] - 0.5 * (a + b)[:, :, None]) / ell[..., None, None]  # (T, 3, 9, 2)
    x, y = xi[..., 0], xi[..., 1]
    V = xp.stack([xp.ones_like(x), x, y, x * x, x * y, y * y], axis=-1) * valid[..., None]  # (T, 3, 9, 6)
    # Each contraction over a small axis is a Python sum of broadcast products (9 or 6 terms, each one fused
    # elementwise operation over the elements): as einsums XLA:CPU ran them as 15,516 tiny batched matrix
    # products (h = 1 wall: 21 → 6.5 ms for the geometry, its jvp 72 → 29 ms); unrolled over every small axis
    # they compiled 3–4× slower (benchmarks/README.md §2b).
    n_points = V.shape[2]
    N = sum(V[:, :, p, :, None] * V[:, :, p, None, :] for p in range(n_points))  # (T, 3, 6, 6)
    N = N + stencil.ridge * xp.asarray(np.diag([0.0, 0.0, 0.0, 1.0, 1.0, 1.0]))[None, None]
    # rows 1-2 of N⁻¹Vᵀ (the gradient coefficients) as (N⁻¹ e₁,₂)ᵀ Vᵀ: N symmetric, 2 right-hand sides, not P
    rows = _spd_inverse_columns(xp, N, (1, 2))  # (T, 3, 6, 2)
    gw = sum(rows[:, :, c, :, None] * V[:, :, None, :, c] for c in range(6)) / ell[..., None, None]  # (T, 3, 2, 9)
    # A patch point carries its weight to one stencil slot, and distinct points to distinct slots
    # (`geometry_stencil`: a repeated point is invalid, a node's first slot carries it): a gather, no sum.
    hit = point_slot[..., None] == xp.arange(N_SLOTS)[None, None, None]  # (T, 3, 9, 12)
    point_of_slot = xp.where(xp.any(hit, axis=2), xp.argmax(hit, axis=2), n_points)  # (T, 3, 12); 9: none
    gw0 = xp.concatenate([gw, xp.zeros_like(gw[..., :1])], axis=-1)  # (T, 3, 2, 10)
    w_slot = xp.take_along_axis(gw0, xp.broadcast_to(point_of_slot[:, :, None, :], gw.shape[:3] + (N_SLOTS,)),
                                axis=-1)  # (T, 3, 2, 12)
    # Divergence form: B_αβ = (1/A) Σ_k ℓ_k ν_kβ r_,α(m_k) over interior edges; clamped edges add ν_kβ e_α.
    fac = (ell / area[:, None])[..., None] * nu_k  # (T, 3, 2) = ℓ ν_β / A
    curv = sum(interior[:, k, None, None, None] * w_slot[:, k, :, None, :] * fac[:, k, None, :, None]
               for k in range(3))  # (T, 2, 2, 12)
    edge_clamp = (1.0 - interior) * ell / area[:, None]
    clamp = sum(edge_clamp[:, k, None] * nu_k[:, k] for k in range(3))  # (T, 2)
    return area, dm_inv, curv, clamp, N[..., :3, :3]


def reference_geometry(stencil: GeometryStencil, nodes) -> ShellGeometry:
    """`ShellGeometry` of the mesh of `stencil` with its nodes at `nodes (N, 2)`: a pure jax function,
    differentiable in `nodes` (used for the wall's patch-radius morph, `rhjax.wall`). The same numbers as
    `build_geometry` (one implementation, `_geometry_values`); no validity checks (`build_geometry` has them)."""
    area, dm_inv, curv, clamp, _ = _geometry_values(jnp, stencil, jnp.asarray(nodes))
    return ShellGeometry(slots=stencil.slots, area=area, dm_inv=jnp.transpose(dm_inv, (1, 2, 0)),
                         curv=jnp.transpose(curv, (1, 2, 3, 0)), clamp=clamp.T)


def build_geometry(mesh, *, ridge: float = 1e-9, host: bool = False, check: bool = True) -> ShellGeometry:
    """Reference data of every element of `mesh`, computed on the host (numpy) with validity checks:
    triangles not inverted, no degenerate (collinear) bending edge patch; `check=False` skips the second
    (a condition number per patch). `host=True` returns numpy arrays (for code inside a host callback, which
    must not dispatch to JAX: a JAX call from a callback deadlocks the CPU runtime)."""
    X = np.asarray(mesh.nodes, float)
    if np.any(_edge_matrices(np, X[mesh.triangles])[1] <= 0):
        raise MeshError("inverted or degenerate triangle in shell geometry")
    stencil = geometry_stencil(mesh, ridge=ridge)
    area, dm_inv, curv, clamp, N3 = _geometry_values(np, stencil, X)
    interior = np.asarray(stencil.interior) > 0
    if check and np.any(np.linalg.cond(N3[interior]) > 1e8):
        raise MeshError("a bending edge patch is degenerate (its points are collinear)")
    asarray = np.asarray if host else jnp.asarray
    return ShellGeometry(
        slots=asarray(stencil.slots),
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
