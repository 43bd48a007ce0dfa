"""Finite-volume diffusion operator on a compartment mesh (design.md §1).

`(ΔC)_i = (1/a_i) Σ_j (ℓ_ij/d_ij)(C_j − C_i)`: a_i the compartment area, ℓ_ij the shared wall
length, d_ij the centroid distance. Walls on the cell outline carry no flux (no-flux / Neumann
boundary). The operator is `-M⁻¹K` with `M = diag(a)` and `K` the weighted graph Laplacian, so it
annihilates constants, is symmetric in the area-weighted inner product `⟨u, v⟩ = Σ a_i u_i v_i` and
negative semi-definite.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from ..mesh.cell import CellMesh


class Laplacian(eqx.Module):
    """Static finite-volume Laplacian of a `CellMesh` as an edge list.

    Build with `laplacian(mesh)`. Connectivity is fixed at construction; `apply` is a pure
    function of the field, so it can be jitted, vmapped and differentiated.
    """

    i: jax.Array
    j: jax.Array
    weight: jax.Array  # ℓ_ij / d_ij per edge
    area: jax.Array
    n: int = eqx.field(static=True)

    def apply(self, u: jax.Array) -> jax.Array:
        """`(ΔC)` for a field `u` of shape `(N,)`, or `(N, B)` for B fields at once (batch last: each wall's
        gather and scatter then moves a contiguous B-vector, where a `vmap` (batch first) moves B strided
        values). A sorted segment sum over the directed walls was tried and is slower (benchmarks/README.md §1c)."""
        trail = (1,) * (u.ndim - 1)
        flux = self.weight.reshape(-1, *trail) * (u[self.j] - u[self.i])  # flux from j into i across each wall
        net = jax.ops.segment_sum(flux, self.i, self.n) - jax.ops.segment_sum(flux, self.j, self.n)
        return net / self.area.reshape(-1, *trail)

    def __call__(self, u: jax.Array) -> jax.Array:
        return self.apply(u)

    def stiffness_scipy(self) -> scipy.sparse.csr_matrix:
        """The symmetric positive semi-definite graph Laplacian `K` (so `Δ = -diag(a)⁻¹ K`)."""
        i, j, w = (np.asarray(x) for x in (self.i, self.j, self.weight))
        off = scipy.sparse.coo_matrix((np.concatenate([-w, -w]), (np.concatenate([i, j]), np.concatenate([j, i]))),
                                      shape=(self.n, self.n)).tocsr()
        return (off - scipy.sparse.diags(np.asarray(off.sum(axis=1)).ravel())).tocsr()

    def to_scipy(self) -> scipy.sparse.csr_matrix:
        """The operator as a scipy CSR matrix `L` with `L @ u == apply(u)`."""
        return scipy.sparse.diags(1.0 / np.asarray(self.area)) @ (-self.stiffness_scipy())

    def to_dense(self) -> jax.Array:
        """The operator as a dense `(N, N)` array (for small meshes and direct solves).

        Built with jax scatters, not scipy, so it also works when the mesh arrays are traced (a mesh held by an
        `eqx.Module` passed through `eqx.filter_jit`); equal to `to_scipy().toarray()`.
        """
        w = self.weight
        K = jnp.zeros((self.n, self.n), dtype=w.dtype)
        K = K.at[self.i, self.j].add(-w).at[self.j, self.i].add(-w)
        K = K - jnp.diag(jnp.sum(K, axis=1))
        return -K / self.area[:, None]

    def lambda_max(self) -> float:
        """Largest eigenvalue magnitude of `-Δ` (real, since `Δ` is similar to a symmetric matrix).

        Used for the explicit stability limit: RK4 on `du/dt = D Δu` needs `dt·D·λ_max ≲ 2.785`.
        """
        s = np.sqrt(1.0 / np.asarray(self.area))
        sym = scipy.sparse.diags(s) @ self.stiffness_scipy() @ scipy.sparse.diags(s)
        if self.n <= 2000:
            return float(np.linalg.eigvalsh(sym.toarray())[-1])
        return float(scipy.sparse.linalg.eigsh(sym, k=1, which="LA", return_eigenvectors=False)[0])


def row_scaled(D, L):
    """The matrix of `u ↦ D · (L u)` (what `D * lap.apply(u)` computes) for a rate `D` that is a scalar or one
    value per compartment `(N,)`: row i scaled by D_i. (`D * L` would scale the *columns* of a per-compartment
    field, another operator: a 68 % different auxin equilibrium on a 24-compartment cell, found by probing.)"""
    D = jnp.asarray(D)
    return D[:, None] * L if D.ndim == 1 else D * L


def at_rows(D, rows):
    """`D` at the compartments `rows` (a per-compartment `(N,)` rate), or `D` itself when it is one number."""
    D = jnp.asarray(D)
    return D[rows] if D.ndim == 1 else D


def laplacian(mesh: CellMesh) -> Laplacian:
    """Build the finite-volume Laplacian of `mesh` (see the module docstring)."""
    return Laplacian(
        i=jnp.asarray(mesh.edges[:, 0]),
        j=jnp.asarray(mesh.edges[:, 1]),
        weight=jnp.asarray(mesh.edge_length / mesh.edge_distance),
        area=jnp.asarray(mesh.area),
        n=mesh.n,
    )
