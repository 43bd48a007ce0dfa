"""Auxin on the outer membrane (paper Eq 1).

`dA/dt = D_a ΔA + t + s_in·[i ∈ source] − s_out·A·[i ∈ sink] − q·A`

The source term `s_in` acts only on the basal source compartments and the sink `−s_out·A` only on
the apical sink compartments (`CellMesh.source` / `.sink`). The equation is linear, so its
equilibrium is one linear solve.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..linalg import dense
from ..mesh.cell import CellMesh
from ..errors import (ConvergenceError, ParameterError, check_bool, check_call, check_int, check_real,
                      check_solution)
from ..spec import RATE_MAX, check_param_shapes, check_params, guard_params, param
from .rk4 import check_rk4_step, rk4_until_steady
from .transport import laplacian, row_scaled


class AuxinParams(eqx.Module):
    """Parameters of Eq 1 (Table 1; defaults = Fig 2A, the gradient case); every field a traced float64 array.

    - `D_a`: auxin diffusion rate (length²/s), 5.0.
    - `t`: production everywhere (conc/s), 0.
    - `s_in`: production in the source compartments (conc/s), 0.25.
    - `s_out`: degradation rate in the sink compartments (1/s), 0.31.
    - `q`: degradation rate everywhere (1/s), 2e-5.

    Figs 2B–D use `D_a = s_in = s_out = 0`, `q = 0.1` and `t = 0.11, 0.12, 0.13` (A = t/q). Ranges:
    `rhjax.spec.specs(AuxinParams)`; besides, `q` and `s_out` must not both be 0 (no degradation).
    """

    D_a: jax.Array = param(5.0, "length^2/s", "auxin diffusion rate", lo=0.0, hi=RATE_MAX)
    t: jax.Array = param(0.0, "conc/s", "auxin production throughout the cell", lo=0.0, hi=RATE_MAX)
    s_in: jax.Array = param(0.25, "conc/s", "auxin production at the basal source", lo=0.0, hi=RATE_MAX)
    s_out: jax.Array = param(0.31, "1/s", "auxin degradation at the apical sink", lo=0.0, hi=RATE_MAX)
    # q = 0 is physical when the sink degrades (s_out > 0); `validate` refuses q = s_out = 0.
    q: jax.Array = param(2.0e-5, "1/s", "auxin degradation rate", lo=0.0, hi=RATE_MAX)

    @classmethod
    def constant(cls, level: float, q: float = 0.1) -> "AuxinParams":
        """Constant auxin `A = level` everywhere (Figs 2B–D: t = level·q, no transport)."""
        level = check_real("level", level, 0.0)
        q = check_real("q", q, 0.0, lo_open=True)
        return cls(D_a=0.0, t=level * q, s_in=0.0, s_out=0.0, q=q)

    def validate(self, check_traced: bool = True) -> "AuxinParams":
        """Concrete values in their ranges and some degradation (`q` or `s_out` > 0); returns the parameters with
        each traced value checked when the program runs (`rhjax.spec.guard_params`: a caller's `jit` or `vmap`),
        or as they are with `check_traced=False` (`auxin_equilibrium`'s)."""
        guarded = guard_params(self) if check_traced else check_params(self)
        # elementwise: a field may be per compartment (`float()` of one raised numpy's TypeError)
        zero = lambda v: _concrete(v) and bool(np.all(np.asarray(v) == 0))  # noqa: E731
        if zero(self.q) and zero(self.s_out):
            raise ParameterError("auxin has no equilibrium: q = 0 and s_out = 0 leave no degradation")
        if zero(self.q) and zero(self.D_a) and not is_constant(self):
            raise ParameterError("auxin has no unique equilibrium: q = 0 and D_a = 0 leave the compartments outside "
                                 "the sink with neither degradation nor diffusion to it (give q > 0 or D_a > 0)")
        return guarded


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def is_constant(params: AuxinParams) -> bool:
    """True when auxin is spatially constant by construction: `D_a = s_in = s_out = 0`, so `A = t/q`.

    Decided from concrete values only (a traced parameter could be anything, so it is never constant).
    """
    vals = (params.D_a, params.s_in, params.s_out)
    return all(_concrete(v) and bool(np.all(np.asarray(v) == 0.0)) for v in vals)


def auxin_operator(mesh: CellMesh, params: AuxinParams):
    """`(J, f)` with `dA/dt = J A + f`: `J` dense `(N, N)` (jax array), `f` `(N,)`."""
    lap = laplacian(mesh).to_dense()
    src = jnp.asarray(mesh.source, dtype=float)
    snk = jnp.asarray(mesh.sink, dtype=float)
    J = row_scaled(params.D_a, lap) - jnp.diag(params.s_out * snk + params.q)
    f = params.t + params.s_in * src
    return J, f


def auxin_equilibrium(mesh: CellMesh, params: AuxinParams = AuxinParams(), *, check_traced: bool = True) -> jax.Array:
    """Equilibrium auxin `A (N,)` of Eq 1 by one direct linear solve.

    Constant-auxin parameters (`is_constant`) return `t/q` without building or solving anything.
    Otherwise this solves `(D_a Δ − diag(s_out·sink + q)) A = −(t + s_in·source)` densely with
    `rhjax.linalg.dense.solve` (an LU as `jnp.linalg.solve`'s; under `vmap` in chunks jaxlib never splits): at N ≈ 300 a
    dense LU costs about a millisecond, and it is jittable,
    differentiable w.r.t. `params` (plain autodiff through the solve) and vmappable, which no
    sparse option available here offers all at once (design.md §6). Above a few thousand
    compartments swap in a sparse solve.

    **Main arguments:**

    - `mesh`: the `CellMesh`.
    - `params`: `AuxinParams` (may be traced under `jit`/`grad`/`vmap`).

    **Other arguments:**

    - `check_traced`: traced parameters are checked against their ranges when the program runs
      (`rhjax.spec.guard_params`: a negative `D_a` under a caller's `jit` gave negative auxin); `False` for a
      program whose inputs were checked on the host: the check is a host callback, which keeps the program out
      of JAX's persistent compile cache.

    **Returns:** `A`, shape `(N,)`.
    """
    check_call("auxin_equilibrium", mesh=(mesh, CellMesh), params=(params, AuxinParams))
    check_param_shapes(params, mesh.n, "auxin_equilibrium", "for several parameter sets, jax.vmap over them")
    params = params.validate(check_bool("check_traced", check_traced))
    if is_constant(params):  # checked as the solve's result is (t = 1, q = 1e-310 returned inf, found by probing)
        return check_solution("auxin_equilibrium", "A", jnp.full((mesh.n,), params.t / params.q), nonnegative=True,
                              hint="the constant level t/q overflows")
    J, f = auxin_operator(mesh, params)
    return check_solution("auxin_equilibrium", "A", dense.solve(J, -f), nonnegative=True,
                          hint="the linear system is singular or too ill-conditioned (degradation q, s_out ≈ 0?)")


def auxin_time_stepped(
    mesh: CellMesh,
    params: AuxinParams = AuxinParams(),
    *,
    dt: float | None = None,
    steady_tol: float = 1e-10,
    t_max: float = 1e6,
    check_every: int = 100,
    throw: bool = True,
):
    """Equilibrium auxin by integrating Eq 1 from `A = 0` with classical RK4 until steady.

    Slower than `auxin_equilibrium` (which it exists to cross-check); it stops once
    `max_i |dA_i/dt| ≤ steady_tol · max_i |A_i|` (`rhjax.rop.rk4.relative_residual`), tested every
    `check_every` steps.

    **Main arguments:**

    - `mesh`, `params`: as `auxin_equilibrium`.

    **Other arguments:**

    - `dt`: RK4 step; default 0.8× the stability limit `2.785 / λ_max(J)`. Larger raises
      `StabilityError`.
    - `steady_tol`, `t_max`, `check_every`: steady-state criterion and time limit.
    - `throw`: raise `ConvergenceError` if not steady by `t_max` (else return what was reached).

    **Returns:** `(A, t_equilibrium, residual)`.
    """
    check_call("auxin_time_stepped", mesh=(mesh, CellMesh), params=(params, AuxinParams))
    check_param_shapes(params, mesh.n, "auxin_time_stepped", "for several parameter sets, call it per set")
    params.validate()
    # as solve_rop checks them (check_every ≤ 0 never ended the loop; a NaN t_max ran to a NaN message)
    steady_tol = check_real("steady_tol", steady_tol, 0.0, lo_open=True)
    t_max = check_real("t_max", t_max, 0.0, lo_open=True)
    check_every = check_int("check_every", check_every, 1)
    check_bool("throw", throw)
    J, f = auxin_operator(mesh, params)
    lam = float(np.abs(np.linalg.eigvals(np.asarray(J))).max())
    dt = check_rk4_step(dt, lam, "auxin (D_a Δ − s_out·sink − q)")
    decay = params.s_out * jnp.asarray(mesh.sink, dtype=float) + params.q
    # a Partial over arrays (not a fresh closure), so the RK4 loop compiles once per mesh size
    rhs = jax.tree_util.Partial(_auxin_rate, laplacian(mesh), params.D_a, f, decay)
    A, t, res, steps = rk4_until_steady(rhs, jnp.zeros(mesh.n), dt, steady_tol, t_max, check_every)
    res = float(res)
    if throw and not res <= steady_tol:
        raise ConvergenceError(f"auxin not steady by t_max={t_max:g}: residual {res:.3g}", iterations=int(steps),
                               residual=res)
    return A, float(t), res


def _auxin_rate(lap, D_a, f, decay, y):
    # the sparse edge-list apply: cheaper per step than the dense J
    return D_a * lap.apply(y) + f - decay * y
