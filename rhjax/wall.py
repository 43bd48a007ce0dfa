"""Differentiable shell equilibrium: a jittable Newton solve with implicit (adjoint) gradients.

**What is differentiated.** The wall of `rhjax.mesh.wall.patch_mesh` (clamped square, resolved patch circle)
as a pure function of seven scalars, the `WallParams` pytree:

- `E_ratio`: patch modulus / background modulus; `E`: background modulus (MPa);
- `P_ratio`: patch *turgor* / background turgor (`ratio_of="turgor"`, the paper's "0.2 → 0.4 MPa" is 2) or
  patch *load* / background load (`ratio_of="load"`); `turgor`: background turgor (MPa); the load is turgor
  minus 1 atm (`atmospheric_offset=True`, paper §2.3), as in `rhjax.shell.pressure_load`;
- `nu`: Poisson ratio; `thickness` (µm); `radius`: patch radius R (µm).

Per element: `E_e = E (1 + (E_ratio − 1) χ_e)`, `p_e = p_bg + (p_patch − p_bg) χ_e`, with `χ_e = mesh.region`
(exact 0/1: the circle is a mesh edge set). The load always takes the follower path (residual
`∇U − f_p`, unsymmetric tangent), also at `P_ratio = 1`, so that the derivative in `P_ratio` exists there.

**Patch radius by mesh-node scaling.** The mesh is built for one radius R₀; a radius R is obtained by moving
the reference nodes radially, `X ↦ X · g(|X|)` with `g = s = R/R₀` for `|X| ≤ 1.5 R₀` (patch and alignment
annulus scale exactly, so the material jump stays on mesh edges and the annulus stays `R ≤ r ≤ 1.5 R`),
blended to the identity by the C¹ step `3t² − 2t³` over `1.5 R₀ ≤ |X| ≤ r_b` (`r_b` = 0.9 × the distance to the
nearest clamped node) and the identity beyond (the outline is not moved). The reference geometry
(`rhjax.shell.build_geometry`, host code) is recomputed from the moved nodes through a callback whose
derivative in R is a host central difference (`_GeometryOfScale`, accurate to ~1e-10), so `∂/∂R` is the
derivative of the discrete model with the sharp jump. Valid while the map stays monotone, about `0.5 R₀ ≤ R ≤ 1.35 R₀`
(checked for concrete values: `ParameterError` otherwise).

**Forward.** `shell_equilibrium(model, theta, u0)` runs damped Newton in a `lax.while_loop`: tangent by
`rhjax.shell.residual_and_tangent` (element jvps), step by a SuperLU `pure_callback`, backtracking on ‖r‖₂
(Armijo 1e-4, halving down to `min_step`). Converged when `‖r‖₂ ≤ rtol ‖f_ext‖₂ + atol` (f_ext: the pressure
force at the reference) or a full step changes u by ≤ `xtol ‖u‖∞`. It starts from `u0` or from the
membrane guess of `rhjax.shell.newton` (the Poisson bump scaled to Hencky's deflection, computed from the
traced E, p, t). No load continuation inside `jit`: the status is returned as `EquilibriumInfo`
(`converged`, `iterations`, `residual_norm`, all finite); the host wrappers (`WallModel.solve`) raise
`ConvergenceError` and can fall back to `solve_shell` (with continuation) for a starting point.

**Backward** (`jax.custom_vjp`): at the solution u*, with the tangent K = ∂r/∂u saved from the last Newton
step, one transposed solve `Kᵀ λ = ū` and `θ̄ = −(∂r/∂θ)ᵀ λ` (one `jax.vjp` of the residual in θ). The Newton
iterations are never differentiated. `jax.jacrev` of several outputs batches the adjoint right-hand sides in
one callback (one factorisation).

**Batching** (`vmap`, scans): the callback uses `vmap_method="expand_dims"` and a host routine that factorises
each batch member's matrix once (unbatched matrices once for all right-hand sides). The batched while-loop
runs until the slowest member converges, and members already converged keep paying a factorisation per
iteration: a batch costs ≈ B × (slowest member's iterations) host factorisations, executed serially on the
host (a callback does not parallelise across devices; jax-notes §5).
"""

from __future__ import annotations

import dataclasses
import functools
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .analysis.alignment import DEFAULT_ANNULUS, annulus_mask, radial_hoop
from .errors import ConvergenceError, ParameterError, check_choice, check_real
from .shell.assembly import ShellParams, residual, residual_and_tangent
from .shell.energy import validate_material
from .shell.loads import ATM
from .shell.newton import get_system
from .shell.stress import _components
from .linalg.sparse import Factorization

__all__ = [
    "EquilibriumInfo",
    "ImplicitOptions",
    "WallModel",
    "WallParams",
    "alignment",
    "batched_sparse_solve",
    "shell_equilibrium",
    "shell_point_fn",
    "wall_model",
]


# ----------------------------------------------------------------------------------------- parameters


class WallParams(eqx.Module):
    """The scalar parameters of the patch scene (module docstring), a pytree of 0-d arrays.

    **Fields:** `E_ratio` (1), `P_ratio` (1), `E` (100 MPa), `turgor` (0.2 MPa), `nu` (0.2), `thickness`
    (0.5 µm), `radius` (µm; `None` → the mesh's patch radius, filled in by `WallModel.params`).
    """

    E_ratio: jax.Array
    P_ratio: jax.Array
    E: jax.Array
    turgor: jax.Array
    nu: jax.Array
    thickness: jax.Array
    radius: jax.Array

    def __init__(self, E_ratio=1.0, P_ratio=1.0, E=100.0, turgor=0.2, nu=0.2, thickness=0.5, radius=2.5):
        f = lambda v: jnp.asarray(v, dtype=float)  # noqa: E731
        self.E_ratio, self.P_ratio, self.E, self.turgor = f(E_ratio), f(P_ratio), f(E), f(turgor)
        self.nu, self.thickness, self.radius = f(nu), f(thickness), f(radius)

    def replace(self, **kw) -> "WallParams":
        d = {k: getattr(self, k) for k in PARAM_NAMES}
        d.update(kw)
        return WallParams(**d)


PARAM_NAMES = ("E_ratio", "P_ratio", "E", "turgor", "nu", "thickness", "radius")


@dataclasses.dataclass(frozen=True)
class ImplicitOptions:
    """Options of the jittable Newton (`shell_equilibrium`).

    - `rtol`, `atol`: converged when ‖r‖₂ ≤ rtol‖f_ext‖₂ + atol (µN); tighter than `solve_shell`'s 1e-9
      so that finite-difference checks at 1e-5 are meaningful.
    - `xtol`: also converged when a full step changes u by ≤ xtol‖u‖∞ (round-off floor).
    - `max_iterations`: Newton steps; `min_step`: smallest line-search step.
    """

    rtol: float = 1e-11
    atol: float = 1e-13
    xtol: float = 1e-12
    max_iterations: int = 30
    min_step: float = 1.0 / 64


class EquilibriumInfo(eqx.Module):
    """Status of one Newton solve (finite arrays, vmappable): `converged` (bool), `iterations` (int),
    `residual_norm` (‖r‖₂, µN), `tolerance` (the target rtol‖f_ext‖ + atol)."""

    converged: jax.Array
    iterations: jax.Array
    residual_norm: jax.Array
    tolerance: jax.Array


# ------------------------------------------------------------------------------ batched sparse solves


def _host_solve(pattern, transpose, data, b):
    data = np.asarray(data, float)
    b = np.asarray(b, float)
    lead = np.broadcast_shapes(data.shape[:-1], b.shape[:-1])
    d = np.broadcast_to(data, lead + data.shape[-1:]).reshape(-1, data.shape[-1])
    bb = np.broadcast_to(b, lead + b.shape[-1:]).reshape(-1, b.shape[-1])
    out = np.empty_like(bb)
    shared = data.reshape(-1, data.shape[-1]).shape[0] == 1
    lu = None
    for i in range(bb.shape[0]):
        try:
            if lu is None or not shared:
                lu = Factorization(d[i], pattern, symmetric_values=False)
            out[i] = lu.solve(bb[i], transpose=transpose)
        except RuntimeError:  # singular: report NaN, the Newton loop turns it into a failure flag
            out[i] = np.nan
            lu = None
    return out.reshape(lead + b.shape[-1:])


def batched_sparse_solve(pattern, data, b, *, transpose: bool = False):
    """Solve `A x = b` (or `Aᵀ x = b`) for CSR `A = (data, pattern)` by a SuperLU callback, vmappable in both.

    Not differentiable by itself (the implicit-gradient rule of `shell_equilibrium` is the only user).
    Under `vmap` the matrix may be batched too (unlike `rhjax.linalg.sparse.sparse_solve`): every distinct matrix
    is factorised once, an unbatched one once for all right-hand sides.
    """
    shape = jax.ShapeDtypeStruct(b.shape, b.dtype)
    return jax.pure_callback(partial(_host_solve, pattern, transpose), shape, data, b, vmap_method="expand_dims")


# ------------------------------------------------------------------------------------- mesh morphing


def _morph_nodes(xp, nodes, center, rnode, r_a, r_b, s):
    t = xp.clip((rnode - r_a) / (r_b - r_a), 0.0, 1.0)
    g = s + (1.0 - s) * t * t * (3.0 - 2.0 * t)
    return center[None, :] + (nodes - center[None, :]) * g[:, None]


class _GeometryOfScale:
    """`build_geometry` of the morphed mesh as a differentiable function of the scale s = R/R₀.

    `build_geometry` is host numpy code (and owned by the shell module), so it is called through a
    `pure_callback`; its derivative in s is a central difference on the host (step 1e-5: the geometry is
    a smooth rational function of the nodes, so the tangent is accurate to ~1e-10 relative). This keeps the
    morph independent of the geometry's internal fields.
    """

    def __init__(self, model):
        from .shell.energy import build_geometry  # noqa: PLC0415

        self.model = model
        g0 = build_geometry(model.mesh)
        leaves, self.treedef = jax.tree_util.tree_flatten(g0)
        self.is_float = [np.issubdtype(np.asarray(v).dtype, np.floating) for v in leaves]
        self.static = [jnp.asarray(v) for v in leaves]
        self.shapes = [jax.ShapeDtypeStruct(np.shape(v), np.float64) for v, f in zip(leaves, self.is_float) if f]
        self._build = build_geometry
        self.fn = self._make()

    def host(self, s):
        m = self.model
        nodes = _morph_nodes(np, m.mesh.nodes, m.center, m._rnode, m.r_a, m.r_b, float(s))
        g = self._build(dataclasses.replace(m.mesh, nodes=nodes), host=True)
        leaves = jax.tree_util.tree_leaves(g)
        return [np.asarray(v, np.float64) for v, f in zip(leaves, self.is_float) if f]

    def host_batched(self, s):
        s = np.asarray(s)
        flat = s.reshape(-1)
        outs = [self.host(v) for v in flat]
        return [np.stack([o[i] for o in outs]).reshape(s.shape + o0.shape) for i, o0 in enumerate(outs[0])]

    def host_deriv(self, s):
        s = np.asarray(s)
        flat = s.reshape(-1)
        eps = 1e-5
        res = []
        for v in flat:
            hp, hm = self.host(v + eps), self.host(v - eps)
            res.append([(a - b) / (2 * eps) for a, b in zip(hp, hm)])
        return [np.stack([o[i] for o in res]).reshape(s.shape + sh.shape) for i, sh in enumerate(self.shapes)]

    def _make(self):
        shapes = self.shapes

        def call(fn, s):
            return jax.pure_callback(fn, shapes, s, vmap_method="expand_dims")

        @jax.custom_jvp
        def floats(s):
            return call(self.host_batched, s)

        @floats.defjvp
        def _jvp(primals, tangents):
            (s,), (sd,) = primals, tangents
            g = floats(s)
            dg = call(self.host_deriv, s)
            return g, [d * sd for d in dg]

        return floats

    def __call__(self, s):
        fl = iter(self.fn(s))
        leaves = [next(fl) if f else v for v, f in zip(self.static, self.is_float)]
        return jax.tree_util.tree_unflatten(self.treedef, leaves)


# ------------------------------------------------------------------------------------------ the model


class WallModel:
    """Static data of one patch mesh for differentiable solves; build with `wall_model` (cached).

    **Main arguments:**

    - `mesh`: a `TriMesh` with a patch (`rhjax.mesh.wall.patch_mesh`).

    **Other arguments:**

    - `ratio_of`: `"turgor"` (default) or `"load"`: meaning of `P_ratio` (see `rhjax.shell.pressure_load`).
    - `atmospheric_offset`: subtract 1 atm from turgor values (default True, paper §2.3).
    - `annulus`: alignment annulus in multiples of R (default `(1, 1.5)`, `rhjax.analysis.alignment`).
    - `options`: `ImplicitOptions`.

    Methods (all pure in `theta`, jittable, differentiable): `shell_params`, `residual`, `initial_guess`,
    `equilibrium`, `alignment`, `positions`; host conveniences `solve`, `alignment_value`,
    `alignment_and_grad` (jitted once per model and reused).
    """

    def __init__(self, mesh, *, ratio_of: str = "turgor", atmospheric_offset: bool = True,
                 annulus=DEFAULT_ANNULUS, options: ImplicitOptions = ImplicitOptions()):
        if mesh.patch_radius is None:
            raise ParameterError("a differentiable wall needs a mesh with a patch (mesh.patch_radius is None)")
        check_choice("ratio_of", ratio_of, {"turgor", "load"})
        self.mesh = mesh
        self.ratio_of = ratio_of
        self.offset = ATM if atmospheric_offset else 0.0
        self.options = options
        self.annulus = tuple(float(a) for a in annulus)
        self.system, _ = get_system(mesh, True)
        self.R0 = float(mesh.patch_radius)
        self.center = np.asarray(mesh.patch_center, float)
        self.chi = jnp.asarray((np.asarray(mesh.region) == 1).astype(float))
        rel = mesh.nodes - self.center
        self._rnode = np.hypot(rel[:, 0], rel[:, 1])
        r_clamp = float(self._rnode[np.asarray(mesh.fixed)].min())
        self.r_a = 1.5 * self.R0 if self.annulus[1] <= 1.5 else self.annulus[1] * self.R0
        self.r_b = 0.9 * r_clamp
        if self.r_b <= self.r_a * 1.05:
            raise ParameterError("patch too large for the radius morph: 1.5 R must stay well inside the clamp")
        # Alignment annulus (reference; exact under the morph since it lies inside r_a).
        self.ann_idx = np.flatnonzero(annulus_mask(mesh, self.annulus))
        self._phi = self._poisson_shape()
        self._geometry = _GeometryOfScale(self)
        self._jit_cache: dict = {}
        #: host `alignment_value` reuses the compiled value-and-gradient program (saves a compile, ~20 s).
        self.share_compiled = False

    # -- static pieces
    def _poisson_shape(self):
        from .shell.newton import membrane_bump  # noqa: PLC0415

        shape, self._a_eq = membrane_bump(self.mesh)
        d = np.zeros((self.mesh.n_nodes, 3))
        d[:, 2] = shape
        return jnp.asarray(d.ravel()[self.system.free])

    # -- parameters
    def params(self, **kw) -> WallParams:
        """`WallParams` with this mesh's radius as default; validates concrete values (`ParameterError`)."""
        kw.setdefault("radius", self.R0)
        theta = WallParams(**kw)
        self.validate(theta)
        return theta

    def validate(self, theta: WallParams) -> WallParams:
        """Host checks of concrete values (traced values pass through)."""
        vals = {k: getattr(theta, k) for k in PARAM_NAMES}
        if any(isinstance(v, jax.core.Tracer) for v in vals.values()):
            return theta
        check_real("E_ratio", vals["E_ratio"], 0.0, lo_open=True)
        check_real("P_ratio", vals["P_ratio"], 0.0, lo_open=True)
        validate_material(vals["E"], vals["nu"], vals["thickness"])
        p_bg, p_patch = (float(v) for v in self._loads(theta))
        if p_bg <= 0 or p_patch <= 0:
            raise ParameterError(f"loads must be > 0 MPa (background {p_bg:g}, patch {p_patch:g}): raise turgor or P_ratio")
        s = check_real("radius", vals["radius"], 0.0, lo_open=True) / self.R0
        if not (0.5 <= s <= 1.35):
            raise ParameterError(f"parameter 'radius' = {float(vals['radius']):g}: the node morph is valid for "
                                 f"{0.5 * self.R0:g} ≤ R ≤ {1.35 * self.R0:g} on this mesh (R₀ = {self.R0:g}); build another mesh")
        return theta

    def _loads(self, theta: WallParams):
        p_bg = theta.turgor - self.offset
        if self.ratio_of == "turgor":
            p_patch = theta.P_ratio * theta.turgor - self.offset
        else:
            p_patch = theta.P_ratio * p_bg
        return p_bg, p_patch

    def shell_params(self, theta: WallParams) -> ShellParams:
        """Per-element `ShellParams` (E and p fields, scalar ν and t) of `theta`."""
        p_bg, p_patch = self._loads(theta)
        E = theta.E * (1.0 + (theta.E_ratio - 1.0) * self.chi)
        p = p_bg + (p_patch - p_bg) * self.chi
        return ShellParams(E, theta.nu, theta.thickness, p)

    def nodes(self, theta: WallParams):
        """Reference nodes `(N, 2)` after the radius morph (module docstring)."""
        s = theta.radius / self.R0
        return _morph_nodes(jnp, jnp.asarray(self.mesh.nodes), jnp.asarray(self.center), jnp.asarray(self._rnode),
                            self.r_a, self.r_b, s)

    def system_for(self, theta: WallParams):
        """The `ShellSystem` with the morphed reference geometry (traced fields; topology unchanged)."""
        X = self.nodes(theta)
        geom = self._geometry(theta.radius / self.R0)
        x_ref = jnp.concatenate([X, jnp.zeros((X.shape[0], 1))], axis=1)
        return dataclasses.replace(self.system, geom=geom, x_ref=x_ref)

    def residual(self, u, theta: WallParams, system=None):
        """Equilibrium residual `(n_free,)`; pass `system = system_for(theta)` to reuse the morphed geometry."""
        return residual(system or self.system_for(theta), u, self.shell_params(theta))

    def residual_and_tangent(self, u, theta: WallParams, system=None):
        return residual_and_tangent(system or self.system_for(theta), u, self.shell_params(theta))

    def positions(self, u, theta: WallParams):
        """Deformed positions `(N, 3)` (morphed reference + u)."""
        X = self.nodes(theta)
        x = jnp.concatenate([X, jnp.zeros((X.shape[0], 1))], axis=1).ravel()
        return x.at[jnp.asarray(self.system.free)].add(u).reshape(-1, 3)

    def initial_guess(self, theta: WallParams):
        """Membrane guess (`rhjax.shell.newton`): Poisson bump scaled to Hencky's deflection, from traced E, p, t."""
        sp_ = self.shell_params(theta)
        pbar, Ebar = jnp.mean(sp_.p), jnp.mean(sp_.E)
        a = self._a_eq
        w0 = 0.65 * a * jnp.cbrt(jnp.abs(pbar) * a / (Ebar * theta.thickness)) * jnp.sign(pbar)
        return w0 * self._phi

    # -- differentiable quantities
    def equilibrium(self, theta: WallParams, u0=None):
        """`(u*, EquilibriumInfo)`; differentiable in `theta` (implicit adjoint). See `shell_equilibrium`."""
        return shell_equilibrium(self, theta, u0)

    def alignment_of(self, u, theta: WallParams):
        """Radial alignment (`rhjax.analysis.alignment` definition) at displacement `u` on the morphed mesh."""
        idx = self.ann_idx
        X = self.nodes(theta)
        x = self.positions(u, theta)
        tri = self.mesh.triangles[idx]
        P = X[tri]
        e1, e2 = P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]
        det = e1[:, 0] * e2[:, 1] - e2[:, 0] * e1[:, 1]
        dm_inv = jnp.stack([jnp.stack([e2[:, 1], -e2[:, 0]], -1), jnp.stack([-e1[:, 1], e1[:, 0]], -1)], axis=1)
        dm_inv = jnp.transpose(dm_inv / det[:, None, None], (1, 2, 0))
        w = det / jnp.sum(det)
        cen = jnp.mean(P, axis=1) - jnp.asarray(self.center)[None, :]
        rad = jnp.concatenate([cen, jnp.zeros((idx.size, 1))], axis=1).T
        sp_ = self.shell_params(theta)

        class _M:  # material restricted to the annulus
            E = sp_.E[idx]
            nu = theta.nu
            thickness = theta.thickness

        _, (c11, c12, c22), t1, t2, _n = _components(x, jnp.asarray(tri), dm_inv, _M)
        srr, stt = radial_hoop(c11, c12, c22, t1, t2, rad)
        return jnp.sum(w * (srr - stt) / (srr + stt))

    def alignment(self, theta: WallParams, u0=None):
        """`(alignment, (u*, info))`: radial alignment of the equilibrium, differentiable in `theta`."""
        u, info = self.equilibrium(theta, u0)
        return self.alignment_of(u, theta), (u, info)

    # -- host conveniences (compiled once per model)
    def _jitted(self, key):
        fn = self._jit_cache.get(key)
        if fn is None:
            if key == "alignment":
                fn = jax.jit(lambda th, u0: self.alignment(th, u0))
            elif key == "alignment_and_grad":
                fn = jax.jit(jax.value_and_grad(lambda th, u0: self.alignment(th, u0), has_aux=True))
            elif key == "equilibrium":
                fn = jax.jit(lambda th, u0: self.equilibrium(th, u0))
            elif key == "guess":
                fn = jax.jit(self.initial_guess)
            self._jit_cache[key] = fn
        return fn

    def _u0(self, theta, u0):
        return self._jitted("guess")(theta) if u0 is None else jnp.asarray(u0, float)

    def solve(self, theta: WallParams, u0=None, *, fallback: bool = True):
        """Host solve: `(u*, info)`; on failure retries from `solve_shell` (load continuation), then raises
        `ConvergenceError`."""
        self.validate(theta)
        u, info = self._jitted("equilibrium")(theta, self._u0(theta, u0))
        if not bool(info.converged) and fallback:
            u, info = self._jitted("equilibrium")(theta, self._fallback_start(theta))
        self._check(info)
        return u, info

    def alignment_value(self, theta: WallParams, u0=None):
        """Host: `(alignment (float), u*, info)`; raises `ConvergenceError` on failure."""
        self.validate(theta)
        if self.share_compiled:  # reuse the value-and-gradient program (one compile; costs an adjoint solve)
            a, _g, u, info = self.alignment_and_grad(theta, u0)
            return a, u, info
        a, (u, info) = self._jitted("alignment")(theta, self._u0(theta, u0))
        if not bool(info.converged):
            a, (u, info) = self._jitted("alignment")(theta, self._fallback_start(theta))
        self._check(info)
        return float(a), u, info

    def alignment_and_grad(self, theta: WallParams, u0=None):
        """Host: `(alignment, grad (WallParams), u*, info)`: one forward Newton + one adjoint solve."""
        self.validate(theta)
        (a, (u, info)), g = self._jitted("alignment_and_grad")(theta, self._u0(theta, u0))
        if not bool(info.converged):
            (a, (u, info)), g = self._jitted("alignment_and_grad")(theta, self._fallback_start(theta))
        self._check(info)
        return float(a), g, u, info

    def _fallback_start(self, theta):
        """Starting point from the host solver with load continuation (radius must be R₀ there)."""
        from .shell import NewtonOptions, ShellMaterial, solve_shell  # noqa: PLC0415
        from .shell.loads import PressureLoad  # noqa: PLC0415

        if abs(float(theta.radius) - self.R0) > 1e-12:
            return self._u0(theta, None)
        sp_ = self.shell_params(theta)
        mat = ShellMaterial(np.asarray(sp_.E), float(theta.nu), float(theta.thickness))
        load = PressureLoad(p=jnp.asarray(sp_.p), follower=True, info=(("path", "follower"),))
        try:
            sol = solve_shell(self.mesh, mat, load, options=NewtonOptions(rtol=1e-8))
        except ConvergenceError:
            return self._u0(theta, None)
        return sol.u

    @staticmethod
    def _check(info):
        if not bool(info.converged):
            raise ConvergenceError(
                f"shell Newton (implicit) failed after {int(info.iterations)} iterations: |r| = "
                f"{float(info.residual_norm):.3e} > {float(info.tolerance):.3e}",
                iterations=int(info.iterations), residual=float(info.residual_norm))


@functools.lru_cache(maxsize=8)
def wall_model(size: float = 20.0, radius: float = 2.5, h: float = 1.0, grading: float = 4.0,
               ratio_of: str = "turgor", atmospheric_offset: bool = True) -> WallModel:
    """Cached `WallModel` on `patch_mesh(size, radius, h, grading)` (so compiled functions are reused)."""
    from .mesh.wall import patch_mesh  # noqa: PLC0415

    return WallModel(patch_mesh(size=size, radius=radius, h=h, grading=grading), ratio_of=ratio_of,
                     atmospheric_offset=atmospheric_offset)


# ------------------------------------------------------------------------ the Newton + custom_vjp


def _external_force_norm(model: WallModel, theta: WallParams, system):
    """‖f_ext‖₂ at the reference: the follower force p_e A_e / 3 on each vertex, along z, on free dofs."""
    p = model.shell_params(theta).p
    fe = jnp.broadcast_to(p * system.geom.area / 3.0, (model.mesh.n_triangles,))
    tri = jnp.asarray(model.mesh.triangles)
    fz = jax.ops.segment_sum(jnp.repeat(fe, 3), tri.ravel(), num_segments=model.mesh.n_nodes)
    fz = jnp.where(jnp.asarray(model.mesh.fixed), 0.0, fz)
    return jnp.sqrt(jnp.sum(fz * fz))


def _newton(model: WallModel, theta: WallParams, u0):
    """Damped Newton in one `while_loop` whose body holds a single tangent assembly and a single
    residual (line search) instance, to keep the compiled program small."""
    opts = model.options
    pattern = model.system.pattern
    system = model.system_for(theta)  # one geometry evaluation per solve
    nrm = lambda v: jnp.sqrt(jnp.sum(v * v))  # noqa: E731
    ftol = opts.rtol * _external_force_norm(model, theta, system) + opts.atol
    nnz = pattern.nnz

    # state: u, tangent data at u, ‖r(u)‖, steps taken, done, converged, last step negligible, last LS failed
    def cond(s):
        return ~s[4]

    def body(s):
        u, _, _, it, _, _, small, ls_failed = s
        r, data = model.residual_and_tangent(u, theta, system)
        rn = nrm(r)
        finite = jnp.isfinite(rn)
        converged = finite & ((rn <= ftol) | small)
        stop = converged | ls_failed | ~finite | (it >= opts.max_iterations)
        du = jax.lax.cond(stop, lambda: jnp.zeros_like(r), lambda: -batched_sparse_solve(pattern, data, r))
        du_ok = jnp.all(jnp.isfinite(du))
        du = jnp.where(du_ok, du, 0.0)

        def ls_cond(c):
            step, rt = c
            ok = jnp.isfinite(rt) & (rt <= (1.0 - 1e-4 * step) * rn)
            return (~ok) & (step >= opts.min_step) & ~stop

        def ls_body(c):
            step = 0.5 * c[0]
            return step, nrm(model.residual(u + step * du, theta, system))

        step, rt = jax.lax.while_loop(ls_cond, ls_body, (jnp.asarray(2.0), jnp.asarray(jnp.inf)))
        accepted = du_ok & jnp.isfinite(rt) & (rt <= (1.0 - 1e-4 * step) * rn) & ~stop
        umax = jnp.maximum(jnp.max(jnp.abs(u)), 1e-300)
        negligible = du_ok & (jnp.max(jnp.abs(du)) <= opts.xtol * umax)
        un = jnp.where(accepted, u + step * du, u)
        # a rejected but negligible step is the round-off floor: converged (as `solve_shell`)
        conv = converged | (~stop & ~accepted & negligible & finite)
        failed_ls = ~stop & ~accepted & ~negligible
        new_small = accepted & (step == 1.0) & negligible
        done = stop | conv
        return (un, data, rn, it + jnp.where(accepted, 1, 0), done, conv, new_small, failed_ls)

    init = (u0, jnp.zeros(nnz, u0.dtype), jnp.asarray(jnp.inf, u0.dtype), jnp.asarray(0), jnp.asarray(False),
            jnp.asarray(False), jnp.asarray(False), jnp.asarray(False))
    u, data, rn, it, _, conv, _, _ = jax.lax.while_loop(cond, body, init)
    info = EquilibriumInfo(converged=conv, iterations=it, residual_norm=jnp.where(jnp.isfinite(rn), rn, jnp.inf),
                           tolerance=ftol)
    return u, data, info


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _equilibrium(model: WallModel, theta: WallParams, u0):
    u, _, info = _newton(model, theta, u0)
    return u, info


def _equilibrium_fwd(model, theta, u0):
    u, data, info = _newton(model, theta, u0)
    return (u, info), (u, data, theta, u0)


def _equilibrium_bwd(model, res, cts):
    u, data, theta, u0 = res
    ubar = cts[0]
    lam = batched_sparse_solve(model.system.pattern, data, ubar, transpose=True)
    _, vjp = jax.vjp(lambda th: model.residual(u, th), theta)
    (tbar,) = vjp(-lam)
    return tbar, jnp.zeros_like(u0)


_equilibrium.defvjp(_equilibrium_fwd, _equilibrium_bwd)


def shell_equilibrium(model: WallModel, theta: WallParams, u0=None):
    """Shell equilibrium `u*(θ)` as a differentiable function (module docstring).

    **Main arguments:**

    - `model`: a `WallModel` (static; e.g. `wall_model(h=2.5)`).
    - `theta`: `WallParams` (may be traced; gradients flow to every field).

    **Other arguments:**

    - `u0`: starting displacement of the free dofs (e.g. a neighbouring solution); default the membrane
      guess. Not differentiated.

    **Returns:** `(u*, EquilibriumInfo)`; inside `jit` check `info.converged` (no exception can be raised there).
    The gradient is `−(∂r/∂θ)ᵀ K⁻ᵀ ū` with K the tangent at u* (one transposed sparse solve).
    """
    if u0 is None:
        u0 = model.initial_guess(theta)
    u, info = _equilibrium(model, theta, jax.lax.stop_gradient(jnp.asarray(u0, float)))
    info = jax.tree_util.tree_map(jax.lax.stop_gradient, info)
    return u, info


def alignment(E_ratio=1.0, P_ratio=1.0, *, model: WallModel | None = None, u0=None, **fixed):
    """Radial alignment of the equilibrium as a pure differentiable function of scalars.

    **Main arguments:**

    - `E_ratio`, `P_ratio`: patch modulus ratio and pressure ratio (may be traced).

    **Other arguments:**

    - `model`: the `WallModel` (default `wall_model()`: `patch_mesh(h=1)`); `u0`: starting guess.
    - `fixed`: other `WallParams` fields (`E`, `turgor`, `nu`, `thickness`, `radius`), traced or not.

    Example: `jax.grad(lambda p: alignment(0.7, p, model=m))(2.0)`. Convergence is not checked here
    (use `WallModel.alignment_value` on the host for a checked value).
    """
    model = model or wall_model()
    fixed.setdefault("radius", model.R0)
    theta = WallParams(E_ratio=E_ratio, P_ratio=P_ratio, **fixed)
    return model.alignment(theta, u0)[0]


def shell_point_fn(model: WallModel, theta: WallParams | None = None):
    """A `rhjax.scan.run_scan` point function: `{"E_ratio", "P_ratio"} -> alignment and solver status`.

    Pure and vmappable (the Newton is a `while_loop`, the solves a batched callback); start is the membrane
    guess, so every grid point is independent. Outputs: `alignment`, `converged` (1.0/0.0), `iterations`,
    `residual_norm`, `max_deflection` (µm). Cost per batch: see the module docstring (callbacks are serial).
    """
    theta = theta or model.params()

    def point(p):
        th = theta.replace(E_ratio=p["E_ratio"], P_ratio=p["P_ratio"])
        a, (u, info) = model.alignment(th)
        w = jnp.max(model.positions(u, th)[:, 2])
        return {"alignment": a, "converged": info.converged.astype(float), "iterations": info.iterations,
                "residual_norm": info.residual_norm, "max_deflection": w}

    return point
