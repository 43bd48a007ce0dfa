"""Global shell system: free dofs, parameters pytree, residual and CSR tangent as pure jittable functions.

- `ShellParams(E, nu, thickness, p, follower)`: the differentiable parameters (each a scalar or per-element
  `(T,)`) and the load path (a bool array: both paths are one program);
- `system = shell_system(mesh)`: the mesh's data as a pytree (`ShellSystem`): reference geometry, dof maps,
  CSR pattern, the shape of the membrane guess; built once per mesh object;
- `residual(system, u, params) -> (n_free,)`: `∇U(u) − f_p(u)` (follower) or `∇(U − p V)` (conservative);
- `residual_and_tangent(system, u, params) -> (r, data)`: with the tangent `∂r/∂u` as CSR data on
  `system.pattern` (symmetric values on the conservative path);
- `energy(system, u, params)`: strain energy U, and `potential` = U − p V (conservative path only);
- `positions(system, u)`, `external_force_norm(system, params)`.

`u` is the displacement of the free dofs (x, y, z of every unclamped node, node-major). Every function is
pure in `(system, u, params)`; jit them with `eqx.filter_jit` (the system's arrays are then arguments of
the compiled program, its pattern a static key).
"""

from __future__ import annotations

import functools
import logging

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import check_x64
from ..linalg.native import NativeTargets
from ..linalg.sparse import CSRPattern, build_pattern
from .energy import (ShellGeometry, ShellMaterial, build_geometry, element_energy, lame_plane_stress, slot_positions,
                     unit_normal)
from .loads import PressureLoad, pressure_forces, volume_energy

__all__ = [
    "ShellParams",
    "ShellSystem",
    "build_system",
    "energy",
    "external_force_norm",
    "membrane_bump",
    "positions",
    "potential",
    "residual",
    "residual_and_tangent",
    "shell_params",
    "shell_system",
]


def _float_array(v):
    return jnp.asarray(v, jnp.float64)


class ShellParams(eqx.Module):
    """Differentiable parameters: `E`, `nu`, `thickness`, `p` (MPa, µm), each scalar or `(T,)`, and the load
    path `follower` (a 0-d bool *array*, True: follower residual ∇U − f_p, unsymmetric tangent; False:
    conservative ∇(U − pV), symmetric tangent).

    Every field is an array leaf, so neither a value nor the load path is part of a compiled program's key:
    with `as_fields` (per-element E and p) all wall scenes on one mesh run the same program.
    """

    E: jax.Array = eqx.field(converter=_float_array)
    nu: jax.Array = eqx.field(converter=_float_array)
    thickness: jax.Array = eqx.field(converter=_float_array)
    p: jax.Array = eqx.field(converter=_float_array)
    follower: jax.Array = eqx.field(converter=lambda v: jnp.asarray(v, bool), default=True)

    @property
    def material(self) -> ShellMaterial:
        return ShellMaterial(self.E, self.nu, self.thickness)

    def as_fields(self, n_triangles: int) -> "ShellParams":
        """The same parameters with `E` and `p` per element `(T,)` (scalars broadcast): the canonical shapes
        of the compiled wall programs (a uniform wall is a uniform field, not another program)."""
        E = self.material.as_fields(n_triangles).E
        return eqx.tree_at(lambda q: (q.E, q.p), self, (E, jnp.broadcast_to(self.p, (n_triangles,))))


def shell_params(material: ShellMaterial, load: PressureLoad) -> ShellParams:
    return ShellParams(material.E, material.nu, material.thickness, load.p, load.follower)


class ShellSystem(eqx.Module):
    """The data of one wall mesh as a pytree; build with `shell_system(mesh)`.

    **Dynamic** (float leaves, differentiable): `geom` (`ShellGeometry`), `x_ref (N, 3)` reference positions,
    `bump (n_free,)`/`bump_radius`: the membrane guess's shape (`membrane_bump`).
    **Index maps** (int leaves: arguments of compiled programs, not constants): `free (n_free,)` flat
    indices into the `(3N,)` positions, `res_map (3S·T,)` free dof of each element residual entry (SoA
    order, `n_free` if clamped), `csr_offsets (S, S, 3, T)` the CSR place of the tangent entry (row dof
    `3I + a`, column dof `3J`) for the nodes I, J of the stencil slots (r, c) of each element, −1 where
    either is clamped (a node's three column dofs are adjacent in its CSR rows; `scatter_tangent`).
    **Static:** `pattern` (`CSRPattern`, hashed by content).
    """

    geom: ShellGeometry
    x_ref: jax.Array
    bump: jax.Array
    bump_radius: jax.Array
    free: jax.Array
    res_map: jax.Array
    csr_offsets: jax.Array
    pattern: CSRPattern = eqx.field(static=True)

    @property
    def n_free(self) -> int:
        return int(self.free.shape[0])

    @property
    def n_triangles(self) -> int:
        return int(self.geom.area.shape[0])

    @property
    def triangles(self) -> jax.Array:
        return self.geom.slots[:, :3]  # slots 0-2 are the element's own vertices

    def centroids(self) -> jax.Array:
        """Reference centroids `(T, 2)`."""
        return jnp.mean(self.x_ref[self.triangles][:, :, :2], axis=1)


def membrane_bump(mesh) -> tuple[np.ndarray, float]:
    """Shape of a clamped membrane bulge: the P1 Poisson solution −Δφ = 1, φ = 0 on the clamp.

    Returns `(phi / max phi (N,), a_eq)` with `a_eq = 2 sqrt(max φ)` the radius of the disc of equal
    peak (for a disc of radius a, max φ = a²/4). Used to start Newton near the pressurised membrane.
    """
    X, tri = mesh.nodes, mesh.triangles
    p = X[tri]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    area = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    # P1 Laplacian (cotangent form via gradients of barycentric functions).
    g = np.stack([p[:, 2] - p[:, 1], p[:, 0] - p[:, 2], p[:, 1] - p[:, 0]], axis=1)  # edge opposite each vertex
    ke = np.einsum("tid,tjd->tij", g, g) / (4 * area)[:, None, None]
    n = mesh.n_nodes
    L = sp.csr_matrix((ke.ravel(), (np.repeat(tri, 3, axis=1).ravel(), np.tile(tri, (1, 3)).ravel())), shape=(n, n))
    m = np.zeros(n)
    np.add.at(m, tri.ravel(), np.repeat(area / 3, 3))
    fr = ~mesh.fixed
    phi = np.zeros(n)
    phi[fr] = spla.spsolve(L[fr][:, fr].tocsc(), m[fr])
    return phi / phi.max(), 2.0 * np.sqrt(max(phi.max(), 1e-30))


def build_system(mesh) -> ShellSystem:
    """Geometry, dof maps, the fixed CSR tangent pattern and the membrane-guess shape of `mesh` (host, once)."""
    geom = build_geometry(mesh)
    n = mesh.n_nodes
    x_ref = np.concatenate([mesh.nodes, np.zeros((n, 1))], axis=1)
    dof = -np.ones((n, 3), np.int64)
    freen = ~mesh.fixed
    dof[freen] = np.arange(3 * int(freen.sum())).reshape(-1, 3)
    free = np.flatnonzero(np.repeat(freen, 3))
    slots = np.asarray(geom.slots)
    nd = 3 * slots.shape[1]
    slot_dofs = dof[slots].reshape(slots.shape[0], nd)  # (T, 3·S) free dof of each stencil entry, -1 if clamped
    nf = free.shape[0]
    # SoA residual (3S, T) → free dofs.
    rd = slot_dofs.T
    res_map = np.where(rd >= 0, rd, nf).ravel()
    node = np.where(freen, np.cumsum(freen) - 1, -1)  # free node index (free dofs are node-major)
    pattern, csr_offsets = _tangent_pattern(node[slots].T, int(freen.sum()))
    shape, a_eq = membrane_bump(mesh)
    bump = np.zeros((n, 3))
    bump[:, 2] = shape
    i32 = lambda a: jnp.asarray(a, jnp.int32)  # noqa: E731
    return ShellSystem(geom=geom, x_ref=jnp.asarray(x_ref), bump=jnp.asarray(bump.ravel()[free]),
                       bump_radius=jnp.asarray(a_eq), free=i32(free), res_map=i32(res_map),
                       csr_offsets=i32(csr_offsets), pattern=pattern)


def _tangent_pattern(slot_node, n_nodes: int):
    """CSR pattern of the tangent and the place of every element block in it, from the free node of each stencil
    slot `slot_node (S, T)` (−1: clamped): every slot pair (r, c) of an element couples its two nodes by a dense
    3×3 block. Returns `(pattern, offsets (S, S, 3, T))`, `offsets[r, c, a, e]` the CSR place of the entry (row
    dof `3I + a`, column dof `3J`), −1 where either node is clamped; the entry of column dof `3J + b` is `b` further
    (every node pair carries a full block, so a node's three column dofs are adjacent in each CSR row)."""
    S, T = slot_node.shape
    I = np.broadcast_to(slot_node[:, None, :], (S, S, T))
    J = np.broadcast_to(slot_node[None, :, :], (S, S, T))
    ok = (I >= 0) & (J >= 0)
    keys, pair = np.unique(I[ok] * n_nodes + J[ok], return_inverse=True)
    a = np.arange(3)
    dof_r = (keys // n_nodes)[:, None, None] * 3 + a[None, :, None]  # [node pair, row comp, col comp]
    dof_c = (keys % n_nodes)[:, None, None] * 3 + a[None, None, :]
    shape = (keys.shape[0], 3, 3)
    pattern = build_pattern(np.broadcast_to(dof_r, shape), np.broadcast_to(dof_c, shape), n_nodes * 3)
    place = pattern.entry_map.reshape(shape)
    if not np.array_equal(place, place[:, :, :1] + a[None, None, :]):  # adjacency: what the scatter relies on
        raise AssertionError("tangent pattern: a node's column dofs are not adjacent in its CSR rows")
    offsets = np.full((S, S, T, 3), -1, np.int64)
    offsets[ok] = place[pair, :, 0]  # (row comp a) -> the place of (3I + a, 3J)
    offsets = np.ascontiguousarray(np.moveaxis(offsets, 3, 2))  # (S, S, 3, T): the element axis innermost
    return pattern, offsets


# The host build costs a geometry (edge-patch least-squares fits) and `np.unique` over 36²·T tangent keys
# (~1 s at h = 1); a scene or a test solves one mesh several times. Keyed on the mesh *object* (`TriMesh`
# hashes by identity and is immutable by convention), bounded, and holding the mesh so an id is never reused.
@functools.lru_cache(maxsize=16)
def shell_system(mesh) -> ShellSystem:
    """The `ShellSystem` of `mesh`, built once per mesh object (`build_system`)."""
    return build_system(mesh)


def positions(system: ShellSystem, u) -> jnp.ndarray:
    """Deformed node positions `(N, 3)` from free-dof displacements `u`."""
    x = system.x_ref.ravel().at[system.free].add(u)
    return x.reshape(-1, 3)


def _stencil(system: ShellSystem, u):
    x = positions(system, u)
    Xe = x[system.geom.slots]  # (T, S, 3)
    return Xe.reshape(Xe.shape[0], -1).T  # (3·S, T)


def _element_residual_fn(system: ShellSystem, params: ShellParams):
    geom = system.geom
    mat = params.material

    def r(X):
        g = jax.grad(lambda Y: jnp.sum(element_energy(Y, geom, mat)))(X)
        q = slot_positions(X, geom)
        f = pressure_forces(q[0], q[1], q[2], params.p, params.follower)
        return g - jnp.concatenate([f, jnp.zeros((X.shape[0] - f.shape[0], f.shape[1]), f.dtype)])

    return r


def _scatter_residual(system: ShellSystem, re):
    out = jax.ops.segment_sum(re.ravel(), system.res_map, num_segments=system.n_free + 1)
    return out[: system.n_free]


def residual(system: ShellSystem, u, params: ShellParams) -> jnp.ndarray:
    """Equilibrium residual `(n_free,)` (internal minus external force on the free dofs)."""
    return _scatter_residual(system, _element_residual_fn(system, params)(_stencil(system, u)))


#: Stencil dofs of the element's own vertices (slots 0-2): the only ones the membrane, the pressure load and
#: the normal of the bending element depend on.
OWN_DOFS = 9


def _bending_far_coefficients(X, geom, material):
    """The far-far tangent block `∂²U/∂X_a∂X_b` for the slots s, s' ≥ 3, as `M (S−3, S−3, T)` and the unit
    normal `n (3, T)`: the block of slots (s, s') is `M[s, s'] n nᵀ` (closed form, no autodiff).

    Only the bending energy depends on those dofs, through `b_k = Σ_s w_ks q_s·n + (clamp terms in n)` — linear
    in them (the normal n is the own triangle's) — and W is quadratic in b, so the block is exactly its
    Gauss-Newton part: `M = A t³/12 · (w_s D w_s')`, with `D = ∂²W/∂b²` (b = (b11, b12, b22)).
    """
    q = slot_positions(X, geom)
    n = unit_normal(q[0], q[1], q[2])
    c = geom.curv[:, :, 3:]  # (2, 2, S−3, T)
    w = jnp.stack([c[0, 0], 0.5 * (c[0, 1] + c[1, 0]), c[1, 1]])  # (3, S−3, T): ∂b_k/∂q_s = w_ks n
    lam, mu = lame_plane_stress(material.E, material.nu)
    lam, mu = jnp.broadcast_to(lam, n.shape[1:])[None], jnp.broadcast_to(mu, n.shape[1:])[None]  # (1, T)
    # D w: D = [[λ+2μ, 0, λ], [0, 4μ, 0], [λ, 0, λ+2μ]]
    Dw = jnp.stack([(lam + 2 * mu) * w[0] + lam * w[2], 4 * mu * w[1], lam * w[0] + (lam + 2 * mu) * w[2]])
    t = material.thickness
    scale = jnp.broadcast_to(geom.area * t * t * t / 12.0, n.shape[1:])
    return jnp.einsum("kst,kut->sut", w, Dw) * scale[None, None], n


def _tangent_blocks(system: ShellSystem, u, params: ShellParams):
    X = _stencil(system, u)
    r = _element_residual_fn(system, params)
    far = X[OWN_DOFS:]
    # linearised in the own dofs only, so no tangent flows through the 27 far positions (known zero)
    re, lin = jax.linearize(lambda own: r(jnp.concatenate([own, far])), X[:OWN_DOFS])
    nt = X.shape[1]
    basis = jnp.broadcast_to(jnp.eye(OWN_DOFS, dtype=X.dtype)[:, :, None], (OWN_DOFS, OWN_DOFS, nt))
    # `lax.map`, not `vmap`: as a loop body the jvp cannot be fused into the block transposes and the
    # scatter that consume it, which XLA otherwise does in a layout that makes the jvp ~2× dearer.
    k_own = jax.lax.map(lin, basis)  # (9, 3S, T)
    return (re, k_own) + _bending_far_coefficients(X, system.geom, params.material)


def element_tangents(system: ShellSystem, u, params: ShellParams):
    """Element residuals `(3S, T)` and tangents `K[k, i, e] = ∂r_i/∂X_k` `(3S, 3S, T)` (SoA; S slots).

    Autodiff where the physics is nonlinear, closed form where it is not: only the 9 own-vertex dofs carry
    the membrane, the (follower) pressure and the normal, so 9 `jvp`s of the element residual give every
    column `K[k<9]` exactly, on both load paths. The rows `i<9` of the far columns are their transposes (the
    far dofs see only the strain energy, whose Hessian is symmetric, and the load has no far rows), and the
    far-far block is `_bending_far_coefficients`: a quarter of the 3S jvps of a dense autodiff tangent, equal
    to it to round-off (tests/test_shell_energy.py). `residual_and_tangent` adds these blocks into the CSR values
    (`scatter_tangent`) without forming this dense array.
    """
    re, k_own, M, n = _tangent_blocks(system, u, params)
    ns = M.shape[0]
    far = (M[:, None, :, None, :] * n[None, :, None, None, :] * n[None, None, None, :, :]).reshape(3 * ns, 3 * ns, -1)
    k_far = jnp.concatenate([jnp.swapaxes(k_own[:, OWN_DOFS:], 0, 1), far], axis=1)  # (3S−9, 3S, T)
    return re, jnp.concatenate([k_own, k_far], axis=0)


def residual_and_tangent(system: ShellSystem, u, params: ShellParams):
    """Residual `(n_free,)` and tangent CSR data `(nnz,)` on `system.pattern`."""
    re, k_own, M, n = _tangent_blocks(system, u, params)
    return _scatter_residual(system, re), scatter_tangent(system, k_own, M, n)


# ------------------------------------------------------------------------------- the tangent's scatter

# XLA:CPU runs the scatter of the element blocks as a serial loop over ~3.8 M entries after transposing them into
# block order: 46 ms of an 83 ms tangent at h = 1 (the 9 jvps took 37 ms). The native kernel reads the blocks
# where the jvps leave them and adds each entry at its CSR place: 5 ms (benchmarks/README.md §2b).
_SCATTER = "rhjax_shell_tangent_scatter"
_log = logging.getLogger(__name__)


def scatter_tangent(system: ShellSystem, k_own, M, n):
    """CSR values `(nnz,)` of the tangent from the element blocks of `_tangent_blocks`: the own-vertex columns
    `k_own (9, 3S, T)` (their far rows also transposed: the own rows of the far columns) and the far-far blocks
    `M[s, s'] n nᵀ` (`M (S−3, S−3, T)` read on and above its diagonal, `n (3, T)`), each entry added at its place
    `system.csr_offsets`. On a CPU a native custom call (`rhjax.shell._tangent_kernel`: every run the same sums
    to the bit), elsewhere (or without numba) one XLA scatter of the same entries (equal to round-off; on a GPU
    its atomic adds may order them differently from run to run). Vmappable (the native call member by member);
    not differentiable (nothing differentiates a tangent: the adjoint uses it as a matrix)."""
    check_x64("scatter_tangent")  # the kernel reads float64 buffers
    nnz = system.pattern.nnz
    offsets = system.csr_offsets
    S, T = offsets.shape[0], offsets.shape[3]
    if k_own.shape != (OWN_DOFS, 3 * S, T) or M.shape != (S - 3, S - 3, T) or n.shape != (3, T):
        raise ValueError(f"scatter_tangent: blocks of shapes {k_own.shape}, {M.shape}, {n.shape} do not fit a "
                         f"stencil of {S} slots on {T} elements")
    if not _TARGETS.available():
        return _scatter_tangent_xla(k_own, M, n, offsets, nnz)

    def native(k_own, M, n, offsets):
        dims = jnp.asarray(np.array([T, S, nnz, 1], np.int32))
        out = jax.ffi.ffi_call(_SCATTER, jax.ShapeDtypeStruct((1, nnz), jnp.float64), custom_call_api_version=3,
                               legacy_backend_config="", has_side_effect=False, vmap_method="sequential")
        return out(k_own.astype(jnp.float64), M.astype(jnp.float64), n.astype(jnp.float64),
                   offsets.astype(jnp.int32), dims)[0]

    return jax.lax.platform_dependent(k_own, M, n, offsets, cpu=native,
                                      default=lambda *a: _scatter_tangent_xla(*a, nnz))


def _tangent_entries(xp, k_own, M, n, offsets, nnz):
    """`(values, places)`: every entry `scatter_tangent` adds and its CSR place (`nnz`, a dump place, for the
    clamped ones), in the array namespace `xp` (jax.numpy for the XLA scatter, numpy for the kernel's self-test)."""
    S = offsets.shape[0]
    i, k = np.arange(3 * S), np.arange(OWN_DOFS)
    r, a, c, b = i // 3, i % 3, k // 3, k % 3

    def at(place, shift):
        return xp.where(place >= 0, place + shift, nnz)

    own = at(offsets[r[None, :], c[:, None], a[None, :]], b[:, None, None])  # (9, 3S, T): (row (r, a), col (c, b))
    far_rows = slice(OWN_DOFS, None)
    own_t = at(offsets[c[:, None], r[None, far_rows], b[:, None]], a[None, far_rows, None])  # (9, 3S − 9, T)
    s = np.arange(3, S)
    lo, hi = np.minimum(s[:, None], s[None, :]) - 3, np.maximum(s[:, None], s[None, :]) - 3
    coef = M[lo, hi][:, :, None, None, :] * n[None, None, :, None, :] * n[None, None, None, :, :]  # (S−3, S−3, 3, 3, T)
    far = at(offsets[3:, 3:][:, :, :, None, :], np.arange(3)[None, None, None, :, None])
    values = xp.concatenate([k_own.ravel(), k_own[:, far_rows].ravel(), coef.ravel()])
    places = xp.concatenate([own.ravel(), own_t.ravel(), far.ravel()])
    return values, places


def _scatter_tangent_xla(k_own, M, n, offsets, nnz):
    """`scatter_tangent` as XLA operations: the same entries, one `segment_sum`."""
    values, places = _tangent_entries(jnp, k_own, M, n, offsets, nnz)
    return jax.ops.segment_sum(values, places, num_segments=nnz + 1)[:nnz]


def _load_kernel() -> dict:
    from . import _tangent_kernel  # noqa: PLC0415  (numba: imported and loaded only here)

    return {_SCATTER: _tangent_kernel.tangent_scatter}


def _self_test():
    """The native scatter of random blocks on a small stencil (a node repeated, one clamped) against the same
    entries added by numpy."""
    rng = np.random.default_rng(0)
    slot_node = rng.integers(0, 5, (12, 3))
    slot_node[4, 1], slot_node[0, 2] = -1, slot_node[1, 2]
    pattern, offsets = _tangent_pattern(slot_node, 5)
    blocks = (rng.standard_normal((9, 36, 3)), rng.standard_normal((9, 9, 3)), rng.standard_normal((3, 3)),
              offsets.astype(np.int32))
    dims = np.array([3, 12, pattern.nnz, 1], np.int32)

    @jax.jit
    def run(k_own, M, n, offsets):
        return jax.ffi.ffi_call(_SCATTER, jax.ShapeDtypeStruct((1, pattern.nnz), jnp.float64),
                                custom_call_api_version=3, legacy_backend_config="")(k_own, M, n, offsets, dims)[0]

    got = np.asarray(run(*(jnp.asarray(b) for b in blocks)))  # eagerly, on the CPU (`NativeTargets`)
    values, places = _tangent_entries(np, *blocks, pattern.nnz)
    want = np.zeros(pattern.nnz + 1)
    np.add.at(want, places, values)
    want = want[:-1]
    if not np.allclose(got, want, rtol=1e-13, atol=1e-13):
        raise RuntimeError(f"native tangent scatter self-test: differs from numpy's sums by {np.abs(got - want).max()}")


_TARGETS = NativeTargets("native tangent scatter", "tangents are scattered by XLA", _load_kernel, _self_test, _log)


def external_force_norm(system: ShellSystem, params: ShellParams) -> jnp.ndarray:
    """‖f_ext‖₂ on the free dofs at the reference: `p_e A_e / 3` along z on each vertex (both load paths:
    the conservative `∇(pV)` of the flat reference is the same force)."""
    fe = jnp.broadcast_to(params.p * system.geom.area / 3.0, (system.n_triangles,))
    nd = system.res_map.shape[0] // system.n_triangles
    zrows = jnp.zeros((nd, system.n_triangles), fe.dtype).at[jnp.array([2, 5, 8])].set(
        jnp.broadcast_to(fe, (3, system.n_triangles)))  # z rows of slots 0-2
    f = _scatter_residual(system, zrows)
    return jnp.sqrt(jnp.sum(f * f))


def energy(system: ShellSystem, u, params: ShellParams) -> jnp.ndarray:
    """Strain energy U (µN·µm) of the wall."""
    return jnp.sum(element_energy(_stencil(system, u), system.geom, params.material))


def potential(system: ShellSystem, u, params: ShellParams) -> jnp.ndarray:
    """Total potential U − p·V (meaningful for a uniform p; V measured above the base plane z = 0)."""
    X = _stencil(system, u)
    q = slot_positions(X, system.geom)
    return jnp.sum(element_energy(X, system.geom, params.material) + volume_energy(q[0], q[1], q[2], params.p))
