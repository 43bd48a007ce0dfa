"""Global shell system: free dofs, parameters pytree, residual and CSR tangent as pure jittable functions.

For implicit differentiation (issue 4) the pieces are:

- `ShellParams(E, nu, thickness, p)`: the differentiable parameters (each a scalar or per-element `(T,)`);
- `system = build_system(mesh, follower=...)`: static data (geometry, dof maps, CSR pattern);
- `residual(system, u, params) -> (n_free,)`: `∇U(u) − f_p(u)` (follower) or `∇(U − p V)` (conservative);
- `residual_and_tangent(system, u, params) -> (r, data)`: with the tangent `∂r/∂u` as CSR data on
  `system.pattern` (symmetric values on the conservative path);
- `energy(system, u, params)`: strain energy U, and `potential` = U − p V (conservative path only);
- `rhjax.linalg.sparse.sparse_solve(system.pattern, data, b)`: differentiable sparse solve.

`u` is the displacement of the free dofs (x, y, z of every unclamped node, node-major). All functions are
pure in `(u, params)`; `system` is closed over (use `functools.partial` + `jax.jit`, or the jitted
`ShellFunctions` bundle from `shell_functions`).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..linalg.sparse import CSRPattern, assemble, build_pattern
from .energy import ShellGeometry, ShellMaterial, build_geometry, element_energy, slot_positions
from .loads import PressureLoad, follower_forces, volume_energy

__all__ = [
    "ShellFunctions",
    "ShellParams",
    "ShellSystem",
    "build_system",
    "energy",
    "positions",
    "potential",
    "residual",
    "residual_and_tangent",
    "shell_functions",
    "shell_params",
]


class ShellParams(eqx.Module):
    """Differentiable parameters: `E`, `nu`, `thickness`, `p` (MPa, µm), each scalar or `(T,)`."""

    E: jnp.ndarray
    nu: jnp.ndarray
    thickness: jnp.ndarray
    p: jnp.ndarray

    @property
    def material(self) -> ShellMaterial:
        return ShellMaterial(self.E, self.nu, self.thickness)


def shell_params(material: ShellMaterial, load: PressureLoad) -> ShellParams:
    return ShellParams(material.E, material.nu, material.thickness, load.p)


@dataclasses.dataclass(frozen=True, eq=False)
class ShellSystem:
    """Static data of one mesh and load path (host numpy + device arrays), built once by `build_system`."""

    mesh: object
    geom: ShellGeometry
    follower: bool
    x_ref: np.ndarray  # (N, 3)
    free: np.ndarray  # (n_free,) flat indices into the (3N,) position vector
    slot_dofs: np.ndarray  # (T, 3S) free-dof index of each stencil entry, -1 if clamped
    res_map: np.ndarray  # (3S*T,) free dof of each element residual entry (SoA order), n_free if clamped
    pattern: CSRPattern

    @property
    def n_free(self) -> int:
        return int(self.free.shape[0])


def build_system(mesh, *, follower: bool) -> ShellSystem:
    """Geometry, dof maps and the fixed CSR tangent pattern of `mesh` (host side, once)."""
    geom = build_geometry(mesh)
    n = mesh.n_nodes
    x_ref = np.concatenate([mesh.nodes, np.zeros((n, 1))], axis=1)
    dof = -np.ones((n, 3), np.int64)
    freen = ~mesh.fixed
    dof[freen] = np.arange(3 * int(freen.sum())).reshape(-1, 3)
    free = np.flatnonzero(np.repeat(freen, 3))
    slots = np.asarray(geom.slots)
    nd = 3 * slots.shape[1]
    slot_dofs = dof[slots].reshape(slots.shape[0], nd)  # (T, 3·S)
    nf = free.shape[0]
    # SoA residual (3S, T) → free dofs.
    rd = slot_dofs.T
    res_map = np.where(rd >= 0, rd, nf).ravel()
    # Tangent entries come out as K[k, i, e] = ∂r_i/∂X_k (k = tangent direction): row i, col k.
    rows = np.broadcast_to(rd[None, :, :], (nd, nd, rd.shape[1]))
    cols = np.broadcast_to(rd[:, None, :], (nd, nd, rd.shape[1]))
    pattern = build_pattern(rows, cols, nf)
    return ShellSystem(mesh, geom, bool(follower), x_ref, free, slot_dofs, res_map, pattern)


def positions(system: ShellSystem, u) -> jnp.ndarray:
    """Deformed node positions `(N, 3)` from free-dof displacements `u`."""
    x = jnp.asarray(system.x_ref).ravel().at[jnp.asarray(system.free)].add(u)
    return x.reshape(-1, 3)


def _stencil(system: ShellSystem, u):
    x = positions(system, u)
    Xe = x[system.geom.slots]  # (T, S, 3)
    return Xe.reshape(Xe.shape[0], -1).T  # (3·S, T)


def _element_residual_fn(system: ShellSystem, params: ShellParams):
    geom = system.geom
    mat = params.material

    if system.follower:

        def r(X):
            g = jax.grad(lambda Y: jnp.sum(element_energy(Y, geom, mat)))(X)
            q = slot_positions(X, geom)
            f = follower_forces(q[0], q[1], q[2], params.p)
            return g - jnp.concatenate([f, f, f, jnp.zeros((X.shape[0] - 9, f.shape[1]), f.dtype)])

    else:

        def pi(Y):
            q = slot_positions(Y, geom)
            return jnp.sum(element_energy(Y, geom, mat) + volume_energy(q[0], q[1], q[2], params.p))

        r = jax.grad(pi)
    return r


def _scatter_residual(system: ShellSystem, re):
    out = jax.ops.segment_sum(re.ravel(), jnp.asarray(system.res_map), num_segments=system.n_free + 1)
    return out[: system.n_free]


def residual(system: ShellSystem, u, params: ShellParams) -> jnp.ndarray:
    """Equilibrium residual `(n_free,)` (internal minus external force on the free dofs)."""
    return _scatter_residual(system, _element_residual_fn(system, params)(_stencil(system, u)))


def element_tangents(system: ShellSystem, u, params: ShellParams):
    """Element residuals `(3S, T)` and tangents `K[k, i, e] = ∂r_i/∂X_k` `(3S, 3S, T)` (SoA jvps; S slots)."""
    X = _stencil(system, u)
    re, lin = jax.linearize(_element_residual_fn(system, params), X)
    nd = X.shape[0]
    basis = jnp.broadcast_to(jnp.eye(nd, dtype=X.dtype)[:, :, None], (nd, nd, X.shape[1]))
    return re, jax.vmap(lin)(basis)


def residual_and_tangent(system: ShellSystem, u, params: ShellParams):
    """Residual `(n_free,)` and tangent CSR data `(nnz,)` on `system.pattern`."""
    re, K = element_tangents(system, u, params)
    return _scatter_residual(system, re), assemble(K.ravel(), system.pattern)


def energy(system: ShellSystem, u, params: ShellParams) -> jnp.ndarray:
    """Strain energy U (µN·µm) of the wall."""
    return jnp.sum(element_energy(_stencil(system, u), system.geom, params.material))


def potential(system: ShellSystem, u, params: ShellParams) -> jnp.ndarray:
    """Total potential U − p·V (meaningful for a uniform p; V measured above the base plane z = 0)."""
    X = _stencil(system, u)
    q = slot_positions(X, system.geom)
    return jnp.sum(element_energy(X, system.geom, params.material) + volume_energy(q[0], q[1], q[2], params.p))


class ShellFunctions(eqx.Module):
    """Jitted `residual`, `residual_and_tangent`, `energy` closed over one static `ShellSystem`."""

    system: ShellSystem = eqx.field(static=True)

    @eqx.filter_jit
    def residual(self, u, params):
        return residual(self.system, u, params)

    @eqx.filter_jit
    def residual_and_tangent(self, u, params):
        return residual_and_tangent(self.system, u, params)

    @eqx.filter_jit
    def energy(self, u, params):
        return energy(self.system, u, params)

    @eqx.filter_jit
    def potential(self, u, params):
        return potential(self.system, u, params)


def shell_functions(system: ShellSystem) -> ShellFunctions:
    return ShellFunctions(system)
