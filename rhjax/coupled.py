"""One differentiable chain: auxin → ROP equilibrium → wall fields → shell equilibrium → stress alignment.

**Geometry.** The ROP model lives on the default cell `rhjax.mesh.cell.cell_mesh()` (rectangle
`[0, 12.8] × [0, 3.2]` "length units", 4:1, basal end x = 0 with the auxin source). Its outer wall is
`rhjax.mesh.wall.rect_wall_mesh(80, 20, h, grading)` (µm; clamped outline), i.e. the scale is
**1 length unit ↦ 6.25 µm** (`scale = wall_length / cell.length`) and the map is
`x_cell = (x_wall + L/2) / scale`, `y_cell = (y_wall + W/2) / scale`: wall x = −40 µm is the basal end.

**Chain** (all pure in `CoupledParams`, jittable, differentiable):

1. auxin: `A = solve(D_a Δ − diag(s_out·sink + q), −(t + s_in·source))`, the equation of
   `rhjax.rop.auxin.auxin_equilibrium` with the Laplacian densified once on the host (jit-safe path).
2. ROP: `rhjax.rop.model.rop_steady_state_newton(cell, A, RopParams(k2=…), y0)` (`lax.custom_root`: implicit
   gradients), started from the reference pattern `y0` that `solve_rop` (RK4 + polish) reached once at the
   base parameters, so the same patch is followed.
3. Interpolation compartments → triangle centroids: a normalised Gaussian kernel (Nadaraya–Watson) on the
   compartment centroids, `Ra_e = Σ_j w_ej Ra_j / Σ_j w_ej`, `w_ej = a_j exp(−|x_e − c_j|² / 2ℓ²)`
   (`a_j` compartment area, `ℓ = kernel_width × sqrt(mean compartment area)`, default 1.0). A fixed
   `(T, N)` matrix: linear, hence smooth, in Ra.
4. Coupling law: `s_e = sigmoid((Ra_e − Ra_half) / Ra_width)`, `E_e = E·(1 + (E_ratio − 1) s_e)`,
   turgor `P_e = turgor·(1 + (P_ratio − 1) s_e)` and load `p_e = P_e − 1 atm` (paper §2.3, as
   `pressure_load(ratio_of="turgor")`). Always the follower path.
5. Shell: the Newton + one-adjoint `custom_vjp` of `rhjax.wall` (`_equilibrium`), driven by a
   duck-typed model whose parameters are the per-element `ShellParams` directly.
6. The patch the *mechanics* sees: centre `c = Σ A_e s_e x_e / Σ A_e s_e`, radius `R = sqrt(Σ A_e s_e / π)`
   (the equivalent-circle radius of the area where s ≈ 1; s is a sharp sigmoid, so Σ A s ≈ area{s > 0.5}).
7. Alignment: the `rhjax.analysis.alignment` metric `(σ_rr − σ_θθ)/(σ_rr + σ_θθ)` about `c`, averaged with the
   *smooth* annulus window `w_e = A_e σ((r_e − R)/δ) σ((1.5R − r_e)/δ)`, `δ = annulus_softness × h_local`
   (default 0.25 h), so the metric is differentiable in c and R (a hard mask on a moving circle is not).
   `radial_alignment_sharp` (host, hard mask via `alignment_function` on a `TriMesh` with the found
   patch) is reported alongside.

**Gradients** flow through both equilibria: the ROP custom_root (dense LU adjoint) and the shell
custom_vjp (one transposed sparse solve). `CoupledModel.value_and_grad` is compiled once per model.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .analysis.alignment import radial_hoop
from .errors import ConvergenceError, ParameterError
from .wall import EquilibriumInfo, ImplicitOptions, _equilibrium
from .shell.assembly import ShellParams, residual, residual_and_tangent
from .shell.loads import ATM
from .shell.newton import get_system
from .shell.stress import _components

__all__ = ["CoupledParams", "CoupledModel", "CoupledOutput", "coupled_model", "PARAM_NAMES"]

PARAM_NAMES = ("s_in", "k2", "E_ratio", "P_ratio", "Ra_half", "Ra_width", "E", "turgor", "nu", "thickness")


class CoupledParams(eqx.Module):
    """Differentiable parameters (0-d arrays): auxin `s_in`, ROP `k2`, coupling `E_ratio`, `P_ratio`,
    `Ra_half`, `Ra_width` (conc), wall `E` (MPa), `turgor` (MPa), `nu`, `thickness` (µm)."""

    s_in: jax.Array
    k2: jax.Array
    E_ratio: jax.Array
    P_ratio: jax.Array
    Ra_half: jax.Array
    Ra_width: jax.Array
    E: jax.Array
    turgor: jax.Array
    nu: jax.Array
    thickness: jax.Array

    def __init__(self, s_in=0.25, k2=0.015, E_ratio=1.0, P_ratio=1.0, Ra_half=5.0, Ra_width=0.5,
                 E=100.0, turgor=0.2, nu=0.2, thickness=0.5):
        f = lambda v: jnp.asarray(v, dtype=float)  # noqa: E731
        self.s_in, self.k2, self.E_ratio, self.P_ratio = f(s_in), f(k2), f(E_ratio), f(P_ratio)
        self.Ra_half, self.Ra_width, self.E, self.turgor = f(Ra_half), f(Ra_width), f(E), f(turgor)
        self.nu, self.thickness = f(nu), f(thickness)

    def replace(self, **kw) -> "CoupledParams":
        d = {k: getattr(self, k) for k in PARAM_NAMES}
        d.update(kw)
        return CoupledParams(**d)


class CoupledOutput(eqx.Module):
    """Everything one coupled evaluation produces (arrays; see `CoupledModel.evaluate`)."""

    alignment: jax.Array
    alignment_uniform: jax.Array
    Ra: jax.Array
    Ri: jax.Array
    auxin: jax.Array
    Ra_tri: jax.Array
    s: jax.Array
    E: jax.Array
    p: jax.Array
    center: jax.Array
    radius: jax.Array
    u: jax.Array
    u_uniform: jax.Array
    rop_residual: jax.Array
    info: EquilibriumInfo
    info_uniform: EquilibriumInfo


class _FieldShell:
    """Duck-typed model for `rhjax.wall._equilibrium`: theta *is* a per-element `ShellParams`."""

    def __init__(self, mesh, options):
        self.mesh = mesh
        self.options = options
        self.system, _ = get_system(mesh, True)

    def system_for(self, theta):
        return self.system

    def shell_params(self, theta):
        return theta

    def residual(self, u, theta, system=None):
        return residual(self.system, u, theta)

    def residual_and_tangent(self, u, theta, system=None):
        return residual_and_tangent(self.system, u, theta)


def _poisson_shape(mesh, system):
    from .shell.newton import membrane_bump  # noqa: PLC0415

    shape, a_eq = membrane_bump(mesh)
    d = np.zeros((mesh.n_nodes, 3))
    d[:, 2] = shape
    return jnp.asarray(d.ravel()[system.free]), a_eq


class CoupledModel:
    """Static data of the coupled chain (module docstring); build with `coupled_model` (cached).

    **Main arguments:** `h`, `grading`: wall mesh (`rect_wall_mesh(wall_length, wall_width, h, grading)`);
    `n_compartments`, `mesh_seed`: the cell mesh.

    **Other arguments:** `auxin` (dict of the fixed `AuxinParams` fields `D_a`, `t`, `s_out`, `q`), `rop`
    (dict of fixed `RopParams` fields other than k2), `base` (`CoupledParams` whose ROP pattern seeds the
    Newton; default `CoupledParams()`), `kernel_width`, `annulus_softness`, `options` (`ImplicitOptions`).

    Methods: `evaluate(theta)` (pure, jittable, differentiable), host `run(theta)` → `(out, out_uniform)`,
    `value_and_grad(theta)` (alignment and its gradient, compiled once).
    """

    def __init__(self, *, h=4.0, grading=2.0, wall_length=80.0, wall_width=20.0, n_compartments=286, mesh_seed=0,
                 auxin=None, rop=None, base=None, kernel_width=1.0, annulus_softness=0.25,
                 options: ImplicitOptions = ImplicitOptions(), init_seed=0):
        from .mesh.cell import cell_mesh  # noqa: PLC0415
        from .rop.model import RopParams, solve_rop  # noqa: PLC0415
        from .rop.transport import laplacian  # noqa: PLC0415
        from .mesh.wall import rect_wall_mesh  # noqa: PLC0415

        self.cell = cell_mesh(n_compartments=n_compartments, seed=mesh_seed)
        self.wall = rect_wall_mesh(wall_length, wall_width, h, grading)
        self.h = float(h)
        self.scale = wall_length / self.cell.length  # µm per length unit
        if abs(wall_width / self.scale - self.cell.width) > 1e-6 * self.cell.width:
            raise ParameterError(f"wall {wall_length:g}x{wall_width:g} µm does not have the cell's aspect "
                                 f"{self.cell.length:g}:{self.cell.width:g}")
        self.L, self.W = float(wall_length), float(wall_width)
        self.aux = dict(D_a=5.0, t=0.0, s_out=0.31, q=2.0e-5) | dict(auxin or {})
        self.rop_fixed = {k: v for k, v in (rop or {}).items() if k != "k2"}
        self.options = options
        # auxin operator pieces (host, once): jit-safe
        self._lap = laplacian(self.cell).to_dense()
        self._src = jnp.asarray(self.cell.source, float)
        self._snk = jnp.asarray(self.cell.sink, float)
        # reference ROP pattern at the base parameters (its basin is followed by Newton)
        base = base or CoupledParams()
        self.base = base
        t0 = time.perf_counter()
        A0 = self.auxin_of(base)
        sol = solve_rop(self.cell, A0, RopParams(k2=float(base.k2), **self.rop_fixed), seed=init_seed)
        if not bool(sol.converged):
            raise ConvergenceError("reference ROP pattern did not reach a steady state")
        self.y0 = (jnp.asarray(sol.Ra), jnp.asarray(sol.Ri))
        self.t_rop_reference = time.perf_counter() - t0
        # interpolation matrix compartments -> triangle centroids (wall coordinates mapped to the cell)
        xc = self.to_cell(self.wall.centroids)
        ell = kernel_width * float(np.sqrt(np.mean(self.cell.area)))
        d2 = np.sum((xc[:, None, :] - self.cell.centroids[None, :, :]) ** 2, axis=-1)
        K = self.cell.area[None, :] * np.exp(-0.5 * d2 / ell**2)
        self.kernel_length = ell
        self.interp = jnp.asarray(K / K.sum(axis=1, keepdims=True))
        # shell pieces
        self.shell = _FieldShell(self.wall, options)
        self.system = self.shell.system
        self._phi, self._a_eq = _poisson_shape(self.wall, self.system)
        self.areas = jnp.asarray(self.wall.areas)
        self.cent = jnp.asarray(self.wall.centroids)
        self.tri = jnp.asarray(self.wall.triangles)
        self.dm_inv = self.system.geom.dm_inv
        # local mesh size at each triangle (for the annulus softness)
        self.delta = annulus_softness * jnp.sqrt(4.0 / np.sqrt(3.0) * self.areas)
        #: triangles with at least one free node (a fully clamped corner triangle carries no stress)
        self.stressed = jnp.asarray(~np.all(self.wall.fixed[self.wall.triangles], axis=1))
        self._jit: dict = {}
        #: host `run` reuses the compiled value-and-gradient program (saves a compile, ~50 s; costs adjoints).
        self.share_compiled = False

    # -- coordinates
    def to_cell(self, xy):
        """Wall coordinates (µm, centred) → cell coordinates (length units, basal end x = 0)."""
        xy = np.asarray(xy, float)
        return np.column_stack([(xy[:, 0] + self.L / 2) / self.scale, (xy[:, 1] + self.W / 2) / self.scale])

    def axial_lateral(self, center):
        """Wall point → (axial 0 = basal .. 1 = apical, lateral 0..1)."""
        c = np.asarray(center, float)
        return float((c[0] + self.L / 2) / self.L), float((c[1] + self.W / 2) / self.W)

    # -- pieces of the chain (pure)
    def auxin_of(self, theta: CoupledParams):
        from .rop.auxin import AuxinParams, auxin_equilibrium  # noqa: PLC0415

        return auxin_equilibrium(self.cell, AuxinParams(s_in=theta.s_in, **self.aux))

    def rop_of(self, theta: CoupledParams, auxin):
        from .rop.model import RopParams, rop_steady_state_newton  # noqa: PLC0415

        params = RopParams(k2=theta.k2, **self.rop_fixed)
        Ra, Ri = rop_steady_state_newton(self.cell, auxin, params, self.y0)
        from .rop.model import rop_system, rop_vector_field  # noqa: PLC0415

        F = rop_vector_field(0.0, (Ra, Ri), rop_system(self.cell, auxin, params))
        res = jnp.maximum(jnp.max(jnp.abs(F[0])), jnp.max(jnp.abs(F[1]))) / jnp.maximum(jnp.max(Ra), jnp.max(Ri))
        return Ra, Ri, res

    def coupling(self, theta: CoupledParams, Ra):
        """`(Ra_e, s_e, ShellParams)`: interpolated ROP, switch and per-element wall fields."""
        Ra_t = self.interp @ Ra
        s = jax.nn.sigmoid((Ra_t - theta.Ra_half) / theta.Ra_width)
        E = theta.E * (1.0 + (theta.E_ratio - 1.0) * s)
        p = theta.turgor * (1.0 + (theta.P_ratio - 1.0) * s) - ATM
        return Ra_t, s, ShellParams(E, theta.nu, theta.thickness, p)

    def found_patch(self, s):
        """`(centre (2,), radius)`: s-weighted centroid and equivalent-circle radius of Σ A s."""
        w = self.areas * s
        c = jnp.sum(w[:, None] * self.cent, axis=0) / jnp.sum(w)
        return c, jnp.sqrt(jnp.sum(w) / jnp.pi)

    def initial_guess(self, sp_: ShellParams):
        pbar, Ebar = jnp.mean(sp_.p), jnp.mean(sp_.E)
        a = self._a_eq
        w0 = 0.65 * a * jnp.cbrt(jnp.abs(pbar) * a / (Ebar * sp_.thickness)) * jnp.sign(pbar)
        return w0 * self._phi

    def equilibrium(self, sp_: ShellParams, u0=None):
        u0 = self.initial_guess(sp_) if u0 is None else u0
        u, info = _equilibrium(self.shell, sp_, jax.lax.stop_gradient(u0))
        return u, jax.tree_util.tree_map(jax.lax.stop_gradient, info)

    def positions(self, u):
        x = jnp.asarray(self.system.x_ref).ravel().at[jnp.asarray(self.system.free)].add(u)
        return x.reshape(-1, 3)

    def window(self, center, radius):
        """Smooth annulus weights `(T,)` (normalised) for R ≤ r ≤ 1.5 R about `center`."""
        r = jnp.sqrt(jnp.sum((self.cent - center[None, :]) ** 2, axis=1))
        w = self.areas * jax.nn.sigmoid((r - radius) / self.delta) * jax.nn.sigmoid((1.5 * radius - r) / self.delta)
        return w / jnp.sum(w)

    def alignment_of(self, u, sp_: ShellParams, center, radius):
        x = self.positions(u)

        class _M:
            E = sp_.E
            nu = sp_.nu
            thickness = sp_.thickness

        _, (c11, c12, c22), t1, t2, _n = _components(x, self.tri, self.dm_inv, _M)
        rel = self.cent - center[None, :]
        rad = jnp.concatenate([rel, jnp.zeros((rel.shape[0], 1))], axis=1).T
        srr, stt = radial_hoop(c11, c12, c22, t1, t2, rad)
        den = srr + stt  # exactly 0 on a triangle with three clamped nodes (unstressed): excluded below
        ok = self.stressed & (den != 0)
        a = jnp.where(ok, (srr - stt) / jnp.where(ok, den, 1.0), 0.0)
        w = jnp.where(self.stressed, self.window(center, radius), 0.0)
        return jnp.sum(w * a) / jnp.sum(w)

    def evaluate(self, theta: CoupledParams, *, uniform: bool = True) -> CoupledOutput:
        """The whole chain (pure, jittable, differentiable in `theta`); `uniform` also solves the wall with
        the background fields (s = 0) and measures the same annulus (the reference `radial_alignment_uniform`)."""
        A = self.auxin_of(theta)
        Ra, Ri, res = self.rop_of(theta, A)
        Ra_t, s, sp_ = self.coupling(theta, Ra)
        c, R = self.found_patch(s)
        u, info = self.equilibrium(sp_)
        a = self.alignment_of(u, sp_, c, R)
        if uniform:
            T = s.shape[0]
            sp0 = ShellParams(jnp.full((T,), theta.E), theta.nu, theta.thickness, jnp.full((T,), theta.turgor - ATM))
            u0, info0 = self.equilibrium(sp0)
            a0 = self.alignment_of(u0, sp0, c, R)
        else:
            u0, info0, a0 = jnp.zeros_like(u), info, jnp.nan
        return CoupledOutput(a, a0, Ra, Ri, A, Ra_t, s, sp_.E, sp_.p, c, R, u, u0, res, info, info0)

    # -- host conveniences
    def _compiled(self, key):
        fn = self._jit.get(key)
        if fn is None:
            if key == "eval":
                fn = jax.jit(lambda th: self.evaluate(th, uniform=False))
            elif key == "vg":
                fn = jax.jit(jax.value_and_grad(lambda th: (lambda o: (o.alignment, o))(self.evaluate(th, uniform=False)),
                                                has_aux=True))
            self._jit[key] = fn
        return fn

    @staticmethod
    def _check(out: CoupledOutput, uniform=True):
        for inf in (out.info, out.info_uniform) if uniform else (out.info,):
            if not bool(inf.converged):
                raise ConvergenceError(f"coupled shell Newton failed: |r| = {float(inf.residual_norm):.3e} after "
                                       f"{int(inf.iterations)} iterations", iterations=int(inf.iterations),
                                       residual=float(inf.residual_norm))
        if not float(out.rop_residual) <= 1e-10:
            raise ConvergenceError(f"ROP Newton did not converge: relative residual {float(out.rop_residual):.3g}")

    def run(self, theta: CoupledParams):
        """Host: `(out, out_uniform)`, checked (`ConvergenceError`). The uniform reference is the same chain with
        `E_ratio = P_ratio = 1` (the found patch depends only on Ra, Ra_half, Ra_width, so it measures the same
        annulus); with `share_compiled` both come from the value-and-gradient program (one compile)."""
        outs = []
        for th in (theta, theta.replace(E_ratio=1.0, P_ratio=1.0)):
            if self.share_compiled:
                out = self.value_and_grad(th)[2]
            else:
                out = self._compiled("eval")(th)
                self._check(out, uniform=False)
            outs.append(out)
        return outs[0], outs[1]

    def value_and_grad(self, theta: CoupledParams):
        """Host: `(alignment, grad (CoupledParams), output)`; one ROP and one shell adjoint (no uniform solve)."""
        (a, out), g = self._compiled("vg")(theta)
        self._check(out, uniform=False)
        return float(a), g, out

    def timed_parts(self, theta: CoupledParams, repeat: int = 1):
        """Host timings (s, after compile) of the ROP part (auxin + ROP Newton + interpolation + coupling), the
        wall part (one shell Newton + alignment, given the fields) and the whole chain without the uniform
        reference: `{"t_rop", "t_wall", "t_total"}` (best of `repeat`)."""
        rop = self._jit.get("rop_part") or jax.jit(lambda th: self.coupling(th, self.rop_of(th, self.auxin_of(th))[0]))
        self._jit["rop_part"] = rop

        def wall_fn(sp_, s):
            c, R = self.found_patch(s)
            u, info = self.equilibrium(sp_)
            return self.alignment_of(u, sp_, c, R), info

        wall = self._jit.get("wall_part") or jax.jit(wall_fn)
        self._jit["wall_part"] = wall
        tot = self._compiled("eval")
        _, s, sp_ = jax.block_until_ready(rop(theta))
        jax.block_until_ready(wall(sp_, s))
        jax.block_until_ready(tot(theta))
        best = {"t_rop": np.inf, "t_wall": np.inf, "t_total": np.inf}
        for _ in range(repeat):
            t0 = time.perf_counter()
            _, s, sp_ = jax.block_until_ready(rop(theta))
            t1 = time.perf_counter()
            jax.block_until_ready(wall(sp_, s))
            t2 = time.perf_counter()
            jax.block_until_ready(tot(theta))
            t3 = time.perf_counter()
            best = {"t_rop": min(best["t_rop"], t1 - t0), "t_wall": min(best["t_wall"], t2 - t1),
                    "t_total": min(best["t_total"], t3 - t2)}
        return best

    def sharp_alignment(self, out: CoupledOutput, theta: CoupledParams):
        """Host: the `rhjax.analysis.alignment` metric with the hard annulus about the found patch."""
        from .analysis.alignment import alignment_function  # noqa: PLC0415
        from .shell.energy import ShellMaterial  # noqa: PLC0415

        m = dataclasses.replace(self.wall, patch_center=np.asarray(out.center), patch_radius=float(out.radius))
        f = alignment_function(m)
        mat = ShellMaterial(np.asarray(out.E), float(theta.nu), float(theta.thickness))
        return float(f(self.positions(out.u), mat))


@functools.lru_cache(maxsize=8)
def coupled_model(h: float = 4.0, grading: float = 2.0, n_compartments: int = 286, mesh_seed: int = 0) -> CoupledModel:
    """Cached `CoupledModel` with the default (Fig 2A) auxin and ROP parameters."""
    return CoupledModel(h=h, grading=grading, n_compartments=n_compartments, mesh_seed=mesh_seed)
