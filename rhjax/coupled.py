"""One differentiable chain: auxin → ROP equilibrium → wall fields → shell equilibrium → stress alignment.

**Geometry.** The ROP model lives on the default cell `rhjax.mesh.cell.cell_mesh()` (rectangle
`[0, 12.8] × [0, 3.2]` "length units", 4:1, basal end x = 0 with the auxin source). Its outer wall is
`rhjax.mesh.wall.rect_wall_mesh(80, 20, h, grading)` (µm; clamped outline), i.e. the scale is
**1 length unit ↦ 6.25 µm** (`scale = wall_length / cell.length`) and the map is
`x_cell = (x_wall + L/2) / scale`, `y_cell = (y_wall + W/2) / scale`: wall x = −40 µm is the basal end.

**Chain** (all pure in `CoupledParams`, jittable, differentiable):

1. auxin: `A = solve(D_a Δ − diag(s_out·sink + q), −(t + s_in·source))`, the equation of
   `rhjax.rop.auxin.auxin_equilibrium` with the Laplacian densified once on the host (jit-safe path).
2. ROP: `rhjax.rop.rop_steady_state_newton(cell, A, RopParams(k2=…), y0)` (`lax.custom_root`: implicit
   gradients), started from the reference pattern `y0` that `solve_rop` (Rodas4 + polish) reached once at the
   base parameters, so the same patch is followed.
3. Interpolation compartments → triangle centroids: a normalised Gaussian kernel (Nadaraya–Watson) on the
   compartment centroids, `Ra_e = Σ_j w_ej Ra_j / Σ_j w_ej`, `w_ej = a_j exp(−|x_e − c_j|² / 2ℓ²)`
   (`a_j` compartment area, `ℓ = kernel_width × sqrt(mean compartment area)`, default 1.0). A fixed
   `(T, N)` matrix: linear, hence smooth, in Ra.
4. Coupling law: `s_e = sigmoid((Ra_e − Ra_half) / Ra_width)`, `E_e = E·(1 + (E_ratio − 1) s_e)`,
   turgor `P_e = turgor·(1 + (P_ratio − 1) s_e)` and load `p_e = P_e − 1 atm` (paper §2.3, as
   `pressure_load(ratio_of="turgor")`). Always the follower path.
5. Shell: `rhjax.shell.newton.equilibrium(system, ShellParams(fields), u0)`, the one shell Newton with its
   implicit adjoint, on the wall's `ShellSystem` (the reference geometry does not move here).
6. The patch the *mechanics* sees: centre `c = Σ A_e s_e x_e / Σ A_e s_e`, radius `R = sqrt(Σ A_e s_e / π)`
   (the equivalent-circle radius of the area where s ≈ 1; s is a sharp sigmoid, so Σ A s ≈ area{s > 0.5}).
7. Alignment: the `rhjax.analysis.alignment` metric `(σ_rr − σ_θθ)/(σ_rr + σ_θθ)` about `c`, averaged with the
   *smooth* annulus window `w_e = A_e σ((r_e − R)/δ) σ((1.5R − r_e)/δ)`, `δ = annulus_softness × h_local`
   (default 0.25 h), so the metric is differentiable in c and R (a hard mask on a moving circle is not).
   `sharp_alignment` (the same metric with the hard annulus about the found patch) is reported alongside.
   Both are `rhjax.analysis.alignment.alignment` with an `Annulus` window.

**Gradients** flow through both equilibria: the ROP custom_root (dense LU adjoint) and the shell
custom_vjp (one transposed sparse solve). `CoupledModel` is an `eqx.Module`; its host helpers run programs
compiled by `eqx.filter_jit` (JAX's own cache: once per model and program).
"""

from __future__ import annotations

import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .analysis.alignment import Annulus, alignment, compressed_fraction, warn_if_compressed
from .errors import ConvergenceError, ParameterError, cached, check_call, check_int
from .rop.auxin import AuxinParams
from .rop.model import RopParams
from .shell.assembly import ShellParams, ShellSystem, positions, shell_system
from .shell.loads import ATM, check_patch_loads, guard_patch_loads, patch_fields, patch_loads
from .shell.newton import EquilibriumInfo, NewtonOptions, equilibrium, membrane_guess
from .shell.stress import tangent_stress
from .spec import ParamSpec, check_params, guard_params, param, specs
from .wall import WallParams

__all__ = ["CoupledParams", "CoupledModel", "CoupledOutput", "coupled_model", "PARAM_NAMES"]


def _same(spec: ParamSpec, description: str | None = None):
    """A `param` field with the default, unit and range of a parameter declared elsewhere (written once)."""
    return param(spec.default, spec.unit, description or spec.description, lo=spec.lo, hi=spec.hi,
                 lo_open=spec.lo_open, hi_open=spec.hi_open)


_AUX, _ROP, _WALL = specs(AuxinParams), specs(RopParams), specs(WallParams)


class CoupledParams(eqx.Module):
    """Differentiable parameters (0-d float arrays): auxin `s_in`, ROP `k2`, coupling `E_ratio`, `P_ratio`,
    `Ra_half`, `Ra_width` (conc), wall `E` (MPa), `turgor` (MPa), `nu`, `thickness` (µm). Defaults and ranges
    of the auxin, ROP and wall parameters are those of `AuxinParams`, `RopParams`, `WallParams`."""

    s_in: jax.Array = _same(_AUX["s_in"])
    k2: jax.Array = _same(_ROP["k2"])
    E_ratio: jax.Array = _same(_WALL["E_ratio"], "Young's modulus where s = 1 / background (E = E0 (1 + (E_ratio - 1) s))")
    P_ratio: jax.Array = _same(_WALL["P_ratio"], "turgor where s = 1 / background turgor")
    Ra_half: jax.Array = param(5.0, "conc", "coupling law: active ROP at which the switch s is 1/2", lo=0.0, lo_open=True)
    Ra_width: jax.Array = param(0.5, "conc", "coupling law: width of the sigmoid switch s", lo=0.0, lo_open=True)
    E: jax.Array = _same(_WALL["E"], "background Young's modulus")
    turgor: jax.Array = _same(_WALL["turgor"], "background turgor (load = turgor - 1 atm)")
    nu: jax.Array = _same(_WALL["nu"])
    thickness: jax.Array = _same(_WALL["thickness"])

    def replace(self, **kw) -> "CoupledParams":
        return dataclasses.replace(self, **kw)


PARAM_NAMES = tuple(specs(CoupledParams))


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
    compressed: jax.Array  # share of the annulus in compression (`compressed_fraction`): 0 for a wall in tension


class CoupledModel(eqx.Module):
    """The coupled chain (module docstring) as an `eqx.Module`; build with `coupled_model` (cached).

    **Main arguments:** `h`, `grading`: wall mesh (`rect_wall_mesh(wall_length, wall_width, h, grading)`);
    `n_compartments`, `mesh_seed`: the cell mesh.

    **Other arguments:** `auxin` (dict of the fixed `AuxinParams` fields `D_a`, `t`, `s_out`, `q`), `rop`
    (dict of fixed `RopParams` fields other than k2), `base` (`CoupledParams` whose ROP pattern seeds the
    Newton; default `CoupledParams()`), `kernel_width`, `annulus_softness`, `options` (`NewtonOptions`).

    Methods: `evaluate(theta)` (pure, jittable, differentiable), host `run(theta)` → `(out, out_uniform)`,
    `value_and_grad(theta)` (alignment and its gradient), `timed_parts`, `sharp_alignment`.
    """

    cell: object = eqx.field(static=True)
    wall: object = eqx.field(static=True)
    h: float = eqx.field(static=True)
    scale: float = eqx.field(static=True)
    L: float = eqx.field(static=True)
    W: float = eqx.field(static=True)
    aux: dict
    rop_fixed: dict
    options: NewtonOptions = eqx.field(static=True)
    base: CoupledParams
    y0: tuple
    t_rop_reference: jax.Array  # a measured time: an array leaf, so no two models' programs differ by it
    kernel_length: float = eqx.field(static=True)
    interp: jax.Array
    system: ShellSystem
    areas: jax.Array
    cent: jax.Array
    delta: jax.Array

    def __init__(self, *, h=4.0, grading=2.0, wall_length=80.0, wall_width=20.0, n_compartments=286, mesh_seed=0,
                 auxin=None, rop=None, base=None, kernel_width=1.0, annulus_softness=0.25,
                 options: NewtonOptions = NewtonOptions(), init_seed=0):
        from .mesh.cell import cell_mesh  # noqa: PLC0415
        from .mesh.wall import rect_wall_mesh  # noqa: PLC0415
        from .rop import solve_rop  # noqa: PLC0415

        self.cell = cell_mesh(n_compartments=n_compartments, seed=mesh_seed)
        self.wall = rect_wall_mesh(wall_length, wall_width, h, grading)
        self.h = float(h)
        self.scale = wall_length / self.cell.length  # µm per length unit
        if abs(wall_width / self.scale - self.cell.width) > 1e-6 * self.cell.width:
            raise ParameterError(f"wall {wall_length:g}x{wall_width:g} µm does not have the cell's aspect "
                                 f"{self.cell.length:g}:{self.cell.width:g}")
        self.L, self.W = float(wall_length), float(wall_width)
        self.aux = {k: _AUX[k].default for k in ("D_a", "t", "s_out", "q")} | dict(auxin or {})
        self.rop_fixed = {k: v for k, v in (rop or {}).items() if k != "k2"}
        self.options = options
        # reference ROP pattern at the base parameters (its basin is followed by Newton)
        base = base or CoupledParams()
        self.base = base
        t0 = time.perf_counter()
        A0 = self.auxin_of(base)
        # Rodas4 + polish: the fig2a equilibrium of RK4 + polish (to 3e-14, tests/test_rop_fast.py) in ~1/30 of the
        # time, and no step limit: on 60 compartments RK4's step from y0 was unstable at the pattern (found by
        # probing: coupled_model(n_compartments=60) ran 862,000 steps and failed)
        sol = solve_rop(self.cell, A0, RopParams(k2=float(base.k2), **self.rop_fixed), seed=init_seed,
                        solver="rodas4")
        if not bool(sol.converged):
            raise ConvergenceError(f"reference ROP pattern did not reach a steady state: residual {sol.residual:.3g} "
                                   f"after {sol.n_steps} steps (t = {sol.t_equilibrium:g} s, n_compartments = "
                                   f"{self.cell.n})", iterations=sol.n_steps, residual=float(sol.residual))
        self.y0 = (jnp.asarray(sol.Ra), jnp.asarray(sol.Ri))
        self.t_rop_reference = jnp.asarray(time.perf_counter() - t0)
        # interpolation matrix compartments -> triangle centroids (wall coordinates mapped to the cell)
        xc = self.to_cell(self.wall.centroids)
        ell = kernel_width * float(np.sqrt(np.mean(self.cell.area)))
        d2 = np.sum((xc[:, None, :] - self.cell.centroids[None, :, :]) ** 2, axis=-1)
        K = self.cell.area[None, :] * np.exp(-0.5 * d2 / ell**2)
        self.kernel_length = ell
        self.interp = jnp.asarray(K / K.sum(axis=1, keepdims=True))
        # shell pieces
        self.system = shell_system(self.wall)
        self.cent = self.system.centroids()
        # a triangle with three clamped nodes carries no stress: weight 0 in the alignment
        stressed = ~np.all(self.wall.fixed[self.wall.triangles], axis=1)
        self.areas = jnp.asarray(np.where(stressed, self.wall.areas, 0.0))
        # local mesh size at each triangle (for the annulus softness)
        self.delta = annulus_softness * jnp.sqrt(4.0 / np.sqrt(3.0) * jnp.asarray(self.wall.areas))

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
    def auxin_of(self, theta: CoupledParams, *, check_traced: bool = True):
        from .rop.auxin import AuxinParams, auxin_equilibrium  # noqa: PLC0415

        return auxin_equilibrium(self.cell, AuxinParams(s_in=theta.s_in, **self.aux), check_traced=check_traced)

    def rop_of(self, theta: CoupledParams, auxin, *, check_traced: bool = True):
        from .rop import RopParams, rop_steady_state_newton  # noqa: PLC0415

        params = RopParams(k2=theta.k2, **self.rop_fixed)
        Ra, Ri = rop_steady_state_newton(self.cell, auxin, params, self.y0, check_traced=check_traced)
        from .rop import rop_system, rop_vector_field  # noqa: PLC0415

        F = rop_vector_field(0.0, (Ra, Ri), rop_system(self.cell, auxin, params))
        res = jnp.maximum(jnp.max(jnp.abs(F[0])), jnp.max(jnp.abs(F[1]))) / jnp.maximum(jnp.max(Ra), jnp.max(Ri))
        return Ra, Ri, res

    def coupling(self, theta: CoupledParams, Ra):
        """`(Ra_e, s_e, ShellParams)`: interpolated ROP, switch and per-element wall fields (turgor ratio,
        1 atm offset: `rhjax.shell.loads.patch_loads`, `patch_fields`)."""
        Ra_t = self.interp @ Ra
        s = jax.nn.sigmoid((Ra_t - theta.Ra_half) / theta.Ra_width)
        E, p = patch_fields(theta.E, theta.E_ratio, *patch_loads(theta.turgor, theta.P_ratio, offset=ATM), s)
        return Ra_t, s, ShellParams(E, theta.nu, theta.thickness, p, follower=True)

    def found_patch(self, s):
        """`(centre (2,), radius)`: s-weighted centroid and equivalent-circle radius of Σ A s."""
        w = jnp.asarray(self.wall.areas) * s
        c = jnp.sum(w[:, None] * self.cent, axis=0) / jnp.sum(w)
        return c, jnp.sqrt(jnp.sum(w) / jnp.pi)

    def equilibrium(self, sp_: ShellParams, u0=None):
        """`(u*, info)` of the wall under the fields `sp_` (differentiable in them)."""
        u0 = membrane_guess(self.system, sp_) if u0 is None else u0
        return equilibrium(self.system, sp_, u0, self.options)

    def positions(self, u):
        return positions(self.system, u)

    def alignment_of(self, u, sp_: ShellParams, center, radius, *, smooth: bool = True):
        """Alignment about `(center, radius)`: smooth annulus (default) or the hard one."""
        st, window = self._annulus(u, sp_, smooth)
        return alignment(st, self.cent, center, radius, window, self.areas)

    def compression_of(self, u, sp_: ShellParams, center, radius, *, smooth: bool = True):
        """The share of the same annulus where σ_rr or σ_θθ is compressive (`compressed_fraction`): 0 where
        `alignment_of` measures direction."""
        st, window = self._annulus(u, sp_, smooth)
        return compressed_fraction(st, self.cent, center, radius, window, self.areas)

    def _annulus(self, u, sp_: ShellParams, smooth: bool):
        # (stress, window) of both read-outs; within one program XLA computes the stress once for both
        return tangent_stress(self.system, self.positions(u), sp_.material), (
            Annulus(softness=self.delta) if smooth else Annulus())

    def evaluate(self, theta: CoupledParams, *, uniform: bool = True, check_traced: bool = True) -> CoupledOutput:
        """The whole chain (pure, jittable, differentiable in `theta`); `uniform` also solves the wall with
        the background fields (s = 0) and measures the same annulus (the reference `radial_alignment_uniform`).
        Traced values out of their ranges (a caller's `jit` or `vmap` of it) stop the program naming the parameter
        (`rhjax.spec.guard_params`); `check_traced=False` for a program whose inputs were checked on the host (the
        host helpers' own): the check is a host callback, which keeps a program out of JAX's persistent cache."""
        if check_traced:  # the ranges, and the loads > 0 (as the host's `_validate` and the wall's guard ask)
            theta = guard_params(theta)
            turgor, ratio = guard_patch_loads(theta.turgor, theta.P_ratio, offset=ATM)
            theta = theta.replace(turgor=turgor, P_ratio=ratio)
        # s_in and k2 have the ranges of AuxinParams and RopParams (`_same`): guarded once, above
        A = self.auxin_of(theta, check_traced=False)
        Ra, Ri, res = self.rop_of(theta, A, check_traced=False)
        Ra_t, s, sp_ = self.coupling(theta, Ra)
        c, R = self.found_patch(s)
        u, info = self.equilibrium(sp_)
        a, compressed = self.alignment_of(u, sp_, c, R), self.compression_of(u, sp_, c, R)
        if uniform:
            T = s.shape[0]
            sp0 = ShellParams(jnp.full((T,), theta.E), theta.nu, theta.thickness, jnp.full((T,), theta.turgor - ATM))
            u0, info0 = self.equilibrium(sp0)
            a0 = self.alignment_of(u0, sp0, c, R)
        else:
            u0, info0, a0 = jnp.zeros_like(u), info, jnp.nan
        return CoupledOutput(a, a0, Ra, Ri, A, Ra_t, s, sp_.E, sp_.p, c, R, u, u0, res, info, info0, compressed)

    # -- host helpers (programs compiled by eqx.filter_jit below)
    @staticmethod
    def _validate(theta, where: str) -> CoupledParams:
        """Host checks before a program runs: a `CoupledParams` within its ranges, loads > 0 (as the wall's)."""
        check_call(where, theta=(theta, CoupledParams))
        for name in PARAM_NAMES:  # one chain per call (an array ended in jax's 'incompatible shapes')
            v = getattr(theta, name)
            if not isinstance(v, jax.core.Tracer) and np.ndim(v) != 0:
                raise ParameterError(f"{where}: parameter '{name}' has shape {np.shape(v)}: a CoupledParams holds one "
                                     f"value of each; evaluate several values one by one (or vmap `evaluate`)")
        check_params(theta)
        check_patch_loads(theta.turgor, theta.P_ratio, offset=ATM)
        return theta

    @staticmethod
    def _check(out: CoupledOutput, theta: CoupledParams):
        # the wall's patch is where the switch s is on: with no ROP peak above Ra_half (or every compartment
        # above it) there is none, and the found patch is 0/0 (NaN) or the whole wall, not a patch. A switch so
        # wide that s stays near 1/2 everywhere (Ra_width = 1e12: s = 0.5 ± 2e-12) switches nothing either,
        # and its s-weighted "patch" is half the wall (found by probing): s must span at least half of [0, 1].
        s = np.asarray(out.s)
        if not (s.max() >= 0.5 >= s.min()) or s.max() - s.min() < 0.5:
            ra = np.asarray(out.Ra_tri)
            raise ParameterError(
                f"no ROP patch switches the wall: the switch s lies in [{s.min():.3g}, {s.max():.3g}] (a patch needs "
                f"s ≥ 1/2 somewhere and ≤ 1/2 elsewhere, over a span of at least 1/2): active ROP on the wall spans "
                f"[{ra.min():.3g}, {ra.max():.3g}] against Ra_half = {float(theta.Ra_half):g} and Ra_width = "
                f"{float(theta.Ra_width):g}; set Ra_half inside that range and Ra_width below it")
        inf = out.info
        if not bool(inf.converged):
            raise ConvergenceError(f"coupled shell Newton failed: |r| = {float(inf.residual_norm):.3e} after "
                                   f"{int(inf.iterations)} iterations", iterations=int(inf.iterations),
                                   residual=float(inf.residual_norm))
        if not float(out.rop_residual) <= 1e-10:
            raise ConvergenceError(f"ROP Newton did not converge: relative residual {float(out.rop_residual):.3g}",
                                   residual=float(out.rop_residual))

    def run(self, theta: CoupledParams):
        """Host: `(out, out_uniform)`, checked (`ConvergenceError`). The uniform reference is the same chain with
        `E_ratio = P_ratio = 1` (the found patch depends only on Ra, Ra_half, Ra_width, so it measures the same
        annulus)."""
        self._validate(theta, "CoupledModel.run")
        outs = []
        for th in (theta, theta.replace(E_ratio=1.0, P_ratio=1.0)):
            out = _evaluate_program(self, check_params(th))
            self._check(out, th)
            outs.append(out)
        warn_if_compressed(outs[0].compressed, theta.nu)
        return outs[0], outs[1]

    def value_and_grad(self, theta: CoupledParams):
        """Host: `(alignment, grad (CoupledParams), output)`; one ROP and one shell adjoint (no uniform solve)."""
        (a, out), g = _value_and_grad_program(self, self._validate(theta, "CoupledModel.value_and_grad"))
        self._check(out, theta)
        warn_if_compressed(out.compressed, theta.nu)
        return float(a), g, out

    def timed_parts(self, theta: CoupledParams, repeat: int = 1):
        """Host timings (s, after compile) of the ROP part (auxin + ROP Newton + interpolation + coupling), the
        wall part (one shell Newton + alignment, given the fields) and the whole chain without the uniform
        reference: `{"t_rop", "t_wall", "t_total"}` (best of `repeat` ≥ 1)."""
        self._validate(theta, "CoupledModel.timed_parts")
        repeat = check_int("repeat", repeat, 1)
        _, s, sp_ = jax.block_until_ready(_rop_part(self, theta))
        jax.block_until_ready(_wall_part(self, sp_, s))
        jax.block_until_ready(_evaluate_program(self, theta))
        best = {"t_rop": np.inf, "t_wall": np.inf, "t_total": np.inf}
        for _ in range(repeat):
            t0 = time.perf_counter()
            _, s, sp_ = jax.block_until_ready(_rop_part(self, theta))
            t1 = time.perf_counter()
            jax.block_until_ready(_wall_part(self, sp_, s))
            t2 = time.perf_counter()
            jax.block_until_ready(_evaluate_program(self, theta))
            t3 = time.perf_counter()
            best = {"t_rop": min(best["t_rop"], t1 - t0), "t_wall": min(best["t_wall"], t2 - t1),
                    "t_total": min(best["t_total"], t3 - t2)}
        return best

    def sharp_alignment(self, out: CoupledOutput, theta: CoupledParams):
        """Host: the alignment with the hard annulus about the found patch of `out` (from `run` or `evaluate`)."""
        check_call("CoupledModel.sharp_alignment", out=(out, CoupledOutput), theta=(theta, CoupledParams))
        T = out.E.shape[0]
        sp_ = ShellParams(out.E, theta.nu, theta.thickness, jnp.zeros(T))
        return float(self.alignment_of(out.u, sp_, out.center, out.radius, smooth=False))


@eqx.filter_jit
def _evaluate_program(model: CoupledModel, theta):
    return model.evaluate(theta, uniform=False, check_traced=False)  # checked on the host: cacheable on disk


@eqx.filter_jit
def _value_and_grad_program(model: CoupledModel, theta):
    def f(th):
        out = model.evaluate(th, uniform=False, check_traced=False)  # checked on the host: cacheable on disk
        return out.alignment, out

    return jax.value_and_grad(f, has_aux=True)(theta)


@eqx.filter_jit
def _rop_part(model: CoupledModel, theta):
    return model.coupling(theta, model.rop_of(theta, model.auxin_of(theta, check_traced=False), check_traced=False)[0])  # host-checked


@eqx.filter_jit
def _wall_part(model: CoupledModel, sp_, s):
    c, R = model.found_patch(s)
    u, info = model.equilibrium(sp_)
    return model.alignment_of(u, sp_, c, R), info


# One model per argument set: the reference ROP solve and the interpolation matrix cost seconds, and the
# scenes, fits and tests ask for the same model again (its compiled programs are keyed on it).
@cached(maxsize=8)
def coupled_model(h: float = 4.0, grading: float = 2.0, n_compartments: int = 286, mesh_seed: int = 0) -> CoupledModel:
    """The auxin → ROP → wall → stress chain as a differentiable function of `CoupledParams`: a `CoupledModel`
    with the default (Fig 2A) auxin and ROP parameters, one per argument set (cached, however the arguments are
    spelled), so its compiled programs are shared by every caller.

    **Main arguments:**

    - `h`: mesh size of the 80 × 20 µm cell wall (µm; the coupled scenes run h = 3 with grading 1.5, their quick
      mode h = 4 with grading 2; smaller is finer and slower).

    **Other arguments:**

    - `grading`: how much finer the wall mesh is where it is graded.
    - `n_compartments`, `mesh_seed`: the ROP cell's compartments and the seed of its Voronoi mesh
      (`rhjax.mesh.cell.cell_mesh`).

    Building it solves the reference ROP pattern once (its basin is followed by Newton afterwards).

    **Returns:** a `CoupledModel`: `model.run(theta)` (the chain and its uniform-wall reference),
    `model.value_and_grad(theta)` (the alignment and its gradient in every `CoupledParams` field).
    """
    check_call("coupled_model")  # float64 on
    check_int("mesh_seed", mesh_seed, 0)  # named as the caller wrote it (cell_mesh calls it 'seed')
    return CoupledModel(h=h, grading=grading, n_compartments=n_compartments, mesh_seed=mesh_seed)
