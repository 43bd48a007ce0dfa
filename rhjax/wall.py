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
nearest clamped node) and the identity beyond (the outline is not moved). The reference geometry is
recomputed from the moved nodes inside the program (`rhjax.shell.energy.reference_geometry`, a pure jax
function of the nodes on the mesh's fixed `GeometryStencil`), so `∂/∂R` is the exact derivative of the discrete
model with the sharp jump, by autodiff (in forward mode, `_forward_mode`: one scalar in, data on every element
out). Valid while the map stays monotone, about `0.5 R₀ ≤ R ≤ 1.35 R₀` (checked for concrete values, and that
no triangle inverts: `ParameterError` otherwise; the range of a traced radius as the program runs, `checked`).

**The model is a map θ → (system, params).** `WallModel` (an `eqx.Module`) holds the mesh's `ShellSystem`
and maps `WallParams` to the morphed system (`system_for`) and the per-element `ShellParams`
(`shell_params`); the equilibrium is `rhjax.shell.newton.equilibrium` (the one shell Newton, with its
implicit adjoint), and autodiff composes its VJP with this map (the geometry derivative of the morph
included). No load continuation inside `jit`: the status is returned as `EquilibriumInfo`; the host helpers
(`solve`, `alignment_value`, `alignment_and_grad`, also as methods) raise `ConvergenceError` and fall back to
the load continuation of `rhjax.shell.newton.continuation` for a starting point. They run the Newton as
`rhjax.shell.newton.find_equilibrium` — the program every wall scene's `solve_shell` runs on the same mesh — and
a gradient as a second, small program at the root it found (`implicit_equilibrium` with the tangent the
Newton assembled there): no Newton loop and no tangent assembly compiled twice.

**Batching** (`vmap`, scans): the sparse solve is one host solve vmappable in matrix and right-hand side
(`rhjax.linalg.sparse.solve`); a batch member that has converged is no longer factorised, and the distinct
matrices of a batch are factorised in parallel host threads.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .analysis.alignment import (DEFAULT_ANNULUS, Annulus, alignment, annulus_mask, compressed_fraction,
                                 warn_if_compressed)
from .errors import ConvergenceError, ParameterError, cached, check_array, check_bool, check_call, check_choice
from .shell.assembly import ShellParams, ShellSystem, positions, shell_system
from .shell.energy import GeometryStencil, geometry_stencil, reference_geometry
from .shell.loads import ATM, TURGOR_RANGE, guard_patch_loads, patch_fields, patch_loads
from .shell.newton import (EquilibriumInfo, NewtonOptions, NewtonTolerances, check_solver_size, continuation,
                           equilibrium, find_equilibrium, implicit_equilibrium, membrane_guess, newton,
                           split_options)
from .shell.stress import tangent_stress
from .spec import check_params, guard_params, param, specs

__all__ = ["PARAM_NAMES", "FieldGradients", "WallModel", "WallParams", "alignment_and_grad",
           "alignment_field_gradients", "alignment_value", "ShellPoint", "shell_point_fn", "solve", "wall_model"]


# ----------------------------------------------------------------------------------------- parameters


class WallParams(eqx.Module):
    """The scalar parameters of the patch scene (module docstring), a pytree of 0-d float arrays; defaults
    and ranges are the scene parameters' (`rhjax.spec.specs(WallParams)`)."""

    E_ratio: jax.Array = param(1.0, "1", "patch / wall Young's modulus (0.7 soft, 1.3 stiff in the paper)",
                               lo=1e-3, hi=1e3)
    P_ratio: jax.Array = param(1.0, "1", "patch / wall pressure ratio (2 = the paper's 0.4 vs 0.2 MPa)",
                               lo=1e-3, hi=1e3)
    # upper bounds far beyond any wall (cellulose ~1e5 MPa; turgor: `TURGOR_RANGE`) but finite: 1e300 reached the
    # Newton as |r| = inf (found by probing the API); the solves converge up to them (the round-off floor test)
    E: jax.Array = param(100.0, "MPa", "Young's modulus of the wall", lo=0.0, hi=1e7, lo_open=True)
    turgor: jax.Array = param(0.2, "MPa", "turgor pressure", lo=TURGOR_RANGE[0], hi=TURGOR_RANGE[1], lo_open=True)
    nu: jax.Array = param(0.2, "1", "Poisson ratio", lo=-1.0, hi=0.5, lo_open=True, hi_open=True)
    thickness: jax.Array = param(0.5, "µm", "wall thickness", lo=1e-3, hi=100.0)
    radius: jax.Array = param(2.5, "µm", "patch radius R (not given in the paper)", lo=0.05, hi=500.0)

    def replace(self, **kw) -> "WallParams":
        return dataclasses.replace(self, **kw)


PARAM_NAMES = tuple(specs(WallParams))

#: Radii `R / R₀` the node morph is valid for (module docstring: the map stays monotone).
_MORPH_RANGE = (0.5, 1.35)


# ------------------------------------------------------------------------------------- mesh morphing


def _morph_nodes(xp, nodes, center, rnode, r_a, r_b, s):
    t = xp.clip((rnode - r_a) / (r_b - r_a), 0.0, 1.0)
    g = s + (1.0 - s) * t * t * (3.0 - 2.0 * t)
    return center[None, :] + (nodes - center[None, :]) * g[:, None]


def _forward_mode(fn, x):
    """`fn(x)` for a scalar `x`, differentiated in forward mode under every transformation: one `jvp` when the
    program is linearised, so reverse mode (`grad`, and each of the rows of a `jacrev`) only takes a dot product
    with the kept tangent `dfn/dx`. For the morphed geometry, a function of one scalar with outputs on every
    element: its plain reverse pass cost as much as the forward per cotangent (123 rows in an orientation fit).
    `fn` may close over traced values that are not differentiated (JAX refuses the derivative in them)."""

    @jax.custom_jvp
    def f(x):
        return fn(x)

    @f.defjvp
    def _jvp(primals, tangents):
        (x,), (dx,) = primals, tangents
        y, dy = jax.jvp(fn, (x,), (jnp.ones_like(x),))
        return y, jax.tree_util.tree_map(lambda d: d if d.dtype == jax.dtypes.float0 else d * dx, dy)  # int leaves

    return f(x)


# ------------------------------------------------------------------------------------------ the model


class WallModel(eqx.Module):
    """The patch wall as a differentiable function of `WallParams`; build with `wall_model` (cached).

    **Main arguments:**

    - `mesh`: a `TriMesh` with a patch (`rhjax.mesh.wall.patch_mesh`).

    **Other arguments:**

    - `ratio_of`: `"turgor"` (default) or `"load"`: meaning of `P_ratio` (see `rhjax.shell.pressure_load`).
    - `atmospheric_offset`: subtract 1 atm from turgor values (default True, paper §2.3).
    - `annulus`: alignment annulus in multiples of R (default `(1, 1.5)`, `rhjax.analysis.alignment`).
    - `options`: `NewtonOptions`.

    Pure methods (jittable, differentiable in `theta`): `shell_params`, `system_for`, `system_and_params`,
    `initial_guess`, `equilibrium`, `alignment_of`, `compression_of`, `alignment`, `positions`, `loads`, `nodes`
    (each checks `theta` at its entry, `checked`: concrete values on the host, traced ones as the program runs;
    `check_traced=False`: only the concrete ones, for a program checked on the host, which then has no host
    callback and goes to JAX's persistent cache). Host helpers (checked, raising):
    `solve`, `alignment_value`, `alignment_and_grad`, `alignment_field_gradients` (the module functions of
    the same names).
    """

    system: ShellSystem
    chi: jax.Array
    center: jax.Array
    rnode: jax.Array
    mesh: object = eqx.field(static=True)
    R0: float = eqx.field(static=True)
    r_a: float = eqx.field(static=True)
    r_b: float = eqx.field(static=True)
    ratio_of: str = eqx.field(static=True)
    offset: float = eqx.field(static=True)
    annulus: tuple = eqx.field(static=True)
    options: NewtonOptions = eqx.field(static=True)
    stencil: GeometryStencil

    def __init__(self, mesh, *, ratio_of: str = "turgor", atmospheric_offset: bool = True,
                 annulus=DEFAULT_ANNULUS, options: NewtonOptions = NewtonOptions()):
        if mesh.patch_radius is None:
            raise ParameterError("a differentiable wall needs a mesh with a patch (mesh.patch_radius is None)")
        self.ratio_of = check_choice("ratio_of", ratio_of, {"turgor", "load"})
        self.mesh = mesh
        self.offset = ATM if atmospheric_offset else 0.0
        self.options = options
        self.annulus = tuple(float(a) for a in annulus)
        annulus_mask(mesh, self.annulus)  # validates the annulus (non-empty on this mesh)
        self.system = shell_system(mesh)
        check_solver_size(options, self.system.n_free)
        self.R0 = float(mesh.patch_radius)
        center = np.asarray(mesh.patch_center, float)
        self.chi = jnp.asarray((np.asarray(mesh.region) == 1).astype(float))
        rel = mesh.nodes - center
        rnode = np.hypot(rel[:, 0], rel[:, 1])
        r_clamp = float(rnode[np.asarray(mesh.fixed)].min())
        self.r_a = 1.5 * self.R0 if self.annulus[1] <= 1.5 else self.annulus[1] * self.R0
        self.r_b = 0.9 * r_clamp
        if self.r_b <= self.r_a * 1.05:
            raise ParameterError("patch too large for the radius morph: 1.5 R must stay well inside the clamp")
        self.center, self.rnode = jnp.asarray(center), jnp.asarray(rnode)
        self.stencil = geometry_stencil(mesh)

    # -- parameters
    def params(self, **kw) -> WallParams:
        """`WallParams` with this mesh's radius as default; validates concrete values (`ParameterError`)."""
        _check_names(kw, ("unknown wall parameter", "unknown wall parameters"), "the parameters are")
        kw.setdefault("radius", self.R0)
        return self.validate(WallParams(**kw))

    def validate(self, theta: WallParams) -> WallParams:
        """Host checks of concrete values: the spec ranges, positive loads, the morph's radius range
        (traced values pass through; `checked` guards them too)."""
        return self._check("WallModel.validate", theta, guard=False)

    def checked(self, theta: WallParams) -> WallParams:
        """`validate` for the concrete fields of `theta`, and the same rules for the traced ones (a caller's
        `jax.jit`, `vmap` or `grad`, where nothing can be refused before the program runs) checked as the program
        runs: `rhjax.spec.guard_params`, `rhjax.shell.loads.guard_patch_loads` and the morph's radius range
        through `equinox.error_if`, which stops the program naming the parameter (found by probing: a jitted
        alignment at E_ratio = -1 returned a number). Values and derivatives are unchanged. The entry of every
        pure method; the host helpers and the scan points, whose values are checked on the host first, build
        their programs without it (`_system_and_params`): a program holding `error_if`'s host callback is never
        written to JAX's persistent cache."""
        return self._check("WallModel", theta, guard=True)

    def _entry(self, theta, check_traced):
        """`checked(theta)`, or with `check_traced=False` (a program whose values were checked on the host: the
        orientation fits', `fits/`) `validate(theta)`, whose traced values pass unguarded: the guard's host
        callback would keep the program out of JAX's persistent compile cache."""
        return self.checked(theta) if check_bool("check_traced", check_traced) else self.validate(theta)

    def _check(self, where, theta, guard):
        check_call(where, theta=(theta, WallParams))
        for name in PARAM_NAMES:  # one wall per call: several values are a scan (`shell_point_fn`, `run_scan`)
            v = getattr(theta, name)
            if not isinstance(v, jax.core.Tracer) and np.ndim(v) != 0:
                raise ParameterError(f"parameter '{name}' has shape {np.shape(v)}: a WallParams holds one value of "
                                     f"each; for several walls use rhjax.wall.shell_point_fn with rhjax.scan.run_scan")
        theta = guard_params(theta) if guard else check_params(theta)

        def traced(*names):
            return any(isinstance(getattr(theta, k), jax.core.Tracer) for k in names)

        if guard or not traced("turgor", "P_ratio"):
            turgor, ratio = guard_patch_loads(theta.turgor, theta.P_ratio, ratio_of=self.ratio_of, offset=self.offset)
            theta = theta.replace(turgor=turgor, P_ratio=ratio)
        lo, hi = (f * self.R0 for f in _MORPH_RANGE)
        valid = (f"the node morph is valid for {lo:g} ≤ R ≤ {hi:g} on this mesh (R₀ = {self.R0:g}); "
                 f"build another mesh")
        if traced("radius"):
            if guard:  # (the triangle inversion below is checked for concrete radii only)
                theta = theta.replace(radius=eqx.error_if(theta.radius, (theta.radius < lo) | (theta.radius > hi),
                                                          f"parameter 'radius': {valid}"))
            return theta
        if not (lo <= float(theta.radius) <= hi):
            raise ParameterError(f"parameter 'radius' = {float(theta.radius):g}: {valid}")
        s = float(theta.radius) / self.R0
        X = _morph_nodes(np, self.mesh.nodes, np.asarray(self.center), np.asarray(self.rnode), self.r_a, self.r_b, s)
        e1, e2 = (X[self.mesh.triangles[:, i]] - X[self.mesh.triangles[:, 0]] for i in (1, 2))
        if np.any(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] <= 0):
            raise ParameterError(f"parameter 'radius' = {float(theta.radius):g}: the node morph inverts a triangle "
                                 f"of this mesh (R₀ = {self.R0:g}); build a mesh with this radius")
        return theta

    # The pure methods check `theta` once at their entry (`checked`) and build from the checked values with the
    # unchecked `_...` forms below, so that one call guards each parameter once.

    def loads(self, theta: WallParams, *, check_traced: bool = True):
        """`(p_bg, p_patch)` applied loads (MPa), `rhjax.shell.loads.patch_loads`."""
        return self._loads(self._entry(theta, check_traced))

    def _loads(self, theta):
        return patch_loads(theta.turgor, theta.P_ratio, ratio_of=self.ratio_of, offset=self.offset)

    # -- θ → (system, params)
    def shell_params(self, theta: WallParams, *, check_traced: bool = True) -> ShellParams:
        """Per-element `ShellParams` (E and p fields, scalar ν and t) of `theta`, follower path."""
        return self._shell_params(self._entry(theta, check_traced))

    def _shell_params(self, theta):
        E, p = patch_fields(theta.E, theta.E_ratio, *self._loads(theta), self.chi)
        return ShellParams(E, theta.nu, theta.thickness, p, follower=True)

    def nodes(self, theta: WallParams, *, check_traced: bool = True):
        """Reference nodes `(N, 2)` after the radius morph (module docstring)."""
        return self._nodes(self._entry(theta, check_traced).radius)

    def _nodes(self, radius):
        return _morph_nodes(jnp, self.system.x_ref[:, :2], self.center, self.rnode, self.r_a, self.r_b,
                            radius / self.R0)

    def _x_ref(self, radius):
        X = self._nodes(radius)
        return jnp.concatenate([X, jnp.zeros((X.shape[0], 1))], axis=1)

    def system_for(self, theta: WallParams, *, check_traced: bool = True) -> ShellSystem:
        """The `ShellSystem` with the morphed reference geometry (traced leaves; topology unchanged)."""
        return self._system_for(self._entry(theta, check_traced))

    def _system_for(self, theta):
        geom = _forward_mode(lambda r: reference_geometry(self.stencil, self._nodes(r)), theta.radius)
        return eqx.tree_at(lambda s: (s.geom, s.x_ref), self.system, (geom, self._x_ref(theta.radius)))

    def positions(self, u, theta: WallParams, *, check_traced: bool = True):
        """Deformed positions `(N, 3)` (morphed reference + u)."""
        x_ref = self._x_ref(self._entry(theta, check_traced).radius)
        return positions(eqx.tree_at(lambda s: s.x_ref, self.system, x_ref), u)

    def initial_guess(self, theta: WallParams, *, check_traced: bool = True):
        """Membrane guess (`rhjax.shell.newton.membrane_guess`) from the traced E, p, t."""
        return membrane_guess(self.system, self.shell_params(theta, check_traced=check_traced))

    def system_and_params(self, theta: WallParams, fields=None, *, check_traced: bool = True):
        """`(system_for(theta), shell_params(theta))`, the latter with `fields = (dE (T,), dp (T,))` added to
        E and p (per-element increments, default none). Every pure method takes `check_traced` (default True: a
        traced value out of its range stops the program, `checked`; False for a program checked on the host)."""
        return self._system_and_params(self._entry(theta, check_traced), fields)

    def _system_and_params(self, theta, fields=None):
        system = self._system_for(theta)  # one geometry evaluation for the solve and the metric
        params = self._shell_params(theta)
        if fields is not None:
            params = eqx.tree_at(lambda q: (q.E, q.p), params, (params.E + fields[0], params.p + fields[1]))
        return system, params

    def _given(self, theta, system, params, check_traced=True):
        """`(system, params)` as given, those not given built from `theta` (then checked, `_entry`)."""
        if system is None or params is None:
            theta = self._entry(theta, check_traced)
            system = self._system_for(theta) if system is None else system
            params = self._shell_params(theta) if params is None else params
        return system, params

    # -- differentiable quantities
    def equilibrium(self, theta: WallParams, u0=None, system=None, params=None, options=None, *,
                    check_traced: bool = True):
        """`(u*, EquilibriumInfo)`; differentiable in `theta` (implicit adjoint of the shell Newton).
        `system`/`params`: the morphed system and the `ShellParams` if already built (e.g. perturbed fields);
        `options`: `NewtonOptions` instead of the model's (static)."""
        system, params = self._given(theta, system, params, check_traced)
        u0 = membrane_guess(self.system, params) if u0 is None else u0
        return equilibrium(system, params, u0, self.options if options is None else options)

    def alignment_of(self, u, theta: WallParams, system=None, params=None, *, check_traced: bool = True):
        """Radial alignment (`rhjax.analysis.alignment`, hard annulus) at displacement `u` on the morphed mesh."""
        system, params = self._given(theta, system, params, check_traced)
        st = tangent_stress(system, positions(system, u), params.material)
        return alignment(st, system.centroids(), self.center, theta.radius, Annulus(*self.annulus), system.geom.area)

    def compression_of(self, u, theta: WallParams, system=None, params=None, *, check_traced: bool = True):
        """The share of the alignment annulus where σ_rr or σ_θθ is compressive
        (`rhjax.analysis.alignment.compressed_fraction`): 0 where `alignment_of` measures direction."""
        system, params = self._given(theta, system, params, check_traced)
        st = tangent_stress(system, positions(system, u), params.material)
        return compressed_fraction(st, system.centroids(), self.center, theta.radius, Annulus(*self.annulus),
                                   system.geom.area)

    def alignment(self, theta: WallParams, u0=None, fields=None, options=None, *, check_traced: bool = True):
        """`(alignment, (u*, info))`: radial alignment of the equilibrium, differentiable in `theta` and in
        `fields` (as in `system_and_params`); `options` as in `equilibrium`."""
        system, params = self.system_and_params(theta, fields, check_traced=check_traced)
        u, info = self.equilibrium(theta, u0, system, params, options)
        return self.alignment_of(u, theta, system, params), (u, info)

    # -- host helpers (module functions below)
    def solve(self, theta: WallParams, u0=None, *, fallback: bool = True, tangent0=None):
        return solve(self, theta, u0, fallback=fallback, tangent0=tangent0)

    def alignment_value(self, theta: WallParams, u0=None, *, tangent0=None):
        return alignment_value(self, theta, u0, tangent0=tangent0)

    def alignment_and_grad(self, theta: WallParams, u0=None, *, tangent0=None):
        return alignment_and_grad(self, theta, u0, tangent0=tangent0)

    def alignment_field_gradients(self, theta: WallParams, u0=None, fields=None, *, tangent0=None):
        return alignment_field_gradients(self, theta, u0, fields, tangent0=tangent0)


# The lru_cache keeps one model (hence one mesh, one ShellSystem, one set of compiled programs) per argument
# set: building a patch mesh and its system costs seconds, and the threshold and scan commands, the scenes
# and the tests ask for the same few models again and again.
@cached(maxsize=8)
def wall_model(size: float = 20.0, radius: float = 2.5, h: float = 1.0, grading: float = 4.0,
               ratio_of: str = "turgor", atmospheric_offset: bool = True, solver: str = "auto") -> WallModel:
    """The patch wall as a differentiable function of `WallParams`: a `WallModel` on `patch_mesh(size, radius, h,
    grading)`, one per argument set (cached, however the arguments are spelled), so its compiled programs are
    shared by every caller.

    **Main arguments:**

    - `h`: mesh size (µm) away from the patch; 1 is the paper's mesh (7,281 free dofs), 2.5 a fast one (1,749).
    - `radius`: the patch's radius R in the mesh (µm); a `WallParams.radius` morphs it without a new mesh.

    **Other arguments:**

    - `size`: side of the square wall (µm); `grading`: how much finer the mesh is at the patch edge.
    - `ratio_of`: `"turgor"` (default) or `"load"`: what `P_ratio` scales (`rhjax.shell.pressure_load`).
    - `atmospheric_offset`: subtract 1 atm from turgor values (default True, paper §2.3).
    - `solver`: the Newton's direct solver (`NewtonOptions.solver`: `"auto"`, `"pardiso"`, `"superlu"`, or
      `"dense"` for a small wall whose programs the persistent cache should keep).

    **Returns:** a `WallModel`: `model.params(E_ratio=..., P_ratio=...)`, `model.alignment_value(theta)`,
    `model.alignment_and_grad(theta)`, `alignment_field_gradients`, and `shell_point_fn(model)` for scans.
    """
    from .mesh.wall import patch_mesh  # noqa: PLC0415

    check_call("wall_model")  # float64 on
    options = NewtonOptions(solver=solver)  # checks the name before the mesh is built

    return WallModel(patch_mesh(size=size, radius=radius, h=h, grading=grading), ratio_of=ratio_of,
                     atmospheric_offset=atmospheric_offset, options=options)


# ------------------------------------------------------------------------- host helpers (compiled)


# The host helpers run three programs per mesh: the set-up of θ (the radius morph's geometry, the fields, the
# membrane guess), the one shell Newton (`find_equilibrium`: the very program `solve_shell` runs for every
# wall scene on this mesh), and for gradients the adjoint at the root the Newton found. The last holds no
# Newton loop and no tangent assembly — the Newton's confirming iteration assembles K(u*) for it — so a
# value and a gradient cost one Newton program and one small adjoint program to compile, not two Newtons.


# Their `theta` is checked on the host first (`_forward`: `WallModel.validate`), so they build it unguarded
# (`_system_and_params`): a guard's host callback would keep JAX's persistent cache from writing them.


@eqx.filter_jit
def _setup_program(model: WallModel, theta, fields):
    system, params = model._system_and_params(theta, fields)
    return system, params, membrane_guess(model.system, params)


@eqx.filter_jit
def _alignment_program(model: WallModel, theta, system, params, u):
    return model.alignment_of(u, theta, system, params), model.compression_of(u, theta, system, params)


@eqx.filter_jit
def _gradient_program(model: WallModel, theta, fields, u, tangent, root_tangent):
    """Value, `WallParams` gradient and per-element (E, p) gradients at the root `u` (found by the Newton with
    `tangent_at_root`): one implicit adjoint. The fields enter as increments (zero unless asked), so
    `alignment_and_grad` and `alignment_field_gradients` share this one program."""
    def f(th, d):
        system, params = model._system_and_params(th, d)
        u_star = implicit_equilibrium(system, params, u, model.options, tangent, root_tangent)
        return model.alignment_of(u_star, th, system, params), model.compression_of(u_star, th, system, params)

    (a, compressed), (g, (gE, gp)) = jax.value_and_grad(f, argnums=(0, 1), has_aux=True)(theta, fields)
    return a, g, FieldGradients(E=gE, p=gp), compressed


def _no_fields(model: WallModel):
    zero = jnp.zeros(model.system.n_triangles)
    return zero, zero


def _forward(model: WallModel, theta, u0, fields=None, *, tangent_at_root=False, fallback=True, tangent0=None):
    """Host: `(system, params, (u*, info, tangent, root_tangent))` at `theta` (+ `fields`), from `u0` (and
    its `tangent0`, if given); if the Newton failed (and with `fallback`), again from the load continuation's
    solution; `ConvergenceError` if that fails too. `info.tangent` holds `tangent`."""
    check_call("rhjax.wall", model=(model, WallModel), theta=(theta, WallParams))
    model.validate(theta)
    if u0 is not None:  # a displacement of the free dofs, e.g. a nearby solve's `u*`
        u0 = check_array("u0", u0, (model.system.n_free,))
    system, params, guess = _setup_program(model, theta, _no_fields(model) if fields is None else fields)
    start = guess if u0 is None else jnp.asarray(u0, float)
    out = find_equilibrium(system, params, start, model.options, tangent_at_root=tangent_at_root,
                           tangent0=None if u0 is None else tangent0)
    if fallback and not bool(out[1].converged):
        u_start, *_ = continuation(system, params, model.options)
        out = find_equilibrium(system, params, u_start, model.options, tangent_at_root=tangent_at_root)
    u, info, tangent, root_tangent = out
    return system, params, (u, dataclasses.replace(_check(info), tangent=tangent), tangent, root_tangent)


def _check(info: EquilibriumInfo) -> EquilibriumInfo:
    if not bool(info.converged):
        raise ConvergenceError(
            f"shell Newton (implicit) failed after {int(info.iterations)} iterations: |r| = "
            f"{float(info.residual_norm):.3e} > {float(info.tolerance):.3e}",
            iterations=int(info.iterations), residual=float(info.residual_norm))
    return info


def solve(model: WallModel, theta: WallParams, u0=None, *, fallback: bool = True, tangent0=None):
    """Host: `(u*, info)`, checked; on failure (and with `fallback`) retried from the load continuation,
    then `ConvergenceError`.

    `u0`: start of the Newton (default the membrane guess), e.g. a nearby solution; `tangent0`: with it, that
    solution's `info.tangent`, so that the first step is a chord step on its factors (`rhjax.shell.newton.newton`:
    a nearby solve then assembles one tangent or none). The same for `alignment_value`, `alignment_and_grad` and
    `alignment_field_gradients`."""
    _, _, (u, info, _, _) = _forward(model, theta, u0, fallback=fallback, tangent0=tangent0)
    return u, info


def alignment_value(model: WallModel, theta: WallParams, u0=None, *, tangent0=None):
    """Host: `(alignment (float), u*, info)`; raises `ConvergenceError` on failure (`u0`, `tangent0`: `solve`)."""
    system, params, (u, info, _, _) = _forward(model, theta, u0, tangent0=tangent0)
    a, compressed = _alignment_program(model, theta, system, params, u)
    warn_if_compressed(compressed, theta.nu, stacklevel=3)
    return float(a), u, info


def _value_and_gradients(model: WallModel, theta, u0, fields, tangent0=None):
    _, _, (u, info, tangent, root_tangent) = _forward(model, theta, u0, fields, tangent_at_root=True,
                                                      tangent0=tangent0)
    a, g, fg, compressed = _gradient_program(model, theta, fields, u, tangent, root_tangent)
    warn_if_compressed(compressed, theta.nu, stacklevel=3)
    return float(a), g, fg, u, info


def alignment_and_grad(model: WallModel, theta: WallParams, u0=None, *, tangent0=None):
    """Host: `(alignment, grad (WallParams), u*, info)`: one forward Newton + one adjoint solve (`u0`,
    `tangent0`: `solve`)."""
    a, g, _, u, info = _value_and_gradients(model, theta, u0, _no_fields(model), tangent0)
    return a, g, u, info


class FieldGradients(eqx.Module):
    """Sensitivity maps of the alignment: `E (T,)` = ∂a/∂E_e (1/MPa) and `p (T,)` = ∂a/∂p_e (1/MPa), the
    derivative in the modulus and the applied load of each triangle e (total: through the equilibrium and
    the stress). Plot them per triangle (`model.mesh.triangles`); `FieldGradients.E · δE` is the first-order
    change of the alignment under a modulus change δE (MPa)."""

    E: jax.Array
    p: jax.Array


def _check_fields(model: WallModel, theta: WallParams, fields):
    """`(dE, dp)` as two `(T,)` float arrays, checked on the host: finite, and the modulus and load they make
    positive in every triangle (as `validate` asks of `theta`'s own; a negative modulus solved to a number)."""
    check_call("alignment_field_gradients", model=(model, WallModel), theta=(theta, WallParams))
    model.validate(theta)
    T = model.system.n_triangles
    if not isinstance(fields, (tuple, list)) or len(fields) != 2:
        raise ParameterError(f"parameter 'fields': must be a pair (dE, dp) of ({T},) arrays (MPa per triangle)")
    dE, dp = (check_array(f"fields[{k}]", f, (T,)) for k, f in enumerate(fields))
    params = model.shell_params(theta)
    for name, base, d in (("modulus E + dE", params.E, dE), ("load p + dp", params.p, dp)):
        total = np.asarray(base, float) + d
        if np.any(total <= 0):
            e = int(np.argmin(total))
            raise ParameterError(f"parameter 'fields': the {name} must be > 0 MPa in every triangle; triangle {e} "
                                 f"has {total[e]:g} ({np.count_nonzero(total <= 0)} of {T} are ≤ 0)")
    return jnp.asarray(dE), jnp.asarray(dp)


def alignment_field_gradients(model: WallModel, theta: WallParams, u0=None, fields=None, *, tangent0=None):
    """Host: `(alignment, FieldGradients, u*, info)`: the alignment's gradient with respect to the per-element
    modulus and load fields, from the same adjoint (and compiled program) as `alignment_and_grad`: one
    forward Newton + one transposed solve.

    **Main arguments:** `model`, `theta` (`WallParams`).

    **Other arguments:** `u0`, `tangent0`: start of the Newton (`solve`); `fields`: `(dE (T,), dp (T,))`
    increments (MPa) added to the modulus and load fields of `theta` (default zero), e.g. to check the map by
    finite differences.
    """
    fields = _no_fields(model) if fields is None else _check_fields(model, theta, fields)
    a, _, fg, u, info = _value_and_gradients(model, theta, u0, fields, tangent0)
    return a, fg, u, info


# Points per batch of a wall scan (`shell_point_fn`'s `batch_size`, `run_scan`'s and `rhjax scan`'s default). A
# batch is a continuation (each point starts from the previous one's equilibrium and tangent), so a longer one
# factorises less per point, and it holds one point in memory at a time: at h = 2.5, 32 instead of 8 gave 42.2
# instead of 31.8 points/s in one process and 59.7 instead of 38.7 on 2 Dask workers (benchmarks/README.md §3b);
# a killed scan redoes at most one batch per worker.
SCAN_BATCH = 32


def shell_point_fn(model: WallModel, theta: WallParams | None = None, *, vectorize: bool = False) -> "ShellPoint":
    """A `rhjax.scan.run_scan` point function: `{WallParams field: value} -> alignment and solver status`.

    A point's values replace those of the base parameters `theta` (default `model.params()`) of the same names;
    the others keep the base's (a scan of `E_ratio` and `P_ratio`, of `nu`, of the patch `radius` on the fixed
    mesh by its node morph, ...). `point.check_axes(axes)` (run by `run_scan` before any batch) refuses another
    name or a value `WallModel.validate` refuses.

    Pure (the Newton is a `while_loop`, the solves one host solve) and differentiable (the root's implicit
    adjoint). Outputs: `alignment`, `annulus_compression` (`WallModel.compression_of`: 0 where the alignment
    measures direction), `converged` (1.0/0.0), `iterations`, `residual_norm`, `max_deflection` (µm), `tangents`
    (tangents assembled and factorised). Called on one point it starts from the membrane guess.

    By default the scan runs its points one after another in one compiled loop (`point.vectorize = False`,
    `rhjax.scan.batched`) as a continuation (`point.continued`): each point's Newton starts from the previous
    point's equilibrium, its first step a chord step on the previous point's last tangent — a neighbour on the
    grid (`rhjax.scan.grid_order`), so most points factorise one tangent or none instead of three or four. A
    start that fails is retried from the membrane guess (`newton(..., restart=)`), so a point converges whenever
    it would alone. The equilibrium is unique on the paper's range, so the root does not depend on the start
    (alignments equal to ~1e-12); `iterations`, `tangents` and `residual_norm` do (they describe the path).
    `vectorize=True` for a `vmap` over the points instead, each from the membrane guess, with plain Newton
    steps (`reuse_tangent=0`: under `vmap` a chord step would still assemble). Measured in benchmarks/README.md
    §3a′ and §3a‴.

    Returns a `ShellPoint`: a pytree whose model and base parameters are arrays, so a scan with other base
    values (`rhjax scan --turgor 0.3`) or another point function of the same model runs the compiled batch
    program of the first (the scan's programs take it as an argument, `rhjax.scan.batched`).
    """
    check_call("shell_point_fn", model=(model, WallModel), theta=(theta, (WallParams, type(None))))
    check_bool("vectorize", vectorize)
    theta = model.params() if theta is None else model.validate(theta)
    options = model.options if not vectorize else dataclasses.replace(model.options, reuse_tangent=0.0)
    static, tolerances = split_options(options)  # the numbers as arrays, as `find_equilibrium` takes them
    return ShellPoint(model, theta, tolerances, static, vectorize)


def _check_names(names, what: tuple[str, str], valid: str):
    """Every name a `WallParams` field, else `ParameterError` "`what` 'x', 'y': `valid` <the fields>" (`what`: the
    singular and the plural)."""
    unknown = sorted(set(names) - set(PARAM_NAMES))
    if unknown:
        raise ParameterError(f"{what[len(unknown) > 1]} {', '.join(map(repr, unknown))}: {valid} "
                             f"{', '.join(PARAM_NAMES)}")


def _check_axis_names(names):
    """Every scanned name a `WallParams` field (a point's dict or a scan's axes; found by probing: the point read
    E_ratio and P_ratio only, so a scan of nu returned one value along nu, and one of radius a KeyError)."""
    _check_names(names, ("scan axis", "scan axes"), "not a wall parameter; a wall scan's axes are fields of WallParams:")


class ShellPoint(eqx.Module):
    """The wall scan's point function (`shell_point_fn`): `point(p)`, and for a continuation (`vectorize=False`)
    `point.continued(p, state)` and `point.initial_state()` (`rhjax.scan.batched`'s protocol); for `run_scan`
    also `check_axes` (run before any batch), `param_class` (the axes' units and meaning) and `output_docs`. A
    pytree: the model's and the base parameters' numbers are arrays (traced by the scan's programs), the options
    and the mesh static."""

    model: WallModel
    theta: WallParams
    tolerances: NewtonTolerances
    options: NewtonOptions = eqx.field(static=True)  # the solver only (`tolerances` holds the numbers)
    vectorize: bool = eqx.field(static=True)

    @property
    def solver(self) -> str:
        """The sparse direct solver every point's Newton runs (resolved: `"pardiso"`, `"superlu"`, `"dense"`);
        `run_scan` writes it into the scan file."""
        return self.options.solver

    @property
    def batch_size(self) -> int | None:
        """`run_scan`'s default batch for this point function: `SCAN_BATCH` for a continuation, else run_scan's own."""
        return None if self.vectorize else SCAN_BATCH

    #: What `run_scan` writes beside each output's dataset: `{output: (units, description)}`.
    output_docs = {
        "alignment": ("1", "radial alignment of the membrane stress in the annulus R ≤ r ≤ 1.5 R around the patch "
                           "(σ_rr − σ_θθ)/(σ_rr + σ_θθ), area-weighted: > 0 radial, < 0 circumferential"),
        "annulus_compression": ("1", "share of the alignment annulus (by area) where σ_rr or σ_θθ is compressive: "
                                     "the alignment measures direction only where it is 0"),
        "converged": ("1", "1 where the point's shell Newton converged, else 0"),
        "iterations": ("1", "Newton steps of the point's solve, chord steps included (depends on the scan's path)"),
        "residual_norm": ("µN", "‖r‖₂ of the equilibrium residual at the point's solution"),
        "max_deflection": ("µm", "largest out-of-plane displacement z of the wall at equilibrium"),
        "tangents": ("1", "tangents assembled and factorised by the point's solve (depends on the scan's path)"),
    }

    @property
    def param_class(self):
        """The parameter class whose fields the scan's axes are (`rhjax.spec.specs`: their units and meaning)."""
        return WallParams

    def check_axes(self, axes):
        """Host, before a scan computes anything (`run_scan` runs it): every axis names a `WallParams` field, and
        its values, with the base's for the others, make walls `WallModel.validate` accepts (the lowest value of
        every axis together: the loads rise with turgor and P_ratio; and each radius, the morph's range and
        triangles). `ParameterError` naming the axis otherwise."""
        _check_axis_names(axes)
        values = {k: np.asarray(v, float) for k, v in axes.items()}
        check_params(self.theta.replace(**values))  # each value in its range, naming the axis and its index
        lowest = self.theta.replace(**{k: float(v.min()) for k, v in values.items()})
        for radius in np.unique(values.get("radius", [lowest.radius])):
            self.model.validate(lowest.replace(radius=float(radius)))

    @property
    def continued(self):
        """`(p, state) -> (outputs, state)` for a continuation; None for a vmapped point (each from the guess)."""
        return None if self.vectorize else self._continued

    def _continued(self, p, state):
        model, options = self.model, self.options
        u_prev, tangent_prev, have = state  # the previous point's equilibrium and last tangent, if it converged
        _check_axis_names(p)
        th = self.theta.replace(**p)
        # checked on the host by `check_axes` (run_scan) and `shell_point_fn`: built unguarded (`WallModel.checked`)
        system, params = model._system_and_params(th)
        # the root is differentiated (its implicit adjoint), not its search: the Newton sees no tracer
        found = jax.lax.stop_gradient((system, params, membrane_guess(model.system, params)))
        u, info, tangent, _ = newton(found[0], found[1], jnp.where(have, u_prev, found[2]), options,
                                     tangent0=jnp.where(have, tangent_prev, 0.0), restart=found[2], retry=have,
                                     tolerances=self.tolerances)
        u = implicit_equilibrium(system, params, u, options, tangent)
        out = {"alignment": model.alignment_of(u, th, system, params),
               "annulus_compression": model.compression_of(u, th, system, params),
               "converged": info.converged.astype(float),
               "iterations": info.iterations, "residual_norm": info.residual_norm,
               "max_deflection": jnp.max(positions(system, u)[:, 2]), "tangents": info.tangents}
        return out, jax.lax.stop_gradient((u, tangent, info.converged))

    def initial_state(self):
        """The state before a batch's first point: no equilibrium, no tangent (start from the membrane guess)."""
        return jnp.zeros(self.model.system.n_free), jnp.zeros(self.model.system.pattern.nnz), jnp.asarray(False)

    def __call__(self, p):
        return self._continued(p, self.initial_state())[0]


__all__ += ["EquilibriumInfo"]
